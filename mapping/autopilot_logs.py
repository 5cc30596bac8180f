"""ArduPilot DataFlash (.bin) logs as Sylvan messages: IMU -> ImuSample, GPS -> GpsFix, EKF3 XKF1 -> NavState.

pymavlink parses the log (``mavutil.mavlink_connection(path)``); this module only converts frames and units,
with the tested functions of :mod:`mapping.frames`:

* IMU (``GyrX..Z`` rad/s, ``AccX..Z`` m/s^2 specific force, body FRD) -> body FLU.
* GPS (``Lat``/``Lng`` deg, ``Alt`` metres above mean sea level, ``Spd`` m/s, ``GCrs`` deg clockwise from
  north, ``VZ`` m/s down) + the paired GPA (``HAcc``/``VAcc`` m, ``Und`` = MSL minus ellipsoid height, m)
  -> :class:`GpsFix` with the altitude above the WGS84 ellipsoid (``Alt - Und``) and ENU velocity. Fixes
  with ``Status < 3`` (no 3D fix) are skipped and counted.
* XKF1 (``Roll``/``Pitch``/``Yaw`` deg of FRD in NED, ``VN/VE/VD`` m/s, ``PN/PE/PD`` m from the EKF origin)
  -> :class:`NavState` of the FLU body in the ENU frame at the EKF origin (``ORGN`` type 0), for the core
  named ``core`` (default: the primary core logged in XKF4 ``PI``).

Times are ``TimeUS * 1000`` (ns since autopilot boot), so all three streams share one clock.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from mapping.errors import DataError
from mapping.frames import (
    LocalTangentPlane,
    frd_to_flu,
    make_transform,
    ned_to_enu,
    rotation_from_rpy,
    rotation_ned_frd_to_enu_flu,
)
from mapping.messages import GpsFix, ImuSample, NavState

logger = logging.getLogger(__name__)

MIN_ACCURACY_M = 0.05  # GPA reports 0 when the receiver gives no accuracy; GpsFix needs a positive sigma


class AutopilotLogError(DataError):
    """The log cannot be read or lacks what was asked for; the message names the file."""


@dataclass
class FlightLog:
    """What :func:`read_dataflash` extracted.

    Attributes:
        path: the log file.
        imu: IMU samples of the chosen instance, body FLU, time order.
        gps: GPS fixes of the chosen instance (3D fixes only), time order.
        reference: ArduPilot's EKF3 estimate (XKF1 of ``reference_core``) in ENU at the EKF origin.
        origin_wgs84: EKF origin (lat_deg, lon_deg, alt_m above the ellipsoid), or None when not logged.
        tangent_plane: the local ENU frame at ``origin_wgs84`` (None without an origin).
        reference_core: the EKF3 core used for ``reference``.
        parameters: PARM name -> value.
        skipped: counts of records skipped, by reason.
    """

    path: Path
    imu: list[ImuSample] = field(default_factory=list)
    gps: list[GpsFix] = field(default_factory=list)
    reference: list[NavState] = field(default_factory=list)
    origin_wgs84: tuple[float, float, float] | None = None
    tangent_plane: LocalTangentPlane | None = None
    reference_core: int = 0
    parameters: dict[str, float] = field(default_factory=dict)
    skipped: Counter = field(default_factory=Counter)


def _gps_fix(gps, gpa) -> GpsFix:
    undulation_m = float(gpa.Und) if gpa is not None else 0.0
    h_acc = float(gpa.HAcc) if gpa is not None else 0.0
    v_acc = float(gpa.VAcc) if gpa is not None else 0.0
    course = np.radians(float(gps.GCrs))
    speed = float(gps.Spd)
    velocity_enu = np.array([speed * np.sin(course), speed * np.cos(course), -float(gps.VZ)])
    return GpsFix(
        t_ns=int(gps.TimeUS) * 1000,
        latitude_deg=float(gps.Lat),
        longitude_deg=float(gps.Lng),
        altitude_m=float(gps.Alt) - undulation_m,
        horizontal_accuracy_m=max(h_acc, MIN_ACCURACY_M),
        vertical_accuracy_m=max(v_acc, MIN_ACCURACY_M),
        velocity_enu_mps=velocity_enu,
        num_satellites=int(gps.NSats),
    )


def _reference_state(msg) -> NavState:
    R_ned_frd = rotation_from_rpy(np.radians(msg.Roll), np.radians(msg.Pitch), np.radians(msg.Yaw))
    position_enu = ned_to_enu(np.array([msg.PN, msg.PE, msg.PD], dtype=float))
    return NavState(
        t_ns=int(msg.TimeUS) * 1000,
        T_world_body=make_transform(rotation_ned_frd_to_enu_flu(R_ned_frd), position_enu),
        velocity_world_mps=ned_to_enu(np.array([msg.VN, msg.VE, msg.VD], dtype=float)),
        gyro_bias_radps=frd_to_flu(np.radians([msg.GX, msg.GY, msg.GZ]) / 100.0),
    )


def open_dataflash(path: Path | str, error: type[DataError] = AutopilotLogError):
    """Opens a DataFlash log with pymavlink.

    Raises:
        ``error`` (AutopilotLogError by default): the file is missing or pymavlink cannot open it.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such log file")
    try:
        return mavutil.mavlink_connection(str(path))
    except Exception as cause:  # pymavlink raises many kinds on a bad header
        raise error(f"{path}: pymavlink cannot open it ({cause})") from None


def read_dataflash(path: Path | str, imu_instance: int = 0, core: int | None = None) -> FlightLog:
    """Reads IMU, GPS, EKF3 reference and parameters from an ArduPilot DataFlash log.

    Args:
        path: the ``.bin`` log.
        imu_instance: which IMU (``I`` field) to return.
        core: EKF3 core for the reference; None = the primary core (most frequent XKF4 ``PI``), else 0.

    Raises:
        AutopilotLogError: when the file is missing or pymavlink cannot open it.
    """
    path = Path(path)
    connection = open_dataflash(path)
    log = FlightLog(path=path)
    xkf1: dict[int, list] = {}
    primary: Counter = Counter()
    pending_gps = None
    wanted = ["IMU", "GPS", "GPA", "XKF1", "XKF4", "ORGN", "PARM"]
    while True:
        msg = connection.recv_match(type=wanted)
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "IMU":
            if int(msg.I) != imu_instance:
                continue
            sample = ImuSample(
                int(msg.TimeUS) * 1000,
                frd_to_flu(np.array([msg.GyrX, msg.GyrY, msg.GyrZ], dtype=float)),
                frd_to_flu(np.array([msg.AccX, msg.AccY, msg.AccZ], dtype=float)),
            )
            log.imu.append(sample)
        elif kind == "GPS":
            if int(getattr(msg, "I", 0)) != 0:
                continue
            if pending_gps is not None:  # a GPS without its GPA: keep it with default accuracy
                log.gps.append(_gps_fix(pending_gps, None))
            pending_gps = msg if int(msg.Status) >= 3 else None
            if pending_gps is None:
                log.skipped["gps_no_3d_fix"] += 1
        elif kind == "GPA":
            if pending_gps is not None and int(getattr(msg, "I", 0)) == 0:
                log.gps.append(_gps_fix(pending_gps, msg))
                pending_gps = None
        elif kind == "XKF1":
            xkf1.setdefault(int(msg.C), []).append(msg)
        elif kind == "XKF4":
            primary[int(msg.PI)] += 1
        elif kind == "ORGN":
            if int(msg.Type) == 0 and log.origin_wgs84 is None:
                log.origin_wgs84 = (float(msg.Lat), float(msg.Lng), float(msg.Alt))
        elif kind == "PARM":
            log.parameters[str(msg.Name)] = float(msg.Value)
    if pending_gps is not None:
        log.gps.append(_gps_fix(pending_gps, None))
    if log.origin_wgs84 is not None and log.gps:
        # ORGN's altitude is above mean sea level, like GPS Alt: move it to the ellipsoid with the same Und.
        first = log.gps[0]
        lat, lon, alt_msl = log.origin_wgs84
        connection.rewind()
        gpa = connection.recv_match(type="GPA")
        undulation = float(gpa.Und) if gpa is not None else 0.0
        log.origin_wgs84 = (lat, lon, alt_msl - undulation)
        log.tangent_plane = LocalTangentPlane(*log.origin_wgs84)
        logger.debug("first fix %.7f %.7f", first.latitude_deg, first.longitude_deg)
    log.reference_core = core if core is not None else (primary.most_common(1)[0][0] if primary else 0)
    log.reference = [_reference_state(msg) for msg in xkf1.get(log.reference_core, [])]
    logger.info(
        "%s: %d IMU samples, %d GPS fixes, %d XKF1 states (core %d)",
        path.name,
        len(log.imu),
        len(log.gps),
        len(log.reference),
        log.reference_core,
    )
    return log

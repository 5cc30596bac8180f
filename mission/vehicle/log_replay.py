"""ArduPilot DataFlash logs replayed as a telemetry source and an IMU/GPS source (pymavlink reads the log).

The sensor side (IMU -> :class:`ImuSample`, GPS -> :class:`GpsFix`, EKF3 reference -> :class:`NavState`)
is :func:`mapping.autopilot_logs.read_dataflash`; this module adds what a ground station would have seen
as telemetry: attitude (ATT), position (POS), flight modes (MODE), arming (ARM), battery (BAT), RC in/out
(RCIN/RCOU), the mission (CMD) and text messages (MSG), with Sylvan's frames and SI units. Times are
``TimeUS * 1000`` (ns since autopilot boot), the clock of the sensor messages too.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.autopilot_logs import AutopilotLogError, FlightLog, open_dataflash, read_dataflash
from mapping.errors import DataError
from mapping.frames import rotation_from_rpy, rotation_ned_frd_to_enu_flu
from mapping.messages import Message, merge_by_time
from mission.vehicle.mavlink_io import mavutil
from mission.vehicle.mission_transfer import MissionItem

log = logging.getLogger(__name__)

TELEMETRY_TYPES = ["ATT", "POS", "MODE", "ARM", "BAT", "RCIN", "RCOU", "CMD", "MSG"]


class LogReplayError(DataError):
    """The log cannot be read or holds no telemetry; the message names the file."""


@dataclass(frozen=True)
class AttitudeRecord:
    """ATT: attitude of the FRD body in NED (rad), and the same as ``R_world_body`` (FLU body in ENU)."""

    t_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    R_world_body: np.ndarray


@dataclass(frozen=True)
class PositionRecord:
    """POS: WGS84 position (altitude above mean sea level, m) and height above home (m)."""

    t_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_msl_m: float
    relative_altitude_m: float


@dataclass
class LogTelemetry:
    """Everything telemetry-like in one log, each list in time order.

    Attributes:
        attitude, position: ATT and POS records.
        modes: (t_ns, mode name, reason number) for each MODE record.
        arming: (t_ns, armed) for each ARM record.
        battery: (t_ns, voltage_v, current_a, remaining_percent).
        rc_in, rc_out: (t_ns, PWM per channel) from RCIN / RCOU.
        mission: the mission (CMD) without ArduPilot's home item 0.
        texts: (t_ns, text) of MSG records; ``firmware`` is the first that names the autopilot.
    """

    attitude: list[AttitudeRecord] = field(default_factory=list)
    position: list[PositionRecord] = field(default_factory=list)
    modes: list[tuple[int, str, int]] = field(default_factory=list)
    arming: list[tuple[int, bool]] = field(default_factory=list)
    battery: list[tuple[int, float, float, int]] = field(default_factory=list)
    rc_in: list[tuple[int, tuple[int, ...]]] = field(default_factory=list)
    rc_out: list[tuple[int, tuple[int, ...]]] = field(default_factory=list)
    mission: list[MissionItem] = field(default_factory=list)
    texts: list[tuple[int, str]] = field(default_factory=list)
    firmware: str = ""

    @property
    def duration_s(self) -> float:
        times = [r.t_ns for r in self.attitude] + [r.t_ns for r in self.position]
        return (max(times) - min(times)) * 1e-9 if times else 0.0


def _mode_name(number: int, firmware: str) -> str:
    if firmware.startswith("ArduPlane"):
        table = mavutil.mode_mapping_apm
    elif firmware.startswith("ArduRover") or firmware.startswith("ArduSub"):
        table = {}
    else:
        table = mavutil.mode_mapping_acm
    return table.get(number, f"MODE{number}")


def _channels(msg) -> tuple[int, ...]:
    values = []
    for i in range(1, 33):
        value = getattr(msg, f"C{i}", None)
        if value is None:
            break
        values.append(int(value))
    return tuple(values)


def read_telemetry(path: Path | str) -> LogTelemetry:
    """Reads the telemetry-like records of a DataFlash log in one pass.

    Raises:
        LogReplayError: missing file, unreadable, or no ATT/POS records at all.
    """
    connection = open_dataflash(path, LogReplayError)
    telemetry = LogTelemetry()
    commands: dict[int, MissionItem] = {}
    pending_modes: list[tuple[int, int, int]] = []
    try:
        while (msg := connection.recv_match(type=TELEMETRY_TYPES)) is not None:
            kind = msg.get_type()
            t_ns = int(msg.TimeUS) * 1000
            if kind == "ATT":
                roll, pitch, yaw = (math.radians(v) for v in (msg.Roll, msg.Pitch, msg.Yaw))
                R = rotation_ned_frd_to_enu_flu(rotation_from_rpy(roll, pitch, yaw))
                telemetry.attitude.append(AttitudeRecord(t_ns, roll, pitch, yaw, R))
            elif kind == "POS":
                telemetry.position.append(
                    PositionRecord(
                        t_ns, float(msg.Lat), float(msg.Lng), float(msg.Alt), float(msg.RelHomeAlt)
                    )
                )
            elif kind == "MODE":
                pending_modes.append((t_ns, int(msg.ModeNum), int(msg.Rsn)))
            elif kind == "ARM":
                telemetry.arming.append((t_ns, bool(msg.ArmState)))
            elif kind == "BAT":
                telemetry.battery.append(
                    (t_ns, float(msg.Volt), float(msg.Curr), int(getattr(msg, "RemPct", -1)))
                )
            elif kind == "RCIN":
                telemetry.rc_in.append((t_ns, _channels(msg)))
            elif kind == "RCOU":
                telemetry.rc_out.append((t_ns, _channels(msg)))
            elif kind == "CMD":
                commands[int(msg.CNum)] = MissionItem(
                    int(msg.CId), float(msg.Lat), float(msg.Lng), float(msg.Alt), int(msg.Frame),
                    float(msg.Prm1), float(msg.Prm2), float(msg.Prm3), float(msg.Prm4),
                )  # fmt: skip
            elif kind == "MSG":
                text = str(msg.Message)
                telemetry.texts.append((t_ns, text))
                if not telemetry.firmware and text.startswith(
                    ("ArduCopter", "ArduPlane", "ArduRover", "ArduSub")
                ):
                    telemetry.firmware = text
    except Exception as error:  # a corrupt tail: keep what was read, say so
        log.warning("%s: stopped reading at a corrupt record (%s)", path, error)
    telemetry.modes = [
        (t, _mode_name(number, telemetry.firmware), reason) for t, number, reason in pending_modes
    ]
    telemetry.mission = [commands[n] for n in sorted(commands) if n > 0]
    if not telemetry.attitude and not telemetry.position:
        raise LogReplayError(f"{path}: no ATT or POS records (not an ArduPilot DataFlash log?)")
    return telemetry


class LogReplay:
    """A DataFlash log as a telemetry source and a sensor-message source.

    Args:
        path: the ``.bin`` log.
        imu_instance: which IMU the sensor stream uses.
    """

    def __init__(self, path: Path | str, imu_instance: int = 0) -> None:
        self.path = Path(path)
        self.imu_instance = imu_instance
        self.telemetry = read_telemetry(self.path)
        self._flight_log: FlightLog | None = None
        self._attitude_t = [r.t_ns for r in self.telemetry.attitude]
        self._position_t = [r.t_ns for r in self.telemetry.position]

    @property
    def flight_log(self) -> FlightLog:
        """IMU, GPS and the EKF3 reference (read on first use, with :func:`read_dataflash`)."""
        if self._flight_log is None:
            try:
                self._flight_log = read_dataflash(self.path, imu_instance=self.imu_instance)
            except AutopilotLogError as error:
                raise LogReplayError(str(error)) from None
        return self._flight_log

    def sensor_messages(self) -> Iterator[Message]:
        """ImuSample and GpsFix messages merged in time order (the estimator's input)."""
        return merge_by_time(self.flight_log.imu, self.flight_log.gps)

    def mode_at(self, t_ns: int) -> str | None:
        """The flight mode in force at ``t_ns`` (None before the first MODE record)."""
        current = None
        for t, name, _ in self.telemetry.modes:
            if t > t_ns:
                break
            current = name
        return current

    def attitude_at(self, t_ns: int) -> AttitudeRecord | None:
        """The ATT record nearest to ``t_ns``."""
        return _nearest(self.telemetry.attitude, self._attitude_t, t_ns)

    def position_at(self, t_ns: int) -> PositionRecord | None:
        """The POS record nearest to ``t_ns``."""
        return _nearest(self.telemetry.position, self._position_t, t_ns)


def _nearest(records: list, times: list[int], t_ns: int):
    if not records:
        return None
    i = bisect.bisect_left(times, t_ns)
    candidates = [j for j in (i - 1, i) if 0 <= j < len(records)]
    return records[min(candidates, key=lambda j: abs(times[j] - t_ns))]

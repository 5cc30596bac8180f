"""What the vehicle reports, in Sylvan's frames and SI units, and waits on it (MAVSDK's telemetry plugin).

Frames: world ENU / body FLU (``*_enu_*`` names); MAVLink's LOCAL_NED / FRD are converted here with
:mod:`mapping.frames`. The local NED origin is the vehicle's EKF origin; altitudes called ``relative`` are
above home (ArduPilot: where it armed). Every wait has a deadline (wall seconds) and ends early when the
vehicle's heartbeat is lost (see :meth:`mission.vehicle.connection.Connection.wait`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.frames import ned_to_enu, rotation_from_rpy, rotation_ned_frd_to_enu_flu
from mapping.messages import ImuSample
from mission.vehicle.connection import Connection
from mission.vehicle.mavlink_io import mavlink, mavutil
from mission.vehicle.sensors import imu_from_highres, imu_from_raw


@dataclass(frozen=True)
class TelemetrySnapshot:
    """The vehicle's latest telemetry at one moment (None where that message has not arrived).

    Attributes:
        mode: flight mode name (ArduCopter), armed: motors armed.
        position_enu_m, velocity_enu_mps: LOCAL_POSITION_NED re-expressed in world ENU.
        R_world_body: ATTITUDE as the rotation of the FLU body in ENU.
        roll_rad, pitch_rad, yaw_rad: ATTITUDE as sent (FRD body in NED).
        latitude_deg, longitude_deg, altitude_m: GLOBAL_POSITION_INT (altitude above mean sea level).
        relative_altitude_m: GLOBAL_POSITION_INT.relative_alt, above home.
        gps_fix_type, satellites: GPS_RAW_INT.
        battery_voltage_v: SYS_STATUS.
        landed_state: EXTENDED_SYS_STATE (MAV_LANDED_STATE value).
    """

    mode: str | None
    armed: bool
    position_enu_m: np.ndarray | None
    velocity_enu_mps: np.ndarray | None
    R_world_body: np.ndarray | None
    roll_rad: float | None
    pitch_rad: float | None
    yaw_rad: float | None
    latitude_deg: float | None
    longitude_deg: float | None
    altitude_m: float | None
    relative_altitude_m: float | None
    gps_fix_type: int | None
    satellites: int | None
    battery_voltage_v: float | None
    landed_state: int | None


class Telemetry:
    """The vehicle's state read from its latest messages on ``connection``."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection

    @property
    def mode(self) -> str | None:
        """The flight mode name of the latest HEARTBEAT (ArduCopter), None before the first."""
        hb = self.connection.message("HEARTBEAT")
        return None if hb is None else mavutil.mode_mapping_acm.get(hb.custom_mode, f"MODE{hb.custom_mode}")

    @property
    def armed(self) -> bool:
        """The latest HEARTBEAT says the motors are armed."""
        hb = self.connection.message("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def snapshot(self) -> TelemetrySnapshot:
        """The latest telemetry, converted to Sylvan's frames and SI units."""
        m = self.connection.message
        local, att, glob, gps, sys, ext = (
            m("LOCAL_POSITION_NED"),
            m("ATTITUDE"),
            m("GLOBAL_POSITION_INT"),
            m("GPS_RAW_INT"),
            m("SYS_STATUS"),
            m("EXTENDED_SYS_STATE"),
        )
        R = (
            None
            if att is None
            else rotation_ned_frd_to_enu_flu(rotation_from_rpy(att.roll, att.pitch, att.yaw))
        )
        return TelemetrySnapshot(
            mode=self.mode,
            armed=self.armed,
            position_enu_m=None if local is None else ned_to_enu([local.x, local.y, local.z]),
            velocity_enu_mps=None if local is None else ned_to_enu([local.vx, local.vy, local.vz]),
            R_world_body=R,
            roll_rad=None if att is None else att.roll,
            pitch_rad=None if att is None else att.pitch,
            yaw_rad=None if att is None else att.yaw,
            latitude_deg=None if glob is None else glob.lat * 1e-7,
            longitude_deg=None if glob is None else glob.lon * 1e-7,
            altitude_m=None if glob is None else glob.alt * 1e-3,
            relative_altitude_m=None if glob is None else glob.relative_alt * 1e-3,
            gps_fix_type=None if gps is None else gps.fix_type,
            satellites=None if gps is None else gps.satellites_visible,
            battery_voltage_v=None if sys is None else sys.voltage_battery * 1e-3,
            landed_state=None if ext is None else ext.landed_state,
        )

    def imu_sample(self) -> ImuSample | None:
        """The latest HIGHRES_IMU (or RAW_IMU, scaled) as an :class:`ImuSample` in body FLU, SI units."""
        hi = self.connection.message("HIGHRES_IMU")
        if hi is not None:
            return imu_from_highres(hi)
        raw = self.connection.message("RAW_IMU")
        return None if raw is None else imu_from_raw(raw)

    # ---------------------------------------------------------------------------------- waiting
    def wait_relative_altitude(self, altitude_m: float, tolerance_m: float, timeout_s: float) -> float:
        """Waits until the height above home is within ``tolerance_m`` of ``altitude_m``; returns it (m).

        Raises:
            VehicleTimeoutError, VehicleLinkError: not within ``timeout_s``, or the heartbeat was lost.
        """

        def close():
            glob = self.connection.message("GLOBAL_POSITION_INT")
            return glob is not None and abs(glob.relative_alt * 1e-3 - altitude_m) <= tolerance_m

        self.connection.wait(
            close, timeout_s, f"GLOBAL_POSITION_INT within {tolerance_m} m of {altitude_m} m above home"
        )
        return self.connection.message("GLOBAL_POSITION_INT").relative_alt * 1e-3

    def wait_position_enu(self, position_enu_m, tolerance_m: float, timeout_s: float) -> np.ndarray:
        """Waits until LOCAL_POSITION_NED is within ``tolerance_m`` of the world ENU target; returns it (m).

        Raises:
            VehicleTimeoutError, VehicleLinkError: not within ``timeout_s``, or the heartbeat was lost.
        """
        target = np.asarray(position_enu_m, dtype=float)

        def close():
            local = self.connection.message("LOCAL_POSITION_NED")
            return (
                local is not None
                and np.linalg.norm(ned_to_enu([local.x, local.y, local.z]) - target) <= tolerance_m
            )

        self.connection.wait(
            close,
            timeout_s,
            f"LOCAL_POSITION_NED within {tolerance_m} m of ENU {np.round(target, 2).tolist()}",
        )
        return self.snapshot().position_enu_m

    def wait_armed(self, timeout_s: float) -> None:
        """Waits until the heartbeat says armed."""
        self.connection.wait(lambda: self.armed, timeout_s, "armed HEARTBEAT")

    def wait_disarmed(self, timeout_s: float) -> None:
        """Waits until the vehicle reports disarmed (after a landing, ArduCopter disarms by itself)."""
        self.connection.wait(lambda: not self.armed, timeout_s, "disarmed HEARTBEAT")

    def wait_mode(self, mode: str, timeout_s: float) -> None:
        """Waits until the heartbeat shows flight mode ``mode`` (ArduCopter name)."""
        self.connection.wait(lambda: self.mode == mode, timeout_s, f"HEARTBEAT in mode {mode}")

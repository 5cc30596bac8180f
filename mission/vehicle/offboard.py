"""GUIDED-mode targets streamed to the vehicle: position, or velocity with yaw or yaw rate (MAVSDK offboard).

Targets are SET_POSITION_TARGET_LOCAL_NED; the API speaks world ENU (m, m/s) and yaw CCW from east (rad),
converted to NED here with :mod:`mapping.frames`. ArduCopter follows them in GUIDED only, and stops after
3 s without a velocity target: re-send velocities at >= 1 Hz.
"""

from __future__ import annotations

import time

import numpy as np

from mapping.frames import enu_to_ned, yaw_enu_to_ned
from mission.vehicle.connection import Connection
from mission.vehicle.mavlink_io import mavlink

_IGNORE_POSITION = 0b111
_IGNORE_VELOCITY = 0b111_000
_IGNORE_ACCEL = 0b111_000_000
MASK_POSITION_ONLY = (  # use x y z and yaw; ignore velocity, acceleration, yaw rate
    _IGNORE_VELOCITY | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
MASK_VELOCITY_ONLY = (  # use vx vy vz and yaw rate; ignore position, acceleration, yaw
    _IGNORE_POSITION | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
MASK_VELOCITY_YAW = (  # use vx vy vz and yaw; ignore position, acceleration, yaw rate
    _IGNORE_POSITION | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


class Offboard:
    """Position and velocity targets to the vehicle on ``connection`` (sent once each; nothing is awaited)."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection

    def set_position_enu(self, position_enu_m, yaw_enu_rad: float | None = None) -> None:
        """Position target in world ENU (m) relative to the EKF origin; yaw CCW from east (rad), or kept."""
        p = enu_to_ned(np.asarray(position_enu_m, dtype=float))
        mask = MASK_POSITION_ONLY | (
            mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE if yaw_enu_rad is None else 0
        )
        yaw = 0.0 if yaw_enu_rad is None else yaw_enu_to_ned(yaw_enu_rad)
        self._position_target(mask, p, np.zeros(3), yaw, 0.0)

    def set_velocity_enu(
        self, velocity_enu_mps, yaw_rate_enu_radps: float = 0.0, yaw_enu_rad: float | None = None
    ) -> None:
        """Velocity target in world ENU (m/s); re-send at >= 1 Hz (ArduCopter stops after 3 s).

        Args:
            velocity_enu_mps: world ENU velocity, m/s.
            yaw_rate_enu_radps: heading rate, CCW positive, rad/s (used when ``yaw_enu_rad`` is None).
            yaw_enu_rad: heading target, CCW from east, rad.
        """
        v = enu_to_ned(np.asarray(velocity_enu_mps, dtype=float))
        if yaw_enu_rad is None:
            self._position_target(MASK_VELOCITY_ONLY, np.zeros(3), v, 0.0, -float(yaw_rate_enu_radps))
        else:
            self._position_target(MASK_VELOCITY_YAW, np.zeros(3), v, yaw_enu_to_ned(yaw_enu_rad), 0.0)

    def _position_target(self, mask: int, p_ned, v_ned, yaw: float, yaw_rate: float) -> None:
        hb = self.connection.message("HEARTBEAT")
        t_ms = 0 if hb is None else int(time.monotonic() * 1000) & 0xFFFFFFFF
        self.connection.send_to_vehicle(
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=t_ms,
            coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED,
            type_mask=mask,
            x=p_ned[0],
            y=p_ned[1],
            z=p_ned[2],
            vx=v_ned[0],
            vy=v_ned[1],
            vz=v_ned[2],
            afx=0,
            afy=0,
            afz=0,
            yaw=yaw,
            yaw_rate=yaw_rate,
        )

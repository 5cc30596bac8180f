"""A companion computer's pose estimate (e.g. VIO) sent to the autopilot for GPS-denied flight.

ArduPilot's EKF3 fuses it as external navigation (EK3_SRC1_POSXY = 6, ExternalNav) from ODOMETRY messages,
as MAVSDK's mocap plugin sends them.
"""

from __future__ import annotations

import math

from mapping.frames import enu_to_ned, flu_to_frd, quat_wxyz_from_rotation, transform_enu_flu_to_ned_frd
from mapping.messages import NavState
from mission.vehicle.connection import Connection
from mission.vehicle.mavlink_io import mavlink


class ExternalNav:
    """Sends pose estimates to the vehicle on ``connection``."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection

    def send_odometry(self, nav_state: NavState, quality_percent: int = 100) -> None:
        """Sends ``nav_state`` (world ENU / body FLU) as ODOMETRY.

        The pose goes out as the FRD body in LOCAL_FRD/NED, the velocity in the body FRD frame, the pose
        covariance (when ``nav_state`` has one) with x and y swapped from ENU to NED.

        Args:
            nav_state: the estimate; ``t_ns`` becomes ``time_usec``.
            quality_percent: 0 (invalid) to 100 (best), as MAVLink's ``quality``.
        """
        T_ned_frd = transform_enu_flu_to_ned_frd(nav_state.T_world_body)
        R = T_ned_frd[:3, :3]
        v_body = R.T @ enu_to_ned(nav_state.velocity_world_mps)
        rates = flu_to_frd(nav_state.angular_velocity_body_radps)
        pose_cov = [math.nan] + [0.0] * 20
        if nav_state.covariance is not None:
            c = nav_state.covariance
            pose_cov = [0.0] * 21
            pose_cov[0], pose_cov[6], pose_cov[11] = c[1, 1], c[0, 0], c[2, 2]  # ENU x/y swap to NED
            pose_cov[15], pose_cov[18], pose_cov[20] = c[3, 3], c[4, 4], c[5, 5]
        self.connection.io.send(
            "ODOMETRY",
            time_usec=nav_state.t_ns // 1000,
            frame_id=mavlink.MAV_FRAME_LOCAL_FRD,
            child_frame_id=mavlink.MAV_FRAME_BODY_FRD,
            x=T_ned_frd[0, 3],
            y=T_ned_frd[1, 3],
            z=T_ned_frd[2, 3],
            q=quat_wxyz_from_rotation(R).tolist(),
            vx=v_body[0],
            vy=v_body[1],
            vz=v_body[2],
            rollspeed=rates[0],
            pitchspeed=rates[1],
            yawspeed=rates[2],
            pose_covariance=pose_cov,
            velocity_covariance=[math.nan] + [0.0] * 20,
            reset_counter=0,
            estimator_type=mavlink.MAV_ESTIMATOR_TYPE_VIO,
            quality=int(quality_percent),
        )

"""IMU + GPS fusion without VIO: gyro-integrated attitude driving :class:`~mapping.gps_fusion.GpsEkf`.

:class:`ImuGpsEkf` consumes :class:`~mapping.messages.ImuSample` and :class:`~mapping.messages.GpsFix`
messages in time order (as an autopilot log holds them) and returns a
:class:`~mapping.gps_fusion.FusedState` after each GPS fix once the filter has initialised (None
otherwise). The attitude ``R_odom_body`` is integrated from the gyro (gtsam ``Rot3``, zero-order hold over
each sample interval) after a static start; the specific force rotated by it predicts the EKF through
:meth:`~mapping.gps_fusion.GpsEkf.predict_acceleration`, and GPS corrects it through
:meth:`~mapping.gps_fusion.GpsEkf.update_gps` (the gating, status and reset rules are that filter's).

Frames: the odometry world is the frame the attitude is initialised in (heading ``initial_yaw_enu_rad``
from east, counter-clockwise); the EKF's yaw offset carries it to local ENU. Body is FLU.
"""

from __future__ import annotations

import gtsam
import numpy as np

from mapping.frames import LocalTangentPlane
from mapping.gps_fusion import FusedState, GpsEkf, GpsFusionConfig, is_valid_fix
from mapping.messages import GpsFix, ImuSample


class ImuGpsEkf:
    """IMU-driven variant: integrates the gyro for attitude (gtsam ``Rot3``) and predicts :class:`GpsEkf`
    on the IMU's specific force; corrects on GPS.

    Attitude is initialised from the accelerometer at a static start (roll and pitch; the gyro bias from the
    mean rate) over the samples before the first valid fix. Heading comes from ``initial_yaw_enu_rad`` (e.g. a
    compass) and is then refined by the EKF's yaw offset.

    Args:
        config: EKF tuning.
        home: local ENU origin; None = the first valid fix.
        initial_yaw_enu_rad: heading of the body x axis, counter-clockwise from east, rad.
        initial_yaw_sigma_rad: its uncertainty (overrides ``config.initial_yaw_sigma_rad``) when given.
        max_imu_gap_s: longer IMU gaps are not integrated (counted as ``imu_gaps``).
    """

    def __init__(
        self,
        config: GpsFusionConfig | None = None,
        home: LocalTangentPlane | None = None,
        initial_yaw_enu_rad: float = 0.0,
        initial_yaw_sigma_rad: float | None = None,
        max_imu_gap_s: float = 0.2,
    ) -> None:
        config = config or GpsFusionConfig()
        if initial_yaw_sigma_rad is not None:
            config = config.model_copy(update={"initial_yaw_sigma_rad": initial_yaw_sigma_rad})
        self.filter = GpsEkf(config, home)
        self.initial_yaw_enu_rad = initial_yaw_enu_rad
        self.max_imu_gap_s = max_imu_gap_s
        self.R_odom_body: gtsam.Rot3 | None = None
        self.gyro_bias_radps = np.zeros(3)
        self._static: list[ImuSample] = []
        self._last: ImuSample | None = None
        self.imu_rejected = 0
        self.imu_gaps = 0

    def _initialise_attitude(self) -> None:
        f = np.mean([s.specific_force_body_mps2 for s in self._static], axis=0)
        self.gyro_bias_radps = np.mean([s.angular_velocity_body_radps for s in self._static], axis=0)
        # Roll and pitch put the measured specific force on world +z; yaw is the prior heading.
        up = f / np.linalg.norm(f)
        pitch = np.arctan2(-up[0], np.hypot(up[1], up[2]))
        roll = np.arctan2(up[1], up[2])
        self.R_odom_body = gtsam.Rot3.Ypr(self.initial_yaw_enu_rad, pitch, roll)

    def process(self, message: ImuSample | GpsFix) -> FusedState | None:
        """Consumes one message in time order; returns the estimate after a GPS fix (else None)."""
        if isinstance(message, GpsFix):
            if self.R_odom_body is None and is_valid_fix(message):
                if not self._static:
                    return None  # no IMU yet: attitude unknown
                self._initialise_attitude()
            accepted = self.filter.update_gps(message)
            return self.filter.state() if accepted or self.filter.initialised else None
        if not isinstance(message, ImuSample):
            return None
        if not message.is_finite() or (self._last is not None and message.t_ns <= self._last.t_ns):
            self.imu_rejected += 1
            return None
        if self.R_odom_body is None:
            self._static.append(message)
            self._static = self._static[-400:]
            self._last = message
            return None
        last, self._last = self._last, message
        dt_s = (message.t_ns - last.t_ns) * 1e-9
        if dt_s > self.max_imu_gap_s:
            self.imu_gaps += 1
            return None
        # Hold the previous sample over the interval (zero-order hold), as the preintegration does.
        R_mid = self.R_odom_body.compose(
            gtsam.Rot3.Expmap(0.5 * (last.angular_velocity_body_radps - self.gyro_bias_radps) * dt_s)
        )
        self.filter.predict_acceleration(message.t_ns, R_mid.matrix() @ last.specific_force_body_mps2, dt_s)
        self.R_odom_body = self.R_odom_body.compose(
            gtsam.Rot3.Expmap((last.angular_velocity_body_radps - self.gyro_bias_radps) * dt_s)
        )
        return None

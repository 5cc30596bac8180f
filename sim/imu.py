"""IMU sensor model: white noise plus random-walk biases (the Kalibr / EuRoC continuous-time model).

Discretisation at the nominal period ``dt = 1 / rate_hz`` (the convention Kalibr and gtsam use):

* measurement noise, per axis and sample: ``sigma_d = noise_density / sqrt(dt)``;
* bias random walk, per axis and sample: ``b_k = b_{k-1} + random_walk * sqrt(dt) * n_k``.

The first sample uses the initial bias; each later sample first steps the bias, then measures, so
:attr:`ImuModel.gyro_bias_radps` / :attr:`ImuModel.accel_bias_mps2` are always the biases inside the latest
sample (ground truth for estimator tests).

Feeding it from :class:`sim.quadrotor.Quadrotor`: after ``quad.step(dt, ...)``, call
``imu.measure(t_k_ns, quad.last_R_world_body, quad.last_acceleration_world_mps2,
quad.last_angular_velocity_body_radps)`` with ``t_k_ns`` the time at the START of that step; a noise-free
sample then integrates exactly back to the simulated trajectory.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.messages import ImuSample
from sim.quadrotor import GRAVITY_WORLD_MPS2


class ImuConfig(BaseModel):
    """IMU noise parameters; defaults are the EuRoC MAV ADIS16448 values.

    Attributes:
        rate_hz: sample rate, Hz.
        gyroscope_noise_density: rad/s/sqrt(Hz).
        gyroscope_random_walk: rad/s^2/sqrt(Hz).
        accelerometer_noise_density: m/s^2/sqrt(Hz).
        accelerometer_random_walk: m/s^3/sqrt(Hz).
        initial_gyro_bias_sigma_radps: per-axis sigma of the initial gyro bias draw, rad/s.
        initial_accel_bias_sigma_mps2: per-axis sigma of the initial accelerometer bias draw, m/s^2.
        initial_gyro_bias_radps: fixed initial gyro bias (body FLU, rad/s); overrides the draw when set.
        initial_accel_bias_mps2: fixed initial accelerometer bias (body FLU, m/s^2); overrides the draw.
        noise_free: no noise and zero, constant biases (exact measurements).
    """

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(200.0, gt=0.0)
    gyroscope_noise_density: float = Field(1.6968e-04, ge=0.0)
    gyroscope_random_walk: float = Field(1.9393e-05, ge=0.0)
    accelerometer_noise_density: float = Field(2.0000e-3, ge=0.0)
    accelerometer_random_walk: float = Field(3.0000e-3, ge=0.0)
    initial_gyro_bias_sigma_radps: float = Field(1.0e-3, ge=0.0)
    initial_accel_bias_sigma_mps2: float = Field(2.0e-2, ge=0.0)
    initial_gyro_bias_radps: tuple[float, float, float] | None = None
    initial_accel_bias_mps2: tuple[float, float, float] | None = None
    noise_free: bool = False

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def gyro_noise_sigma_radps(self) -> float:
        """Discrete per-sample gyro white-noise sigma, rad/s."""
        return self.gyroscope_noise_density / np.sqrt(self.period_s)

    @property
    def accel_noise_sigma_mps2(self) -> float:
        """Discrete per-sample accelerometer white-noise sigma, m/s^2."""
        return self.accelerometer_noise_density / np.sqrt(self.period_s)

    @property
    def gyro_bias_step_sigma_radps(self) -> float:
        """Per-sample gyro bias random-walk increment sigma, rad/s."""
        return self.gyroscope_random_walk * np.sqrt(self.period_s)

    @property
    def accel_bias_step_sigma_mps2(self) -> float:
        """Per-sample accelerometer bias random-walk increment sigma, m/s^2."""
        return self.accelerometer_random_walk * np.sqrt(self.period_s)


class ImuModel:
    """Produces :class:`mapping.messages.ImuSample` from true kinematics.

    Args:
        config: noise parameters.
        rng: seeded generator (``numpy.random.default_rng(seed)``); a fixed default seed when None.
    """

    def __init__(self, config: ImuConfig | None = None, rng: np.random.Generator | None = None) -> None:
        self.config = config or ImuConfig()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        cfg = self.config
        if cfg.noise_free:
            self.gyro_bias_radps = np.zeros(3)
            self.accel_bias_mps2 = np.zeros(3)
        else:
            self.gyro_bias_radps = (
                np.array(cfg.initial_gyro_bias_radps, dtype=float)
                if cfg.initial_gyro_bias_radps is not None
                else self._rng.normal(0.0, cfg.initial_gyro_bias_sigma_radps, 3)
            )
            self.accel_bias_mps2 = (
                np.array(cfg.initial_accel_bias_mps2, dtype=float)
                if cfg.initial_accel_bias_mps2 is not None
                else self._rng.normal(0.0, cfg.initial_accel_bias_sigma_mps2, 3)
            )
        self._first = True

    def measure(
        self,
        t_ns: int,
        R_world_body: np.ndarray,
        acceleration_world_mps2: np.ndarray,
        angular_velocity_body_radps: np.ndarray,
    ) -> ImuSample:
        """One IMU sample.

        Args:
            t_ns: sample time, ns.
            R_world_body: 3x3 rotation body FLU -> world ENU at the sample time.
            acceleration_world_mps2: true kinematic acceleration of the body, world ENU, m/s^2.
            angular_velocity_body_radps: true body rate, body FLU, rad/s.

        Returns:
            The sample; specific force ``R^T (a_w - g_w)`` plus bias and noise (reads +9.81 on z when
            level and at rest), gyro ``w`` plus bias and noise.
        """
        R = np.asarray(R_world_body, dtype=float)
        specific_force = R.T @ (np.asarray(acceleration_world_mps2, dtype=float) - GRAVITY_WORLD_MPS2)
        gyro = np.asarray(angular_velocity_body_radps, dtype=float).copy()
        cfg = self.config
        if cfg.noise_free:
            return ImuSample(
                t_ns=t_ns, angular_velocity_body_radps=gyro, specific_force_body_mps2=specific_force
            )
        if not self._first:
            self.gyro_bias_radps = self.gyro_bias_radps + self._rng.normal(
                0.0, cfg.gyro_bias_step_sigma_radps, 3
            )
            self.accel_bias_mps2 = self.accel_bias_mps2 + self._rng.normal(
                0.0, cfg.accel_bias_step_sigma_mps2, 3
            )
        self._first = False
        gyro = gyro + self.gyro_bias_radps + self._rng.normal(0.0, cfg.gyro_noise_sigma_radps, 3)
        specific_force = (
            specific_force + self.accel_bias_mps2 + self._rng.normal(0.0, cfg.accel_noise_sigma_mps2, 3)
        )
        return ImuSample(t_ns=t_ns, angular_velocity_body_radps=gyro, specific_force_body_mps2=specific_force)

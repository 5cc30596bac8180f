"""Rigid-body quadrotor dynamics driven by collective thrust and body-rate commands (pure numpy).

The model sits at the level ArduCopter's rate loop hands to the motors: the input is a collective thrust
along body +z (FLU) and a commanded body rate. Motor and rate-loop dynamics are lumped into first-order lags
(``thrust_time_constant_s``, ``rate_time_constant_s``). Aerodynamic drag is linear in the body-frame air
velocity (no wind).

Integration scheme (fixed, so that a noise-free IMU is exactly consistent with the trajectory). With state
``(p, v, R, w, T)`` at the start of a step of length ``dt``:

1. ``a_w = R @ [0, 0, T] / m + drag_w / m + g_w`` with ``g_w = [0, 0, -9.80665]`` (ENU, m/s^2);
   ``w_k = w`` (body FLU, rad/s).
2. ``p += v * dt + 0.5 * a_w * dt**2``; ``v += a_w * dt``; ``R = R @ so3_exp(w_k * dt)``.
3. ``w`` and ``T`` move toward their (clamped) commands with exact first-order lag factors.

The values used in step 1 are kept as :attr:`Quadrotor.last_acceleration_world_mps2`,
:attr:`Quadrotor.last_angular_velocity_body_radps` and :attr:`Quadrotor.last_R_world_body` (the rotation at
the START of the step), so an IMU sample ``f_b = R_k^T (a_w - g_w)``, ``gyro = w_k`` stamped at the start
of the step integrates back to the same trajectory (the gtsam preintegration convention: a sample at
``t_k`` holds over ``[t_k, t_k + dt)``).

``R`` is re-orthonormalised (SVD projection onto SO(3)) every ``REORTHONORMALISE_EVERY`` steps; the
correction is at the 1e-15 level, far below anything an IMU integrator could notice.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mapping.frames import make_transform, so3_exp

logger = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.80665
GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -GRAVITY_MPS2])  # ENU
REORTHONORMALISE_EVERY = 200


def clamp(value: float, low: float, high: float) -> float:
    """``value`` limited to [low, high] (NaN stays NaN): ``np.clip``'s result for one number at a tenth of
    its cost, which matters in the 200 Hz physics and control loops."""
    return low if value < low else high if value > high else value


class QuadrotorConfig(BaseModel):
    """Physical parameters of the simulated quadrotor.

    Attributes:
        mass_kg: total mass, kg.
        max_thrust_to_weight: maximum collective thrust over weight (m g).
        min_thrust_fraction: lowest collective thrust as a fraction of the maximum (motors at idle).
        drag_body_nspm: linear drag coefficient per body FLU axis, N per m/s of body-frame velocity.
        max_tilt_deg: largest lean angle the controller may command, degrees.
        max_body_rate_radps: per-axis limit on the body rate, rad/s (commands and state are clamped).
        rate_time_constant_s: first-order lag of the body rate toward its command (motors + rate loop), s.
        thrust_time_constant_s: first-order lag of the collective thrust toward its command, s (0 = instant).
        radius_m: radius of the collision sphere around the body origin, m.
    """

    model_config = ConfigDict(extra="forbid")

    mass_kg: float = Field(1.5, gt=0.0)
    max_thrust_to_weight: float = Field(2.5, gt=1.0)
    min_thrust_fraction: float = Field(0.05, ge=0.0, lt=1.0)
    drag_body_nspm: tuple[float, float, float] = (0.25, 0.25, 0.4)
    max_tilt_deg: float = Field(35.0, gt=0.0, lt=89.0)
    max_body_rate_radps: float = Field(3.5, gt=0.0)
    rate_time_constant_s: float = Field(0.05, gt=0.0)
    thrust_time_constant_s: float = Field(0.02, ge=0.0)
    radius_m: float = Field(0.25, gt=0.0)

    @model_validator(mode="after")
    def _check_drag(self) -> QuadrotorConfig:
        if any(c < 0.0 for c in self.drag_body_nspm):
            raise ValueError(f"drag_body_nspm must be non-negative, got {self.drag_body_nspm}")
        return self

    @property
    def hover_thrust_n(self) -> float:
        """Thrust that balances gravity, N."""
        return self.mass_kg * GRAVITY_MPS2

    @property
    def max_thrust_n(self) -> float:
        """Largest collective thrust, N."""
        return self.max_thrust_to_weight * self.hover_thrust_n

    @property
    def min_thrust_n(self) -> float:
        """Smallest collective thrust while armed, N."""
        return self.min_thrust_fraction * self.max_thrust_n


@dataclass
class QuadrotorState:
    """Kinematic state of the body (FLU) in the world (ENU).

    Attributes:
        position_world_m: body origin in world ENU, m.
        velocity_world_mps: body origin velocity in world ENU, m/s.
        R_world_body: 3x3 rotation taking body FLU coordinates to world ENU.
        angular_velocity_body_radps: body rate in body FLU, rad/s.
        thrust_n: collective thrust currently produced along body +z, N.
    """

    position_world_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_world_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_world_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    angular_velocity_body_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_n: float = 0.0

    def __post_init__(self) -> None:
        self.position_world_m = np.array(self.position_world_m, dtype=float).reshape(3)
        self.velocity_world_mps = np.array(self.velocity_world_mps, dtype=float).reshape(3)
        self.R_world_body = np.array(self.R_world_body, dtype=float).reshape(3, 3)
        self.angular_velocity_body_radps = np.array(self.angular_velocity_body_radps, dtype=float).reshape(3)
        self.thrust_n = float(self.thrust_n)

    @property
    def T_world_body(self) -> np.ndarray:
        """4x4 pose of the body in the world."""
        return make_transform(self.R_world_body, self.position_world_m)

    @property
    def yaw_rad(self) -> float:
        """Heading of body +x, counter-clockwise from east (ENU), rad."""
        return float(np.arctan2(self.R_world_body[1, 0], self.R_world_body[0, 0]))

    @property
    def tilt_rad(self) -> float:
        """Angle between body +z and world up, rad."""
        return float(np.arccos(np.clip(self.R_world_body[2, 2], -1.0, 1.0)))

    def copy(self) -> QuadrotorState:
        return QuadrotorState(
            self.position_world_m.copy(),
            self.velocity_world_mps.copy(),
            self.R_world_body.copy(),
            self.angular_velocity_body_radps.copy(),
            self.thrust_n,
        )


def _project_to_so3(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    R_fixed = u @ vt
    if np.linalg.det(R_fixed) < 0.0:
        u[:, -1] *= -1.0
        R_fixed = u @ vt
    return R_fixed


class Quadrotor:
    """A quadrotor stepped by the simulator at the IMU rate.

    Args:
        config: physical parameters.
        state: initial state (default: at the origin, level, facing east, at rest, flying; the simulator
            calls :meth:`land_at` to put it on the ground).
    """

    def __init__(self, config: QuadrotorConfig | None = None, state: QuadrotorState | None = None) -> None:
        self.config = config or QuadrotorConfig()
        self._drag_body = np.asarray(self.config.drag_body_nspm, dtype=float)
        self.reset(state or QuadrotorState())

    # ------------------------------------------------------------------------------------------ state
    @property
    def hover_thrust_n(self) -> float:
        """Thrust that balances gravity, N."""
        return self.config.hover_thrust_n

    @property
    def max_thrust_n(self) -> float:
        return self.config.max_thrust_n

    def reset(self, state: QuadrotorState) -> None:
        """Replaces the state (copied); clears the landed flag and the last-step quantities."""
        self.state = state.copy()
        self.landed = False
        self._steps = 0
        self.last_R_world_body = self.state.R_world_body.copy()
        self.last_acceleration_world_mps2 = np.zeros(3)
        self.last_angular_velocity_body_radps = self.state.angular_velocity_body_radps.copy()

    def stop(self) -> None:
        """Kills all motion (crash or touchdown): zero velocity, body rate and last acceleration."""
        self.state.velocity_world_mps[:] = 0.0
        self.state.angular_velocity_body_radps[:] = 0.0
        self.last_acceleration_world_mps2 = np.zeros(3)
        self.last_angular_velocity_body_radps = np.zeros(3)

    def land_at(self, z_m: float) -> None:
        """Puts the vehicle on the ground: body origin at height ``z_m`` (ENU), level, yaw kept, at rest.

        While landed, :meth:`step` holds the vehicle still (the ground reaction cancels gravity, so an IMU
        reads +g on body z) until the commanded thrust exceeds the weight, which lifts it off.

        Args:
            z_m: world ENU height of the body origin when resting on the ground, m.
        """
        yaw = self.state.yaw_rad
        c, s = np.cos(yaw), np.sin(yaw)
        self.state.R_world_body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.state.position_world_m[2] = float(z_m)
        self.stop()
        self.landed = True

    # ------------------------------------------------------------------------------------------- step
    def acceleration_world(self, state: QuadrotorState) -> np.ndarray:
        """World ENU acceleration (m/s^2) of a free-flying vehicle in ``state`` with its current thrust."""
        R = state.R_world_body
        thrust_w = R[:, 2] * state.thrust_n
        drag_w = -R @ (self._drag_body * (R.T @ state.velocity_world_mps))
        return (thrust_w + drag_w) / self.config.mass_kg + GRAVITY_WORLD_MPS2

    def step(self, dt_s: float, thrust_cmd_n: float, body_rate_cmd_radps: np.ndarray) -> None:
        """Advances the state by ``dt_s`` with the fixed scheme described in the module docstring.

        Args:
            dt_s: step length, s (the IMU period).
            thrust_cmd_n: commanded collective thrust along body +z, N; clamped to [min, max] thrust.
            body_rate_cmd_radps: commanded body rate, body FLU, rad/s; clamped per axis.
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        cfg = self.config
        s = self.state
        thrust_cmd = float(clamp(thrust_cmd_n, cfg.min_thrust_n, cfg.max_thrust_n))
        limit = cfg.max_body_rate_radps
        rate_cmd = np.minimum(np.maximum(np.asarray(body_rate_cmd_radps, dtype=float), -limit), limit)

        self.last_R_world_body = s.R_world_body.copy()
        if self.landed:
            # The ground holds the vehicle until the thrust could lift it.
            if s.thrust_n <= cfg.hover_thrust_n:
                self.last_acceleration_world_mps2 = np.zeros(3)
                self.last_angular_velocity_body_radps = np.zeros(3)
                s.thrust_n = self._lag(s.thrust_n, thrust_cmd, dt_s, cfg.thrust_time_constant_s)
                return
            self.landed = False
            logger.debug("lift-off at z=%.3f m", s.position_world_m[2])

        a_w = self.acceleration_world(s)
        w_k = s.angular_velocity_body_radps.copy()
        self.last_acceleration_world_mps2 = a_w
        self.last_angular_velocity_body_radps = w_k

        s.position_world_m = s.position_world_m + s.velocity_world_mps * dt_s + 0.5 * a_w * dt_s**2
        s.velocity_world_mps = s.velocity_world_mps + a_w * dt_s
        s.R_world_body = s.R_world_body @ so3_exp(w_k * dt_s)
        self._steps += 1
        if self._steps % REORTHONORMALISE_EVERY == 0:
            s.R_world_body = _project_to_so3(s.R_world_body)

        s.angular_velocity_body_radps = np.minimum(
            np.maximum(self._lag(w_k, rate_cmd, dt_s, cfg.rate_time_constant_s), -limit), limit
        )
        s.thrust_n = self._lag(s.thrust_n, thrust_cmd, dt_s, cfg.thrust_time_constant_s)

    @staticmethod
    def _lag(value, target, dt_s: float, tau_s: float):
        """Exact discrete first-order lag; tau 0 jumps to the target."""
        if tau_s <= 0.0:
            return target
        alpha = 1.0 - np.exp(-dt_s / tau_s)
        return value + alpha * (target - value)

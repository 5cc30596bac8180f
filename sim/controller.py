"""Cascaded multicopter controller in the spirit of ArduCopter's GUIDED, ALT_HOLD and STABILIZE modes.

Cascade: position (sqrt controller, P) -> velocity (PI + drag feed-forward) -> acceleration -> thrust vector
(tilt limit, altitude priority) -> attitude (tilt-prioritised P) -> body-rate command for
:class:`sim.quadrotor.Quadrotor`. Frames: world ENU, body FLU; yaw is the heading of body +x,
counter-clockwise from east (ENU), wrapped with :func:`mapping.frames.wrap_angle`.

Setpoints:

* :class:`PositionSetpoint` (GUIDED position target), :class:`mapping.messages.VelocitySetpoint` (GUIDED
  velocity target, the command the navigator sends).
* :class:`StickInput` (RC sticks, PWM 1000-2000, 1500 centre), in ``ALT_HOLD`` or ``STABILIZE`` mode.
  ArduCopter RC conventions, mapped to FLU/ENU:

  - ch1 roll: PWM > 1500 = stick right = roll right = positive roll about body +x (FLU), fly right (-y).
  - ch2 pitch: PWM < 1500 = stick forward = nose down = positive pitch about body +y (FLU, left axis),
    fly forward (+x). (In FRD nose down is negative pitch; in FLU it is positive.)
  - ch3 throttle: ALT_HOLD: outside ``1500 +- throttle_deadzone_pwm`` commands climb (above) or descent
    (below) rate up to the speed limits; inside it holds the altitude where the stick returned.
    STABILIZE: thrust = (PWM - 1000) / 1000 * max thrust (so hover is at ``hover_throttle_pwm``).
  - ch4 yaw: PWM > 1500 = stick right = yaw clockwise seen from above = NEGATIVE ENU yaw rate.

Tuning (defaults, for the default :class:`sim.quadrotor.QuadrotorConfig`): attitude P 5 rad/s per rad
against the 0.05 s rate lag (a critically damped pair of poles at -10 rad/s); horizontal velocity P 2 1/s
with an integral (0.5 1/s^2, run only within 0.3 m/s of the target and while the acceleration
is not saturated, so it trims model errors without storing the transient) and drag feed-forward, which makes
the velocity loop close to first order with a 0.5 s time constant; position P 1 1/s behind a sqrt
controller that limits deceleration to ``position_accel_mps2``. Guaranteed (and tested): a 0 -> 3 m/s
horizontal velocity step reaches within 5 % in under 2.5 s with overshoot <= 5 %; a position step settles
to < 5 cm.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.frames import rotation_from_rpy, wrap_angle
from mapping.messages import VelocitySetpoint
from sim.quadrotor import GRAVITY_MPS2, QuadrotorConfig, QuadrotorState, clamp

logger = logging.getLogger(__name__)

OVERSHOOT_BOUND_FRACTION = 0.05  # guaranteed bound on the horizontal velocity step overshoot


class ControllerConfig(BaseModel):
    """Gains and limits of :class:`GuidedController` (see the module docstring for the tuning).

    Attributes:
        kp_pos_xy, kp_pos_z: position P gains, 1/s.
        position_accel_mps2: deceleration the position sqrt controller plans with, m/s^2.
        kp_vel_xy, kp_vel_z: velocity P gains, 1/s.
        ki_vel_xy, ki_vel_z: velocity I gains, 1/s^2.
        integrator_limit_mps2: bound on each velocity integrator term, m/s^2.
        integrator_band_mps: the velocity integrators run only while the error is within this band, m/s.
        max_speed_xy_mps: horizontal speed limit, m/s.
        max_speed_up_mps, max_speed_down_mps: climb and descent rate limits (positive numbers), m/s.
        max_accel_xy_mps2: horizontal acceleration limit, m/s^2 (the tilt limit may be tighter).
        max_accel_z_mps2: vertical acceleration limit, m/s^2.
        kp_attitude: roll/pitch attitude P gain, rad/s per rad.
        kp_yaw: yaw attitude P gain, rad/s per rad.
        max_yaw_rate_radps: yaw rate limit (also full yaw stick), rad/s.
        drag_feedforward: cancel the vehicle's known linear drag in the acceleration command.
        throttle_deadzone_pwm: half-width of the ALT_HOLD throttle deadzone around 1500, PWM.
        stick_deadzone_pwm: half-width of the roll/pitch/yaw stick deadzone around 1500, PWM.
    """

    model_config = ConfigDict(extra="forbid")

    kp_pos_xy: float = Field(1.0, gt=0.0)
    kp_pos_z: float = Field(1.0, gt=0.0)
    position_accel_mps2: float = Field(2.5, gt=0.0)
    kp_vel_xy: float = Field(2.0, gt=0.0)
    kp_vel_z: float = Field(3.0, gt=0.0)
    ki_vel_xy: float = Field(0.5, ge=0.0)
    ki_vel_z: float = Field(1.0, ge=0.0)
    integrator_limit_mps2: float = Field(2.0, ge=0.0)
    integrator_band_mps: float = Field(0.3, gt=0.0)
    max_speed_xy_mps: float = Field(8.0, gt=0.0)
    max_speed_up_mps: float = Field(2.5, gt=0.0)
    max_speed_down_mps: float = Field(1.5, gt=0.0)
    max_accel_xy_mps2: float = Field(5.0, gt=0.0)
    max_accel_z_mps2: float = Field(4.0, gt=0.0)
    kp_attitude: float = Field(5.0, gt=0.0)
    kp_yaw: float = Field(3.0, gt=0.0)
    max_yaw_rate_radps: float = Field(np.radians(90.0), gt=0.0)
    drag_feedforward: bool = True
    throttle_deadzone_pwm: float = Field(100.0, ge=0.0, lt=500.0)
    stick_deadzone_pwm: float = Field(10.0, ge=0.0, lt=500.0)


class StickMode(enum.Enum):
    """How :class:`StickInput` is interpreted."""

    ALT_HOLD = "alt_hold"
    STABILIZE = "stabilize"


@dataclass
class PositionSetpoint:
    """Fly to and hold a position.

    Attributes:
        position_world_m: target in world ENU, m.
        yaw_rad: heading target (ENU, CCW from east), rad; None keeps the current heading target.
        velocity_world_mps: optional velocity feed-forward in world ENU, m/s.
        max_speed_xy_mps, max_speed_up_mps, max_speed_down_mps: optional speed limits tighter than the
            controller's (an autopilot's waypoint speeds, e.g. ArduCopter's WPNAV_SPEED), m/s.
        accel_mps2: optional deceleration the approach plans with instead of ``position_accel_mps2``, m/s^2.
    """

    position_world_m: np.ndarray
    yaw_rad: float | None = None
    velocity_world_mps: np.ndarray | None = None
    max_speed_xy_mps: float | None = None
    max_speed_up_mps: float | None = None
    max_speed_down_mps: float | None = None
    accel_mps2: float | None = None


@dataclass
class StickInput:
    """RC sticks, PWM microseconds (1000-2000, 1500 centre), ArduCopter channel conventions (see module).

    Attributes:
        throttle_pwm: ch3.
        roll_pwm: ch1, high = roll right.
        pitch_pwm: ch2, low = stick forward = nose down.
        yaw_pwm: ch4, high = yaw clockwise (seen from above).
        mode: ALT_HOLD (throttle = climb rate) or STABILIZE (throttle = thrust fraction).
    """

    throttle_pwm: float = 1500.0
    roll_pwm: float = 1500.0
    pitch_pwm: float = 1500.0
    yaw_pwm: float = 1500.0
    mode: StickMode = StickMode.ALT_HOLD


Setpoint = PositionSetpoint | VelocitySetpoint | StickInput


def sqrt_controller(error: float, p: float, accel_limit: float) -> float:
    """ArduPilot's sqrt controller: P near zero, constant-deceleration profile ``sqrt(2 a e)`` further out."""
    linear_dist = accel_limit / p**2
    if abs(error) <= linear_dist:
        return p * error
    return float(np.sign(error) * np.sqrt(2.0 * accel_limit * (abs(error) - 0.5 * linear_dist)))


def _stick_fraction(pwm: float, deadzone: float) -> float:
    """PWM -> [-1, 1] with a deadzone around 1500, rescaled so full stick is 1."""
    offset = float(np.clip(pwm, 1000.0, 2000.0)) - 1500.0
    if abs(offset) <= deadzone:
        return 0.0
    return float(np.sign(offset) * (abs(offset) - deadzone) / (500.0 - deadzone))


class GuidedController:
    """Turns setpoints into (collective thrust, body-rate command) for the quadrotor.

    Args:
        config: gains and limits.
        vehicle: the vehicle's physical parameters (mass, thrust range, drag, tilt and rate limits).
    """

    def __init__(
        self, config: ControllerConfig | None = None, vehicle: QuadrotorConfig | None = None
    ) -> None:
        self.config = config or ControllerConfig()
        self.vehicle = vehicle or QuadrotorConfig()
        self._drag_body = np.asarray(self.vehicle.drag_body_nspm, dtype=float)
        self._max_tilt_rad = np.radians(self.vehicle.max_tilt_deg)
        self.reset()

    @property
    def hover_throttle_pwm(self) -> float:
        """STABILIZE throttle PWM whose thrust balances gravity."""
        return 1000.0 + 1000.0 * self.vehicle.hover_thrust_n / self.vehicle.max_thrust_n

    def reset(self) -> None:
        """Clears integrators and targets; the heading target is taken from the next state seen."""
        self._vel_integral = np.zeros(3)
        self._yaw_target: float | None = None
        self._z_hold: float | None = None

    # ------------------------------------------------------------------------------------------ update
    def update(self, state: QuadrotorState, setpoint: Setpoint, dt_s: float) -> tuple[float, np.ndarray]:
        """Computes the commands for one control period.

        Args:
            state: current vehicle state (world ENU, body FLU).
            setpoint: a :class:`PositionSetpoint`, :class:`VelocitySetpoint` or :class:`StickInput`.
            dt_s: control period, s.

        Returns:
            (thrust_n along body +z, body_rate_cmd_radps in body FLU).
        """
        if self._yaw_target is None:
            self._yaw_target = state.yaw_rad
        if isinstance(setpoint, StickInput):
            return self._update_sticks(state, setpoint, dt_s)
        self._z_hold = None

        yaw_rate_ff = 0.0
        if isinstance(setpoint, PositionSetpoint):
            velocity_sp = self._position_to_velocity(state, setpoint)
            if setpoint.yaw_rad is not None:
                self._yaw_target = wrap_angle(setpoint.yaw_rad)
        elif isinstance(setpoint, VelocitySetpoint):
            velocity_sp = self._limit_velocity(np.asarray(setpoint.velocity_world_mps, dtype=float))
            if setpoint.yaw_rad is not None:
                self._yaw_target = wrap_angle(setpoint.yaw_rad)
            else:
                limit = self.config.max_yaw_rate_radps
                yaw_rate_ff = float(clamp(setpoint.yaw_rate_radps, -limit, limit))
                self._yaw_target = wrap_angle(self._yaw_target + yaw_rate_ff * dt_s)
        else:
            raise TypeError(f"unsupported setpoint {type(setpoint).__name__}")

        accel_sp = self._velocity_to_accel(state, velocity_sp, dt_s, horizontal=True)
        force_w = self._thrust_vector(state, accel_sp)
        b3_des = force_w / np.linalg.norm(force_w)
        thrust = max(float(force_w @ state.R_world_body[:, 2]), 0.0)
        return thrust, self._attitude_to_rates(state, b3_des, yaw_rate_ff)

    # ------------------------------------------------------------------------------- outer loops
    def _limit_velocity(self, velocity: np.ndarray) -> np.ndarray:
        cfg = self.config
        out = velocity.astype(float).copy()
        speed_xy = np.hypot(out[0], out[1])
        if speed_xy > cfg.max_speed_xy_mps:
            out[:2] *= cfg.max_speed_xy_mps / speed_xy
        out[2] = clamp(out[2], -cfg.max_speed_down_mps, cfg.max_speed_up_mps)
        return out

    def _position_to_velocity(self, state: QuadrotorState, setpoint: PositionSetpoint) -> np.ndarray:
        cfg = self.config
        error = np.asarray(setpoint.position_world_m, dtype=float) - state.position_world_m
        accel = cfg.position_accel_mps2 if setpoint.accel_mps2 is None else setpoint.accel_mps2
        velocity = np.zeros(3)
        dist_xy = np.hypot(error[0], error[1])
        if dist_xy > 1e-9:
            velocity[:2] = error[:2] / dist_xy * sqrt_controller(dist_xy, cfg.kp_pos_xy, accel)
        velocity[2] = sqrt_controller(error[2], cfg.kp_pos_z, accel)
        if setpoint.velocity_world_mps is not None:
            velocity += np.asarray(setpoint.velocity_world_mps, dtype=float)
        speed_xy = np.hypot(velocity[0], velocity[1])
        if setpoint.max_speed_xy_mps is not None and speed_xy > setpoint.max_speed_xy_mps:
            velocity[:2] *= setpoint.max_speed_xy_mps / speed_xy
        if setpoint.max_speed_up_mps is not None:
            velocity[2] = min(velocity[2], setpoint.max_speed_up_mps)
        if setpoint.max_speed_down_mps is not None:
            velocity[2] = max(velocity[2], -setpoint.max_speed_down_mps)
        return self._limit_velocity(velocity)

    def _drag_accel_world(self, state: QuadrotorState) -> np.ndarray:
        """Acceleration (m/s^2, ENU) the vehicle's drag produces at the current velocity."""
        if not self.config.drag_feedforward:
            return np.zeros(3)
        R = state.R_world_body
        return -R @ (self._drag_body * (R.T @ state.velocity_world_mps)) / self.vehicle.mass_kg

    def _velocity_to_accel(
        self, state: QuadrotorState, velocity_sp: np.ndarray, dt_s: float, horizontal: bool
    ) -> np.ndarray:
        """Velocity PI with anti-windup; returns the commanded kinematic acceleration (ENU, m/s^2)."""
        cfg = self.config
        error = velocity_sp - state.velocity_world_mps
        kp = np.array([cfg.kp_vel_xy, cfg.kp_vel_xy, cfg.kp_vel_z])
        ki = np.array([cfg.ki_vel_xy, cfg.ki_vel_xy, cfg.ki_vel_z])
        if not horizontal:
            kp[:2] = ki[:2] = 0.0
            self._vel_integral[:2] = 0.0
        raw = kp * error + self._vel_integral
        accel = raw.copy()
        norm_xy = np.hypot(accel[0], accel[1])
        if norm_xy > cfg.max_accel_xy_mps2:
            accel[:2] *= cfg.max_accel_xy_mps2 / norm_xy
        accel[2] = clamp(accel[2], -cfg.max_accel_z_mps2, cfg.max_accel_z_mps2)
        # Integrate only while the command is not saturated (conditional-integration anti-windup).
        saturated_xy = norm_xy > cfg.max_accel_xy_mps2
        saturated_z = abs(raw[2]) > cfg.max_accel_z_mps2
        step = ki * error * dt_s
        # ... and only near the target: the integral trims model errors, it must not store the transient.
        if saturated_xy or np.hypot(error[0], error[1]) > cfg.integrator_band_mps:
            step[:2] = 0.0
        if saturated_z or abs(error[2]) > cfg.integrator_band_mps:
            step[2] = 0.0
        limit = cfg.integrator_limit_mps2
        self._vel_integral = np.minimum(np.maximum(self._vel_integral + step, -limit), limit)
        return accel

    def _thrust_vector(self, state: QuadrotorState, accel_sp: np.ndarray) -> np.ndarray:
        """Desired thrust force (ENU, N) with the tilt and thrust limits, giving priority to altitude."""
        m = self.vehicle.mass_kg
        force = m * (accel_sp + np.array([0.0, 0.0, GRAVITY_MPS2]) - self._drag_accel_world(state))
        t_min, t_max = self.vehicle.min_thrust_n, self.vehicle.max_thrust_n
        force[2] = clamp(force[2], max(t_min, 1e-3), t_max)
        max_horizontal = min(
            force[2] * np.tan(self._max_tilt_rad), np.sqrt(max(t_max**2 - force[2] ** 2, 0.0))
        )
        horizontal = np.hypot(force[0], force[1])
        if horizontal > max_horizontal:
            force[:2] *= max_horizontal / horizontal
        return force

    # --------------------------------------------------------------------------------- attitude
    def _attitude_to_rates(self, state: QuadrotorState, b3_des: np.ndarray, yaw_rate_ff: float) -> np.ndarray:
        """Tilt-prioritised attitude P: align body z with ``b3_des`` first, then the heading."""
        cfg = self.config
        R = state.R_world_body
        b3 = R[:, 2]
        axis = _cross(b3, b3_des)
        sin_angle, cos_angle = np.linalg.norm(axis), float(b3 @ b3_des)
        angle = np.arctan2(sin_angle, cos_angle)
        rotvec_w = axis / sin_angle * angle if sin_angle > 1e-12 else np.zeros(3)
        rate_body = cfg.kp_attitude * (R.T @ rotvec_w)

        # Heading error measured about b3_des, between the tilted body x axis and the desired one.
        tilted_x = _rotate(R[:, 0], rotvec_w)
        heading = np.array([np.cos(self._yaw_target), np.sin(self._yaw_target), 0.0])
        b2_des = _cross(b3_des, heading)
        b2_des /= np.linalg.norm(b2_des)
        b1_des = _cross(b2_des, b3_des)
        yaw_error = float(np.arctan2(_cross(tilted_x, b1_des) @ b3_des, tilted_x @ b1_des))
        yaw_rate = clamp(
            cfg.kp_yaw * yaw_error + yaw_rate_ff, -cfg.max_yaw_rate_radps, cfg.max_yaw_rate_radps
        )
        rate_body += R.T @ (b3_des * yaw_rate)
        limit = self.vehicle.max_body_rate_radps
        return np.minimum(np.maximum(rate_body, -limit), limit)

    # ------------------------------------------------------------------------------------ sticks
    def _update_sticks(
        self, state: QuadrotorState, sticks: StickInput, dt_s: float
    ) -> tuple[float, np.ndarray]:
        cfg = self.config
        roll = _stick_fraction(sticks.roll_pwm, cfg.stick_deadzone_pwm) * self._max_tilt_rad
        pitch = -_stick_fraction(sticks.pitch_pwm, cfg.stick_deadzone_pwm) * self._max_tilt_rad
        yaw_rate = -_stick_fraction(sticks.yaw_pwm, cfg.stick_deadzone_pwm) * cfg.max_yaw_rate_radps
        self._yaw_target = wrap_angle(self._yaw_target + yaw_rate * dt_s)

        b3_des = rotation_from_rpy(roll, pitch, self._yaw_target)[:, 2]
        tilt = np.arccos(clamp(b3_des[2], -1.0, 1.0))
        if tilt > self._max_tilt_rad:  # both sticks in a corner: keep the direction, cap the lean
            horizontal = b3_des[:2] / np.linalg.norm(b3_des[:2])
            b3_des = np.array([*(np.sin(self._max_tilt_rad) * horizontal), np.cos(self._max_tilt_rad)])
        rates = self._attitude_to_rates(state, b3_des, yaw_rate)

        if sticks.mode is StickMode.STABILIZE:
            self._z_hold = None
            fraction = float(np.clip((sticks.throttle_pwm - 1000.0) / 1000.0, 0.0, 1.0))
            return fraction * self.vehicle.max_thrust_n, rates

        climb = _stick_fraction(sticks.throttle_pwm, cfg.throttle_deadzone_pwm)
        if climb != 0.0:
            self._z_hold = None
            vz_sp = climb * (cfg.max_speed_up_mps if climb > 0.0 else cfg.max_speed_down_mps)
        else:
            if self._z_hold is None:
                self._z_hold = float(state.position_world_m[2])
            vz_sp = sqrt_controller(
                self._z_hold - state.position_world_m[2], cfg.kp_pos_z, cfg.position_accel_mps2
            )
            vz_sp = float(clamp(vz_sp, -cfg.max_speed_down_mps, cfg.max_speed_up_mps))
        accel = self._velocity_to_accel(state, np.array([0.0, 0.0, vz_sp]), dt_s, horizontal=False)
        m = self.vehicle.mass_kg
        force_z = m * (accel[2] + GRAVITY_MPS2 - self._drag_accel_world(state)[2])
        # Angle boost: keep the vertical force whatever the lean (altitude priority), within the limits.
        thrust = force_z / max(state.R_world_body[2, 2], np.cos(self._max_tilt_rad))
        return float(clamp(thrust, self.vehicle.min_thrust_n, self.vehicle.max_thrust_n)), rates


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, the same products and differences, without its ~30 us of overhead
    (this runs several times per control step)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _rotate(vector: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of ``vector`` by the rotation vector ``rotvec`` (rad)."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return vector.copy()
    k = rotvec / angle
    return (
        vector * np.cos(angle) + _cross(k, vector) * np.sin(angle) + k * (k @ vector) * (1.0 - np.cos(angle))
    )

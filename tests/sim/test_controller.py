"""Guided / ALT_HOLD / STABILIZE controller against the quadrotor model (closed loop, ground-truth checks)."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from mapping.frames import wrap_angle
from mapping.messages import VelocitySetpoint
from sim.controller import (
    OVERSHOOT_BOUND_FRACTION,
    ControllerConfig,
    GuidedController,
    PositionSetpoint,
    StickInput,
    StickMode,
    sqrt_controller,
)
from sim.quadrotor import Quadrotor, QuadrotorConfig, QuadrotorState

DT_S = 0.005


def _hovering(position=(0.0, 0.0, 10.0), yaw_rad=0.0) -> tuple[Quadrotor, GuidedController]:
    config = QuadrotorConfig()
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    quad = Quadrotor(
        config, QuadrotorState(position_world_m=position, R_world_body=R, thrust_n=config.hover_thrust_n)
    )
    return quad, GuidedController(vehicle=config)


def _fly(quad, controller, setpoint, duration_s):
    """Flies ``duration_s`` and returns the states' (positions, velocities, yaws) after each step."""
    positions, velocities, yaws = [], [], []
    for _ in range(int(round(duration_s / DT_S))):
        thrust, rates = controller.update(quad.state, setpoint, DT_S)
        quad.step(DT_S, thrust, rates)
        positions.append(quad.state.position_world_m.copy())
        velocities.append(quad.state.velocity_world_mps.copy())
        yaws.append(quad.state.yaw_rad)
    return np.array(positions), np.array(velocities), np.array(yaws)


@pytest.mark.parametrize("direction_rad", [0.0, 2.3], ids=["east", "north-west"])
def test_velocity_step_rise_time_and_overshoot(direction_rad):
    quad, controller = _hovering()
    direction = np.array([np.cos(direction_rad), np.sin(direction_rad), 0.0])
    _, velocities, _ = _fly(quad, controller, VelocitySetpoint(3.0 * direction), 6.0)
    along = velocities @ direction
    t_within = np.argmax(np.abs(along - 3.0) < 0.05 * 3.0) * DT_S
    overshoot = (along.max() - 3.0) / 3.0
    print(f"velocity step: within 5 % after {t_within:.2f} s, overshoot {100 * overshoot:.2f} %")
    assert 0.0 < t_within < 2.5
    assert overshoot <= OVERSHOOT_BOUND_FRACTION
    assert abs(along[-1] - 3.0) < 0.03
    cross = velocities - np.outer(along, direction)
    assert np.abs(cross).max() < 0.1  # no sideways or vertical excursion to speak of


def test_velocity_integral_removes_unmodelled_drag():
    config = QuadrotorConfig()
    quad = Quadrotor(config, QuadrotorState(position_world_m=[0, 0, 10], thrust_n=config.hover_thrust_n))
    # Without the drag feed-forward the drag is an unknown disturbance, as wind or a mis-set model would be.
    controller = GuidedController(ControllerConfig(drag_feedforward=False), vehicle=config)
    _, velocities, _ = _fly(quad, controller, VelocitySetpoint(np.array([3.0, 0.0, 0.0])), 12.0)
    proportional_only_error = config.drag_body_nspm[0] * 3.0 / config.mass_kg / controller.config.kp_vel_xy
    assert abs(velocities[-1, 0] - 3.0) < 0.1 * proportional_only_error
    assert velocities[:, 0].max() < 3.0 * (1.0 + OVERSHOOT_BOUND_FRACTION)


def test_position_setpoint_reached_and_held():
    quad, controller = _hovering()
    target = np.array([10.0, 5.0, 12.0])
    positions, _, yaws = _fly(quad, controller, PositionSetpoint(target, yaw_rad=2.0), 12.0)
    errors = np.linalg.norm(positions - target, axis=1)
    settled = errors[int(8.0 / DT_S) :]
    print(f"position step: error {errors[int(8.0 / DT_S)]:.4f} m at 8 s, max after {settled.max():.4f} m")
    assert settled.max() < 0.05
    assert abs(wrap_angle(yaws[-1] - 2.0)) < 0.01


def test_hover_holds_altitude():
    quad, controller = _hovering(position=(1.0, 2.0, 7.0))
    positions, _, _ = _fly(quad, controller, PositionSetpoint(np.array([1.0, 2.0, 7.0])), 5.0)
    assert np.abs(positions - [1.0, 2.0, 7.0]).max() < 0.01


def test_yaw_setpoint_takes_the_short_way_round():
    quad, controller = _hovering(yaw_rad=3.0)
    positions, _, yaws = _fly(
        quad, controller, PositionSetpoint(np.array([0.0, 0.0, 10.0]), yaw_rad=-3.0), 4.0
    )
    # -3.0 is 0.283 rad counter-clockwise of 3.0 through +-pi; the long way round would be 5.7 rad.
    assert np.abs([wrap_angle(y - 3.0) for y in yaws]).max() < 0.3
    assert abs(wrap_angle(yaws[-1] + 3.0)) < 0.01
    assert np.abs(positions - [0.0, 0.0, 10.0]).max() < 0.02


def test_velocity_setpoint_yaw_rate():
    quad, controller = _hovering()
    _, _, yaws = _fly(quad, controller, VelocitySetpoint(np.zeros(3), yaw_rate_radps=0.5), 4.0)
    turned = np.unwrap(yaws)[-1]
    assert turned == pytest.approx(2.0, abs=0.05)


def test_speed_limits_respected():
    quad, controller = _hovering()
    _, velocities, _ = _fly(quad, controller, PositionSetpoint(np.array([200.0, 0.0, 60.0])), 12.0)
    assert np.hypot(velocities[:, 0], velocities[:, 1]).max() < 8.0 * 1.03
    assert velocities[:, 2].max() < 2.5 * 1.05


def test_alt_hold_throttle_climbs_and_centre_holds():
    quad, controller = _hovering()
    _, velocities, _ = _fly(quad, controller, StickInput(throttle_pwm=1800), 3.0)
    expected_climb = (1800 - 1600) / 400 * controller.config.max_speed_up_mps
    assert velocities[-1, 2] == pytest.approx(expected_climb, abs=0.05)
    positions, _, _ = _fly(quad, controller, StickInput(throttle_pwm=1500), 6.0)
    # The stick returns to centre while climbing: the vehicle stops and holds the altitude it stopped at.
    assert np.abs(positions[int(3.0 / DT_S) :, 2] - positions[-1, 2]).max() < 0.02
    _, velocities, _ = _fly(quad, controller, StickInput(throttle_pwm=1200), 3.0)
    assert velocities[-1, 2] < -0.5


def test_pitch_stick_forward_flies_forward_in_body_x():
    quad, controller = _hovering(yaw_rad=1.0)
    _, velocities, yaws = _fly(quad, controller, StickInput(pitch_pwm=1300), 2.0)
    forward = np.array([np.cos(1.0), np.sin(1.0), 0.0])
    left = np.array([-np.sin(1.0), np.cos(1.0), 0.0])
    assert velocities[-1] @ forward > 2.0
    assert abs(velocities[-1] @ left) < 0.05
    assert abs(velocities[-1, 2]) < 0.1  # ALT_HOLD keeps the altitude while leaning
    assert abs(yaws[-1] - 1.0) < 1e-3


def test_roll_stick_right_flies_right_and_yaw_stick_right_turns_clockwise():
    quad, controller = _hovering()
    _, velocities, _ = _fly(quad, controller, StickInput(roll_pwm=1700), 2.0)
    assert velocities[-1, 1] < -2.0  # right of an east-facing body is south (-y)
    quad, controller = _hovering()
    _, _, yaws = _fly(quad, controller, StickInput(yaw_pwm=1750), 1.0)
    assert np.unwrap(yaws)[-1] < -0.5  # clockwise seen from above = negative ENU yaw


def test_stabilize_throttle():
    quad, controller = _hovering()
    hover = StickInput(throttle_pwm=controller.hover_throttle_pwm, mode=StickMode.STABILIZE)
    positions, _, _ = _fly(quad, controller, hover, 3.0)
    assert np.abs(positions[:, 2] - 10.0).max() < 0.05
    _, velocities, _ = _fly(quad, controller, StickInput(throttle_pwm=1600, mode=StickMode.STABILIZE), 1.0)
    assert velocities[-1, 2] > 1.0
    quad, controller = _hovering()
    thrust, _ = controller.update(quad.state, StickInput(throttle_pwm=1250, mode=StickMode.STABILIZE), DT_S)
    assert thrust == pytest.approx(0.25 * quad.max_thrust_n)


def test_sqrt_controller_is_continuous_and_limits_deceleration():
    p, accel = 1.0, 2.5
    edge = accel / p**2
    assert sqrt_controller(edge - 1e-9, p, accel) == pytest.approx(sqrt_controller(edge + 1e-9, p, accel))
    # v = sqrt(2 a (e - edge/2)): braking from v at deceleration a covers v^2 / (2 a) + edge/2.
    assert sqrt_controller(-20.0, p, accel) == pytest.approx(-np.sqrt(2 * accel * (20.0 - edge / 2)))


def test_config_errors_name_the_field():
    with pytest.raises(pydantic.ValidationError, match="kp_vel_xy"):
        ControllerConfig(kp_vel_xy=0.0)
    with pytest.raises(pydantic.ValidationError, match="gain_typo"):
        ControllerConfig(gain_typo=1.0)

"""Quadrotor dynamics: exact ballistic motion, limits, lags and ground contact."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from mapping.frames import is_rigid_transform, rotation_from_rpy
from mapping.messages import VelocitySetpoint
from sim.controller import ControllerConfig, GuidedController, StickInput
from sim.quadrotor import GRAVITY_MPS2, Quadrotor, QuadrotorConfig, QuadrotorState

DT_S = 0.005


def _ideal_config(**overrides) -> QuadrotorConfig:
    values = dict(min_thrust_fraction=0.0, drag_body_nspm=(0.0, 0.0, 0.0), thrust_time_constant_s=0.0)
    values.update(overrides)
    return QuadrotorConfig(**values)


def test_free_fall_is_exactly_ballistic():
    R0 = rotation_from_rpy(0.3, -0.2, 1.0)
    v0 = np.array([1.0, -2.0, 3.0])
    quad = Quadrotor(
        _ideal_config(),
        QuadrotorState(
            position_world_m=[1.0, 2.0, 100.0], velocity_world_mps=v0, R_world_body=R0, thrust_n=0.0
        ),
    )
    n = 400
    for _ in range(n):
        quad.step(DT_S, 0.0, np.zeros(3))
    t = n * DT_S
    expected = np.array([1.0, 2.0, 100.0]) + v0 * t + 0.5 * np.array([0.0, 0.0, -GRAVITY_MPS2]) * t**2
    np.testing.assert_allclose(quad.state.position_world_m, expected, atol=1e-9)
    np.testing.assert_allclose(
        quad.state.velocity_world_mps, v0 + np.array([0, 0, -GRAVITY_MPS2]) * t, atol=1e-9
    )
    np.testing.assert_allclose(quad.state.R_world_body, R0, atol=1e-12)
    np.testing.assert_allclose(quad.last_acceleration_world_mps2, [0.0, 0.0, -GRAVITY_MPS2], atol=1e-12)


def test_hover_thrust_holds_still():
    quad = Quadrotor(
        state=QuadrotorState(position_world_m=[0, 0, 5], thrust_n=QuadrotorConfig().hover_thrust_n)
    )
    for _ in range(400):
        quad.step(DT_S, quad.hover_thrust_n, np.zeros(3))
    np.testing.assert_allclose(quad.state.position_world_m, [0, 0, 5], atol=1e-12)


def test_thrust_is_clamped_to_max():
    config = _ideal_config()
    quad = Quadrotor(config, QuadrotorState(position_world_m=[0, 0, 5]))
    quad.step(DT_S, 1e4, np.zeros(3))  # thrust lag 0: the state thrust becomes the clamped command
    quad.step(DT_S, 1e4, np.zeros(3))
    expected = config.max_thrust_to_weight * GRAVITY_MPS2 - GRAVITY_MPS2
    assert quad.last_acceleration_world_mps2[2] == pytest.approx(expected, rel=1e-12)


def test_rate_lag_and_rate_limit():
    config = QuadrotorConfig()
    quad = Quadrotor(config, QuadrotorState(position_world_m=[0, 0, 50]))
    # A modest command follows a first-order lag: 63.2 % after one time constant.
    n_tau = int(round(config.rate_time_constant_s / DT_S))
    for _ in range(n_tau):
        quad.step(DT_S, quad.hover_thrust_n, np.array([0.0, 0.0, 1.0]))
    assert quad.state.angular_velocity_body_radps[2] == pytest.approx(1.0 - np.exp(-1.0), rel=1e-9)
    # A huge command saturates at the body-rate limit and never exceeds it.
    peak = 0.0
    for _ in range(200):
        quad.step(DT_S, quad.hover_thrust_n, np.array([100.0, -100.0, 100.0]))
        peak = max(peak, np.abs(quad.state.angular_velocity_body_radps).max())
    assert peak <= config.max_body_rate_radps + 1e-12
    assert peak == pytest.approx(config.max_body_rate_radps, rel=1e-3)
    assert is_rigid_transform(quad.state.T_world_body, atol=1e-9)


@pytest.mark.parametrize(
    "setpoint",
    [
        VelocitySetpoint(np.array([20.0, 0.0, 0.0])),
        VelocitySetpoint(np.array([-15.0, 15.0, 2.0])),
        StickInput(throttle_pwm=1500, roll_pwm=2000, pitch_pwm=1000),
    ],
    ids=["velocity-east", "velocity-diagonal", "sticks-corner"],
)
def test_tilt_limit_is_respected_by_the_controller(setpoint):
    config = QuadrotorConfig()
    quad = Quadrotor(config, QuadrotorState(position_world_m=[0, 0, 50], thrust_n=config.hover_thrust_n))
    # An acceleration limit above g tan(max tilt) leaves the tilt limit as the binding constraint.
    controller = GuidedController(ControllerConfig(max_accel_xy_mps2=15.0), vehicle=config)
    max_tilt = 0.0
    for _ in range(int(4.0 / DT_S)):
        thrust, rates = controller.update(quad.state, setpoint, DT_S)
        quad.step(DT_S, thrust, rates)
        max_tilt = max(max_tilt, quad.state.tilt_rad)
    assert np.degrees(max_tilt) <= config.max_tilt_deg + 1.0
    assert np.degrees(max_tilt) > config.max_tilt_deg - 5.0  # the manoeuvre did push against the limit


def test_landed_vehicle_sits_still_until_thrust_lifts_it():
    quad = Quadrotor(
        state=QuadrotorState(
            position_world_m=[3, 4, 0.5],
            velocity_world_mps=[1, 0, -2],
            R_world_body=rotation_from_rpy(0.1, 0.1, 0.7),
        )
    )
    quad.land_at(0.2)
    assert quad.landed
    assert quad.state.yaw_rad == pytest.approx(0.7)
    np.testing.assert_allclose(quad.state.R_world_body[:, 2], [0, 0, 1], atol=1e-12)
    for _ in range(200):
        quad.step(DT_S, 0.5 * quad.hover_thrust_n, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(quad.state.position_world_m, [3, 4, 0.2])
    np.testing.assert_allclose(quad.last_acceleration_world_mps2, 0.0)
    for _ in range(200):
        quad.step(DT_S, 1.5 * quad.hover_thrust_n, np.zeros(3))
    assert not quad.landed
    assert quad.state.position_world_m[2] > 0.3


def test_stop_kills_motion():
    quad = Quadrotor(
        state=QuadrotorState(velocity_world_mps=[1, 2, 3], angular_velocity_body_radps=[1, 1, 1])
    )
    quad.stop()
    assert not quad.state.velocity_world_mps.any() and not quad.state.angular_velocity_body_radps.any()


def test_config_errors_name_the_field():
    with pytest.raises(pydantic.ValidationError, match="mass_kg"):
        QuadrotorConfig(mass_kg=-1.0)
    with pytest.raises(pydantic.ValidationError, match="wingspan"):
        QuadrotorConfig(wingspan=1.0)

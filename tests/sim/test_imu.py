"""IMU model: a noise-free IMU integrates back to the flown trajectory; noise and bias statistics."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from mapping.frames import so3_exp, so3_log
from mapping.messages import VelocitySetpoint
from sim.controller import GuidedController, PositionSetpoint, StickInput
from sim.imu import ImuConfig, ImuModel
from sim.quadrotor import GRAVITY_MPS2, Quadrotor, QuadrotorConfig, QuadrotorState

RATE_HZ = 200.0
DT_S = 1.0 / RATE_HZ
DT_NS = int(round(1e9 / RATE_HZ))


def _manoeuvres(t_s: float):
    """10 s: climb, lateral accelerations with yaw turns, a stick segment, a descent."""
    if t_s < 2.0:
        return PositionSetpoint(np.array([0.0, 0.0, 4.0]), yaw_rad=0.8)
    if t_s < 4.0:
        return VelocitySetpoint(np.array([4.0, -2.0, 1.0]), yaw_rate_radps=0.9)
    if t_s < 5.5:
        return VelocitySetpoint(np.array([-3.0, 3.0, 0.0]), yaw_rate_radps=-1.2)
    if t_s < 7.0:
        return StickInput(throttle_pwm=1750, roll_pwm=1800, pitch_pwm=1250, yaw_pwm=1650)
    return PositionSetpoint(np.array([2.0, 1.0, 3.0]), yaw_rad=-2.5)


def _strapdown(samples, p0, v0, R0):
    """Integrates IMU samples with the simulator's scheme; returns positions and rotations after each."""
    g_w = np.array([0.0, 0.0, -GRAVITY_MPS2])
    p, v, R = p0.copy(), v0.copy(), R0.copy()
    positions, rotations = [], []
    for sample in samples:
        a_w = R @ sample.specific_force_body_mps2 + g_w
        p = p + v * DT_S + 0.5 * a_w * DT_S**2
        v = v + a_w * DT_S
        R = R @ so3_exp(sample.angular_velocity_body_radps * DT_S)
        positions.append(p)
        rotations.append(R)
    return np.array(positions), rotations


def test_noise_free_imu_integrates_back_to_the_trajectory():
    config = QuadrotorConfig()
    quad = Quadrotor(config, QuadrotorState(position_world_m=[0.0, 0.0, 1.0], thrust_n=config.hover_thrust_n))
    controller = GuidedController(vehicle=config)
    imu = ImuModel(ImuConfig(noise_free=True, rate_hz=RATE_HZ))
    initial = quad.state.copy()
    samples, true_positions, true_rotations, accels = [], [], [], []
    for k in range(int(10.0 / DT_S)):
        thrust, rates = controller.update(quad.state, _manoeuvres(k * DT_S), DT_S)
        quad.step(DT_S, thrust, rates)
        samples.append(
            imu.measure(
                k * DT_NS,
                quad.last_R_world_body,
                quad.last_acceleration_world_mps2,
                quad.last_angular_velocity_body_radps,
            )
        )
        true_positions.append(quad.state.position_world_m.copy())
        true_rotations.append(quad.state.R_world_body.copy())
        accels.append(quad.last_acceleration_world_mps2)
    accels = np.array(accels)
    gyros = np.array([s.angular_velocity_body_radps for s in samples])
    # The flight was a real workout: lateral accelerations of a few m/s^2, yaw turns, climbs.
    assert np.hypot(accels[:, 0], accels[:, 1]).max() > 3.0
    assert np.abs(gyros[:, 2]).max() > 0.8
    assert np.ptp(np.array(true_positions)[:, 2]) > 2.0

    positions, rotations = _strapdown(
        samples, initial.position_world_m, initial.velocity_world_mps, initial.R_world_body
    )
    position_error = np.linalg.norm(positions - np.array(true_positions), axis=1).max()
    attitude_error = max(
        np.linalg.norm(so3_log(R.T @ R_true)) for R, R_true in zip(rotations, true_rotations, strict=True)
    )
    print(f"strapdown vs truth over 10 s: position {position_error:.3e} m, attitude {attitude_error:.3e} rad")
    assert position_error < 1e-6
    assert attitude_error < 1e-9
    assert [s.t_ns for s in samples[:3]] == [0, DT_NS, 2 * DT_NS]


def test_hover_reads_plus_g_on_body_z():
    imu = ImuModel(ImuConfig(noise_free=True))
    sample = imu.measure(0, np.eye(3), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(sample.specific_force_body_mps2, [0.0, 0.0, GRAVITY_MPS2])
    # Free fall reads zero; a vehicle rolled 90 degrees left (about +x) sees gravity's reaction on body -y.
    assert not imu.measure(
        0, np.eye(3), [0.0, 0.0, -GRAVITY_MPS2], np.zeros(3)
    ).specific_force_body_mps2.any()
    rolled = so3_exp(np.array([np.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(
        imu.measure(0, rolled, np.zeros(3), np.zeros(3)).specific_force_body_mps2,
        [0.0, GRAVITY_MPS2, 0.0],
        atol=1e-12,
    )


def test_noise_and_bias_random_walk_statistics():
    config = ImuConfig()
    imu = ImuModel(config, np.random.default_rng(42))
    R = so3_exp(np.array([0.1, -0.2, 0.3]))
    omega = np.array([0.01, -0.02, 0.03])
    true_force = R.T @ np.array([0.0, 0.0, GRAVITY_MPS2])
    n = 20000
    gyro_noise, accel_noise, gyro_bias, accel_bias = (np.empty((n, 3)) for _ in range(4))
    for k in range(n):
        sample = imu.measure(k * 5_000_000, R, np.zeros(3), omega)
        gyro_bias[k], accel_bias[k] = imu.gyro_bias_radps, imu.accel_bias_mps2
        gyro_noise[k] = sample.angular_velocity_body_radps - omega - imu.gyro_bias_radps
        accel_noise[k] = sample.specific_force_body_mps2 - true_force - imu.accel_bias_mps2
    dt = 1.0 / config.rate_hz
    np.testing.assert_allclose(
        gyro_noise.std(axis=0), config.gyroscope_noise_density / np.sqrt(dt), rtol=0.05
    )
    np.testing.assert_allclose(
        accel_noise.std(axis=0), config.accelerometer_noise_density / np.sqrt(dt), rtol=0.05
    )
    np.testing.assert_allclose(
        np.diff(gyro_bias, axis=0).std(axis=0), config.gyroscope_random_walk * np.sqrt(dt), rtol=0.05
    )
    np.testing.assert_allclose(
        np.diff(accel_bias, axis=0).std(axis=0), config.accelerometer_random_walk * np.sqrt(dt), rtol=0.05
    )
    assert np.abs(gyro_noise.mean(axis=0)).max() < 4 * gyro_noise.std() / np.sqrt(n)


def test_seeded_runs_repeat_and_fixed_initial_bias():
    config = ImuConfig(initial_gyro_bias_radps=(0.01, 0.0, -0.01))
    first = ImuModel(config, np.random.default_rng(7)).measure(0, np.eye(3), np.zeros(3), np.zeros(3))
    again_model = ImuModel(config, np.random.default_rng(7))
    again = again_model.measure(0, np.eye(3), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(first.specific_force_body_mps2, again.specific_force_body_mps2)
    np.testing.assert_allclose(again_model.gyro_bias_radps, [0.01, 0.0, -0.01])


def test_config_errors_name_the_field():
    with pytest.raises(pydantic.ValidationError, match="rate_hz"):
        ImuConfig(rate_hz=0.0)

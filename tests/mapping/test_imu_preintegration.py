"""IMU preintegration: real EuRoC V1_02 against ground truth, and bad-input rejection."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mapping.datasets.euroc import EurocDataset
from mapping.imu_preintegration import (
    EUROC_IMU_NOISE,
    ImuPreintegrator,
    make_bias,
    make_combined_params,
    nav_state_to_gtsam,
    preintegrate_arrays,
)
from mapping.messages import ImuSample

GRAVITY = np.array([0.0, 0.0, -9.81])


def _one_second_errors(dataset: EurocDataset, use_biases: bool, every: int = 20) -> np.ndarray:
    """Position error (m) of a 1 s IMU prediction from ground-truth states, every ``every``-th GT row."""
    t_ns, gyro, accel = dataset.imu_arrays()
    states = dataset.ground_truth()
    gt_t = np.array([s.t_ns for s in states])
    params = make_combined_params(EUROC_IMU_NOISE)
    errors = []
    for index in range(0, len(states), every):
        start = states[index]
        if start.t_ns < t_ns[0]:
            continue
        end_index = int(np.searchsorted(gt_t, start.t_ns + 1_000_000_000))
        if end_index >= len(states) or gt_t[end_index] > t_ns[-1]:
            break
        end = states[end_index]
        bias = make_bias(start.gyro_bias_radps, start.accel_bias_mps2) if use_biases else make_bias()
        integrator = preintegrate_arrays(params, t_ns, gyro, accel, start.t_ns, end.t_ns, bias)
        predicted = integrator.predict(nav_state_to_gtsam(start.T_world_body, start.velocity_world_mps))
        errors.append(np.linalg.norm(predicted.position() - end.position_world_m))
    return np.array(errors)


@pytest.mark.data
def test_euroc_v102_one_second_prediction_uses_biases(shared_data):
    dataset = EurocDataset(shared_data / "euroc-v102-imu-gt")
    with_bias = _one_second_errors(dataset, use_biases=True)
    without_bias = _one_second_errors(dataset, use_biases=False)
    assert len(with_bias) >= 30
    assert np.median(with_bias) <= 0.04
    # Bias handling matters: zero biases are several times worse (~17 cm).
    assert np.median(without_bias) >= 0.10
    assert np.median(without_bias) >= 3.0 * np.median(with_bias)


def _sample(t_ns: int, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, 9.81)) -> ImuSample:
    return ImuSample(t_ns, np.array(gyro, dtype=float), np.array(accel, dtype=float))


def test_static_integration_stays_put_and_time_is_exact():
    integrator = ImuPreintegrator(make_combined_params(EUROC_IMU_NOISE))
    for k in range(201):
        assert integrator.add(_sample(k * 5_000_000))
    assert integrator.interval_s == pytest.approx(1.0)
    state = integrator.predict(nav_state_to_gtsam(np.eye(4), np.zeros(3)))
    np.testing.assert_allclose(state.position(), 0.0, atol=1e-9)
    np.testing.assert_allclose(state.velocity(), 0.0, atol=1e-9)


def test_constant_acceleration_matches_kinematics():
    # 1 m/s^2 forward, body level: p = 0.5 a t^2 after 2 s.
    integrator = ImuPreintegrator(make_combined_params(EUROC_IMU_NOISE))
    for k in range(401):
        integrator.add(_sample(k * 5_000_000, accel=(1.0, 0.0, 9.81)))
    state = integrator.predict(nav_state_to_gtsam(np.eye(4), np.zeros(3)))
    np.testing.assert_allclose(state.position(), [2.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(state.velocity(), [2.0, 0.0, 0.0], atol=1e-9)


def test_bad_samples_are_rejected_counted_and_not_integrated():
    params = make_combined_params(EUROC_IMU_NOISE)
    clean = ImuPreintegrator(params)
    dirty = ImuPreintegrator(params)
    for k in range(101):
        clean.add(_sample(k * 5_000_000, accel=(0.5, 0.0, 9.81)))
        dirty.add(_sample(k * 5_000_000, accel=(0.5, 0.0, 9.81)))
        if k % 10 == 5:
            assert not dirty.add(_sample(k * 5_000_000, accel=(50.0, 0.0, 9.81)))  # duplicate
            assert not dirty.add(_sample(k * 5_000_000 - 1_000_000, accel=(-50.0, 0, 0)))  # out of order
            assert not dirty.add(_sample(k * 5_000_000 + 1, accel=(np.nan, 0.0, 9.81)))
            assert not dirty.add(_sample(k * 5_000_000 + 2, gyro=(np.inf, 0.0, 0.0)))
    assert dirty.counters.duplicate == 10
    assert dirty.counters.out_of_order == 10
    assert dirty.counters.non_finite == 20
    assert dirty.counters.rejected == 40
    assert dirty.counters.accepted == 101
    start = nav_state_to_gtsam(np.eye(4), np.zeros(3))
    np.testing.assert_allclose(dirty.predict(start).position(), clean.predict(start).position(), atol=1e-12)
    assert np.all(np.isfinite(dirty.covariance_15x15()))


def test_gap_is_counted_and_covariance_grows_with_time():
    integrator = ImuPreintegrator(make_combined_params(EUROC_IMU_NOISE), max_gap_s=0.05)
    integrator.add(_sample(0))
    integrator.add(_sample(5_000_000))
    cov_short = integrator.covariance_15x15()[3:6, 3:6].trace()
    integrator.add(_sample(505_000_000))  # 0.5 s with no samples
    assert integrator.counters.gaps == 1
    assert integrator.covariance_15x15()[3:6, 3:6].trace() > 100 * cov_short


def test_reset_sets_bias_and_restarts_interval():
    integrator = ImuPreintegrator(make_combined_params(EUROC_IMU_NOISE))
    for k in range(10):
        integrator.add(_sample(k * 5_000_000))
    bias = make_bias(np.array([0.0, 0.0, 0.01]), np.array([0.1, 0.0, 0.0]))
    integrator.reset(bias, t_ns=50_000_000)
    assert integrator.interval_s == 0.0
    for k in range(10, 211):
        integrator.add(_sample(k * 5_000_000, gyro=(0.0, 0.0, 0.01), accel=(0.1, 0.0, 9.81)))
    state = integrator.predict(gtsam.NavState(gtsam.Pose3(), np.zeros(3)))
    # The bias explains the measurement exactly: nothing moves.
    np.testing.assert_allclose(state.position(), 0.0, atol=1e-9)
    np.testing.assert_allclose(state.pose().rotation().xyz(), 0.0, atol=1e-9)

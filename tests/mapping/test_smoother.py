"""Visual-inertial smoother on a simulated flight with VO synthesised from ground truth plus noise."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mapping.frames import R_FLU_OPTICAL, make_transform, rpy_from_rotation
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.messages import ImuSample, NavStatus, merge_by_time
from mapping.smoother import SmootherConfig, VisualInertialSmoother, body_motion_from_cam0
from tests.mapping.sim_flight import FrameTick, fly
from tests.mapping.vo_synthetic import SyntheticVo

pytestmark = pytest.mark.sim  # a short simulated flight (IMU, GPS, ground truth; no rendering)


def _run(flight, dropouts=(), imu_filter=None, config=None, seed=0):
    vo = SyntheticVo(flight.rig, flight.pose, np.random.default_rng(seed), dropouts_s=list(dropouts))
    smoother = VisualInertialSmoother(flight.rig, EUROC_IMU_NOISE, config)
    imu = flight.imu if imu_filter is None else imu_filter(flight.imu)
    states = []
    for message in merge_by_time(imu, [FrameTick(t) for t in flight.frame_times_ns]):
        if isinstance(message, FrameTick):
            state = smoother.add_vo(vo.process(message))
            if state is not None:
                states.append(state)
        else:
            smoother.add_imu(message)
    return smoother, states


def _errors(flight, states):
    """Position error (m) of each state against the truth expressed from the start (the odometry origin)."""
    p0 = flight.truth[flight.frame_times_ns[0]].position_world_m
    return np.array(
        [np.linalg.norm(s.position_world_m - (flight.truth[s.t_ns].position_world_m - p0)) for s in states]
    )


def _path_length(flight):
    p = np.array([flight.truth[t].position_world_m for t in flight.frame_times_ns])
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


@pytest.fixture(scope="module")
def flight():
    return fly()


@pytest.fixture(scope="module")
def clean_run(flight):
    return _run(flight)


def test_static_start_initialises_gravity_and_gyro_bias(flight, clean_run):
    _, states = clean_run
    first, truth = states[0], flight.truth[states[0].t_ns]
    roll, pitch, _ = rpy_from_rotation(first.T_world_body[:3, :3])
    true_roll, true_pitch, _ = rpy_from_rotation(truth.T_world_body[:3, :3])
    # At rest a horizontal accelerometer bias is indistinguishable from tilt: the bound is |b_xy| / g.
    bound = np.linalg.norm(truth.accel_bias_mps2[:2]) / 9.81 + np.radians(0.1)
    assert abs(roll - true_roll) < bound and abs(pitch - true_pitch) < bound
    np.testing.assert_allclose(first.gyro_bias_radps, truth.gyro_bias_radps, atol=3e-3)
    assert first.status is NavStatus.OK


def test_tracks_ground_truth_and_estimates_biases(flight, clean_run):
    smoother, states = clean_run
    errors = _errors(flight, states)
    assert errors[-1] < 0.01 * _path_length(flight)
    late = [s for s in states if s.t_ns > 8e9]
    gyro_err = [np.linalg.norm(s.gyro_bias_radps - flight.truth[s.t_ns].gyro_bias_radps) for s in late]
    vel_err = [np.linalg.norm(s.velocity_world_mps - flight.truth[s.t_ns].velocity_world_mps) for s in late]
    assert np.median(gyro_err) < 5e-4
    assert np.median(vel_err) < 0.1
    assert all(s.status is NavStatus.OK for s in states)
    assert smoother.counters.vo_factors >= 10 and smoother.counters.optimiser_failures == 0
    # The reported covariance is of the right size: errors within ~3 sigma.
    sigmas = np.array([np.sqrt(np.trace(s.covariance[:3, :3])) for s in states])
    assert np.all(np.linalg.eigvalsh(states[-1].covariance) > -1e-9)
    assert np.mean(errors[10:] < 3.0 * sigmas[10:] + 0.05) > 0.9


def test_vo_dropout_degrades_then_recovers_with_growing_covariance(flight):
    _, states = _run(flight, dropouts=[(9.0, 11.0)])
    by_t = {s.t_ns: s for s in states}
    before, during, after = by_t[8_900_000_000], by_t[10_900_000_000], by_t[12_500_000_000]
    assert before.status is NavStatus.OK
    assert during.status is NavStatus.DEGRADED
    assert after.status is NavStatus.OK
    sigma = lambda s: np.sqrt(np.trace(s.covariance[:3, :3]))  # noqa: E731
    assert sigma(during) > 1.2 * sigma(before)
    errors = _errors(flight, states)
    assert errors[-1] < 0.015 * _path_length(flight)


def test_long_vo_dropout_is_lost_then_recovers(flight):
    smoother, states = _run(flight, dropouts=[(6.0, 10.0)])
    statuses = {s.t_ns: s.status for s in states}
    assert statuses[9_900_000_000] is NavStatus.LOST
    assert statuses[13_000_000_000] is NavStatus.OK
    assert smoother.counters.vo_unusable >= 35
    assert all(np.all(np.isfinite(s.T_world_body)) for s in states)


def test_bad_imu_samples_are_rejected_and_do_not_hurt(flight, clean_run):
    def corrupt(samples):
        out = []
        for index, sample in enumerate(samples):
            out.append(sample)
            if index % 50 == 7:
                nan = ImuSample(sample.t_ns + 1, np.full(3, np.nan), sample.specific_force_body_mps2)
                out.append(nan)
                out.append(ImuSample(sample.t_ns + 2, sample.angular_velocity_body_radps, np.full(3, np.inf)))
            if index % 50 == 21:
                out.append(ImuSample(sample.t_ns, np.zeros(3), np.array([50.0, 0.0, 0.0])))  # duplicate
            if index % 50 == 33:
                out.append(ImuSample(sample.t_ns - 3_000_000, np.zeros(3), np.zeros(3)))  # out of order
        return out

    smoother, states = _run(flight, imu_filter=corrupt)
    counters = smoother.preintegrator.counters
    n = len(flight.imu) // 50
    assert counters.non_finite >= 2 * n - 2 and counters.duplicate >= n - 1 and counters.out_of_order >= n - 1
    clean_errors = _errors(flight, clean_run[1])
    errors = _errors(flight, states)
    # NaNs are injected at +1 ns: everything else equal, the estimate stays as good as the clean one.
    assert errors[-1] < clean_errors[-1] + 0.05
    assert any(s.status is NavStatus.DEGRADED for s in states)  # rejections show in the status


def test_body_motion_from_cam0_moves_motion_and_covariance():
    T_body_cam = make_transform(R_FLU_OPTICAL, [0.1, 0.05, 0.0])
    forward_cam = make_transform(np.eye(3), [0.0, 0.0, 1.0])  # cam0 moves 1 m along its optical z
    motion, cov = body_motion_from_cam0(
        T_body_cam, forward_cam, np.diag([1e-4, 2e-4, 3e-4, 1e-2, 2e-2, 3e-2])
    )
    np.testing.assert_allclose(motion.translation(), [1.0, 0.0, 0.0], atol=1e-12)
    # Optical z (translation sigma^2 3e-2) is body x; optical x (1e-2) is body -y; rotation about optical
    # z (3e-4) is rotation about body x. Translation variances also pick up the lever arm of the rotations.
    assert cov[0, 0] == pytest.approx(3e-4)
    assert cov[1, 1] == pytest.approx(1e-4)
    assert cov[3, 3] == pytest.approx(3e-2, rel=0.01)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # Monte-Carlo check of the adjoint mapping.
    rng = np.random.default_rng(0)
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-2, 2e-2, 3e-2])
    samples = []
    for xi in rng.multivariate_normal(np.zeros(6), C, 4000):
        T = (gtsam.Pose3(forward_cam) * gtsam.Pose3.Expmap(xi)).matrix()
        moved, _ = body_motion_from_cam0(T_body_cam, T, C)
        samples.append(gtsam.Pose3.Logmap(motion.between(moved)))
    np.testing.assert_allclose(np.cov(np.array(samples).T), cov, atol=3e-3)


def test_config_names_bad_field():
    with pytest.raises(ValueError, match="lag_s"):
        SmootherConfig(lag_s=-1.0)


def test_optimiser_failure_restarts_the_window_and_keeps_tracking(flight, clean_run):
    vo = SyntheticVo(flight.rig, flight.pose, np.random.default_rng(0))
    smoother = VisualInertialSmoother(flight.rig, EUROC_IMU_NOISE)

    class FailOnce:
        def __init__(self, inner):
            self.inner = inner

        def update(self, *args):
            raise RuntimeError("Indeterminant linear system (injected)")

        def __getattr__(self, name):
            return getattr(self.inner, name)

    states = []
    for message in merge_by_time(flight.imu, [FrameTick(t) for t in flight.frame_times_ns]):
        if isinstance(message, FrameTick):
            if message.t_ns == 8_000_000_000:
                smoother.smoother = FailOnce(smoother.smoother)
            state = smoother.add_vo(vo.process(message))
            if state is not None:
                states.append(state)
        else:
            smoother.add_imu(message)
    assert smoother.counters.optimiser_failures == 1
    assert smoother.counters.vo_factors >= 10
    assert _errors(flight, states)[-1] < 0.015 * _path_length(flight)

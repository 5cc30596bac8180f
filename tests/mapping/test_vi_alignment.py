"""Visual-inertial alignment: exact on synthetic preintegration, checked on the real MH_01 clip."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mapping.datasets import open_dataset
from mapping.frames import invert_transform, make_transform
from mapping.imu_preintegration import EUROC_IMU_NOISE, make_combined_params
from mapping.odometry import StereoOdometry
from mapping.vi_alignment import AlignmentConfig, align_visual_inertial

G = 9.81


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


# ------------------------------------------------------------------------------------------- synthetic
def _synthetic(gyro_bias, accel_bias, seconds=2.0, imu_dt=0.005, frame_every=10):
    """A swung body and its IMU, integrated by gtsam's own zero-order-hold model (so exactly consistent).

    The rates and the world acceleration are sinusoids; the poses are given in a VO world tilted from
    gravity, the measurements carry ``gyro_bias`` and ``accel_bias``.
    """
    R_vo_gravity = gtsam.Rot3.Expmap(np.radians([20.0, -15.0, 40.0])).matrix()
    params = make_combined_params(EUROC_IMU_NOISE)  # gravity [0, 0, -g] in the gravity world
    gravity = np.array([0.0, 0.0, -G])
    state = gtsam.NavState(
        gtsam.Rot3.Expmap(np.array([0.1, -0.2, 0.3])), np.zeros(3), np.array([0.3, -0.2, 0.1])
    )
    imu_t = np.arange(-0.1, seconds + 0.1, imu_dt)
    gyro, accel, states = [], [], []
    for t in imu_t:
        rate = np.array([0.6 * np.cos(1.9 * t), 0.8 * np.cos(2.6 * t + 0.5), 0.5 * np.cos(1.3 * t)])
        a_world = np.array([-1.3 * np.sin(2.1 * t), -2.2 * np.sin(3.3 * t + 1.0), -0.3 * np.sin(1.7 * t)])
        force = state.attitude().matrix().T @ (a_world - gravity)
        states.append(state)
        gyro.append(rate + gyro_bias)
        accel.append(force + accel_bias)
        step = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
        step.integrateMeasurement(force, rate, imu_dt)
        state = step.predict(state, gtsam.imuBias.ConstantBias())
    frames = [k for k in range(len(imu_t)) if imu_t[k] > -1e-9 and imu_t[k] < seconds + 1e-9][::frame_every]
    T_vo_body = np.array(
        [make_transform(R_vo_gravity @ states[k].attitude().matrix(), R_vo_gravity @ states[k].position())
         for k in frames]
    )  # fmt: skip
    truth = {
        "gravity": R_vo_gravity @ gravity,
        "velocities": np.array([R_vo_gravity @ states[k].velocity() for k in frames]),
    }
    imu_ns = np.round(imu_t * 1e9).astype(np.int64)
    return imu_ns[frames], T_vo_body, imu_ns, np.array(gyro), np.array(accel), truth


def test_synthetic_swing_recovers_gravity_velocity_and_biases():
    gyro_bias, accel_bias = np.array([0.01, -0.02, 0.015]), np.array([0.05, -0.08, 0.1])
    t_ns, T, imu_t, gyro, accel, truth = _synthetic(gyro_bias, accel_bias)
    # A loose accelerometer-bias prior: on exact data it is observable (a real 1.5 s window is not).
    config = AlignmentConfig(window_s=2.0, accel_bias_prior_mps2=10.0)
    result = align_visual_inertial(t_ns, T, imu_t, gyro, accel, EUROC_IMU_NOISE, config)
    assert result.accepted, result.reason
    np.testing.assert_allclose(result.gyro_bias_radps, gyro_bias, atol=1e-5)
    np.testing.assert_allclose(result.accel_bias_mps2, accel_bias, atol=2e-3)
    assert _angle_deg(result.gravity_world_mps2, truth["gravity"]) < 0.01
    assert abs(result.time_offset_s) < 1e-6 and result.extrinsic_error_rad < np.radians(0.01)
    kept = np.isin(t_ns, result.t_ns)
    np.testing.assert_allclose(result.velocities_world_mps, truth["velocities"][kept], atol=1e-3)
    # The free linear solution does not model the accelerometer bias: its scale and |g| are checks only.
    assert result.scale == pytest.approx(1.0, abs=0.02)
    assert result.gravity_norm_free_mps2 == pytest.approx(G, abs=0.3)
    # The default (tighter) prior leans the bias towards zero and tilts gravity a little.
    default = align_visual_inertial(
        t_ns, T, imu_t, gyro, accel, EUROC_IMU_NOISE, AlignmentConfig(window_s=2.0)
    )
    assert default.accepted and _angle_deg(default.gravity_world_mps2, truth["gravity"]) < 0.6


def test_synthetic_refusals_say_why():
    t_ns, T, imu_t, gyro, accel, _ = _synthetic(np.zeros(3), np.zeros(3))
    stretched = T.copy()
    stretched[:, :3, 3] *= 1.5  # VO that is not metric
    result = align_visual_inertial(t_ns, stretched, imu_t, gyro, accel, EUROC_IMU_NOISE)
    assert (
        not result.accepted and "scale" in result.reason and result.scale == pytest.approx(1 / 1.5, abs=0.05)
    )
    still = np.repeat(T[:1], len(T), axis=0)  # no rotation at all: nothing to take the gyro bias from
    result = align_visual_inertial(t_ns, still, imu_t, gyro, accel, EUROC_IMU_NOISE)
    assert not result.accepted and "rotation" in result.reason
    result = align_visual_inertial(t_ns[:3], T[:3], imu_t, gyro, accel, EUROC_IMU_NOISE)
    assert not result.accepted and "poses" in result.reason


# ------------------------------------------------------------------------------------------ real MH_01
@pytest.fixture(scope="module")
def mh01(shared_data):
    """The first 1.6 s of the real clip: VO body poses, IMU, ground truth expressed in the VO world."""
    folder = shared_data / "euroc-mh01-7s"
    dataset = open_dataset(folder, ground_truth_tum=folder / "groundtruth_tum.txt")
    odometry = StereoOdometry(dataset.rig)
    T_body_cam0 = odometry.rig.cam0.T_body_cam
    t_ns, T_world_cam0 = [], []
    for index in range(33):
        frame = dataset.read_frame(index)
        odometry.process(frame)
        t_ns.append(frame.t_ns)
        T_world_cam0.append(odometry.T_world_cam0)
    truth = dataset.ground_truth()
    truth_t = np.array([s.t_ns for s in truth])
    nearest = [int(np.argmin(np.abs(truth_t - t))) for t in t_ns]
    T_vo_body = np.array([T @ invert_transform(T_body_cam0) for T in T_world_cam0])
    R_vo_gt = T_vo_body[0][:3, :3] @ truth[nearest[0]].T_world_body[:3, :3].T
    positions = np.array([s.position_world_m for s in truth])
    velocity_gt = np.gradient(positions, truth_t * 1e-9, axis=0)
    return {
        "t_ns": np.array(t_ns, dtype=np.int64),
        "T_world_cam0": np.array(T_world_cam0),
        "T_body_cam0": T_body_cam0,
        "T_vo_body": T_vo_body,
        "T_gt_body": np.array([truth[i].T_world_body for i in nearest]),
        "imu": dataset.imu_arrays(),
        "truth_t": truth_t,
        "gravity_vo": R_vo_gt @ np.array([0.0, 0.0, -G]),
        "velocity_vo": velocity_gt @ R_vo_gt.T,
    }


@pytest.mark.data
def test_real_mh01_alignment_matches_ground_truth(mh01):
    """Swung by hand from the first frame: gravity, velocities and gyro bias from 1.5 s of VO."""
    imu = mh01["imu"]
    result = align_visual_inertial(mh01["t_ns"], mh01["T_vo_body"], *imu, EUROC_IMU_NOISE)
    assert result.accepted, result.reason
    # Gravity to a degree (the rest is the horizontal accelerometer bias, not separable in 1.5 s).
    assert _angle_deg(result.gravity_world_mps2, mh01["gravity_vo"]) < 1.5
    rows = [int(np.argmin(np.abs(mh01["truth_t"] - t))) for t in result.t_ns]
    errors = np.linalg.norm(result.velocities_world_mps - mh01["velocity_vo"][rows], axis=1)
    assert np.median(errors) < 0.025 and errors.max() < 0.05  # m/s, while moving at up to ~1 m/s
    assert result.scale == pytest.approx(1.0, abs=0.05)
    # The gyro bias the ground-truth rotations imply (the same alignment on the true poses).
    implied = align_visual_inertial(mh01["t_ns"], mh01["T_gt_body"], *imu, EUROC_IMU_NOISE)
    assert implied.accepted, implied.reason
    np.testing.assert_allclose(result.gyro_bias_radps, implied.gyro_bias_radps, atol=1.5e-3)
    assert 0.07 < result.gyro_bias_radps[2] < 0.09  # MH_01's z gyro bias is ~0.08 rad/s


@pytest.mark.data
def test_real_mh01_wrong_extrinsic_or_time_offset_is_refused(mh01):
    imu = mh01["imu"]
    wrong = mh01["T_body_cam0"].copy()
    wrong[:3, :3] = gtsam.Rot3.Expmap(np.radians([5.0, 0.0, 0.0])).matrix() @ wrong[:3, :3]
    T_vo_body = np.array([T @ invert_transform(wrong) for T in mh01["T_world_cam0"]])
    result = align_visual_inertial(mh01["t_ns"], T_vo_body, *imu, EUROC_IMU_NOISE)
    assert not result.accepted and "rotation disagrees" in result.reason
    assert np.degrees(result.extrinsic_error_rad) == pytest.approx(5.0, abs=1.5)
    imu_t, gyro, accel = imu
    late = align_visual_inertial(
        mh01["t_ns"], mh01["T_vo_body"], imu_t + 20_000_000, gyro, accel, EUROC_IMU_NOISE
    )
    assert not late.accepted and "time offset" in late.reason
    assert late.time_offset_s == pytest.approx(0.02, abs=0.005)

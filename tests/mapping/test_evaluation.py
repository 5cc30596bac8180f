"""ATE, RPE and drift against constructed trajectories, and one cross-check against evo (dev only)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.evaluation import (
    absolute_trajectory_error,
    associate,
    end_point_drift_percent,
    errors_in_map_frame,
    evaluate,
    path_length_m,
    relative_pose_error,
    time_offset_ate,
    umeyama_alignment,
)
from mapping.frames import make_transform, so3_exp
from mapping.messages import NavState


def trajectory(n: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = make_transform(so3_exp(rng.normal(0, 0.03, 3)), [1.0, rng.normal(0, 0.1), rng.normal(0, 0.05)])
        poses.append(poses[-1] @ step)
    return np.array(poses)


def test_umeyama_recovers_a_rigid_and_a_similarity_transform():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(50, 3))
    T = make_transform(so3_exp([0.3, -0.5, 1.0]), [1.0, 2.0, -3.0])
    np.testing.assert_allclose(umeyama_alignment(source, source @ T[:3, :3].T + T[:3, 3]), T, atol=1e-12)
    S = umeyama_alignment(source, 2.5 * source @ T[:3, :3].T + T[:3, 3], with_scale=True)
    np.testing.assert_allclose(S[:3, :3], 2.5 * T[:3, :3], atol=1e-12)


def test_ate_is_zero_after_alignment_and_measures_offsets():
    reference = trajectory()
    moved = np.array([make_transform(so3_exp([0.0, 0.0, 0.7]), [5.0, -2.0, 1.0]) @ T for T in reference])
    for alignment in ("se3", "first"):
        ate = absolute_trajectory_error(moved, reference, alignment)
        assert ate.translation_m.rmse < 1e-9 and ate.rotation_rad.max < 1e-9
    assert absolute_trajectory_error(moved, reference, "none").translation_m.rmse > 1.0
    shifted = reference.copy()
    shifted[:, 2, 3] += 0.3  # a constant 0.3 m offset: first-pose alignment keeps nothing of it...
    assert absolute_trajectory_error(shifted, reference, "none").translation_m.rmse == pytest.approx(0.3)
    assert absolute_trajectory_error(shifted, reference, "first").translation_m.rmse < 1e-9
    with pytest.raises(ValueError, match="alignment"):
        absolute_trajectory_error(moved, reference, "bogus")


def test_rpe_drift_and_path_length():
    reference = trajectory()
    estimate = reference.copy()
    estimate[:, :3, 3] *= 1.01  # 1 % scale error
    assert path_length_m(reference) == pytest.approx(
        np.sum(np.linalg.norm(np.diff(reference[:, :3, 3], axis=0), axis=1))
    )
    end_error = np.linalg.norm(estimate[-1, :3, 3] - reference[-1, :3, 3])
    assert end_point_drift_percent(estimate, reference) == pytest.approx(
        100 * end_error / path_length_m(reference)
    )
    rpe = relative_pose_error(estimate, reference, 1)
    assert rpe.rotation_rad.max < 1e-9
    assert rpe.translation_m.median == pytest.approx(0.01 * np.median(
        np.linalg.norm(np.diff(reference[:, :3, 3], axis=0), axis=1)), rel=0.05)  # fmt: skip
    assert relative_pose_error(reference, reference, 5).translation_m.max < 1e-12


def test_association_and_evaluate_on_nav_states():
    reference = trajectory(30)
    t_ref = np.arange(30, dtype=np.int64) * 100_000_000
    t_est = t_ref[::2] + 3_000_000  # half the rate, 3 ms late
    i_est, i_ref = associate(t_est, t_ref, 5_000_000)
    np.testing.assert_array_equal(i_ref, np.arange(0, 30, 2))
    assert associate(t_est, t_ref, 1_000_000)[0].size == 0
    states_ref = [NavState(int(t), T, np.zeros(3)) for t, T in zip(t_ref, reference, strict=True)]
    states_est = [NavState(int(t), reference[2 * i], np.zeros(3)) for i, t in enumerate(t_est)]
    result = evaluate(states_est, states_ref)
    assert result.matched == 15 and result.ate_se3.translation_m.rmse < 1e-9 and result.drift_percent < 1e-9
    with pytest.raises(ValueError, match="matched"):
        evaluate(states_est, states_ref, max_difference_ns=1)


def test_time_offset_ate_finds_the_shift_of_a_reference_whose_clock_runs_late():
    # A swinging motion sampled at 200 Hz; the reference's stamps run 7 ms late, the estimate is exact.
    t_ns = np.arange(0, 3_000_000_000, 5_000_000, dtype=np.int64)
    t_s = t_ns * 1e-9

    def positions(t):
        return np.c_[0.3 * np.sin(2.0 * t), 0.2 * np.cos(3.0 * t), 0.1 * np.sin(5.0 * t)]

    def states(stamps, xyz):
        pairs = zip(stamps, xyz, strict=True)
        return [NavState(int(t), make_transform(np.eye(3), p), np.zeros(3)) for t, p in pairs]

    estimate = states(t_ns[20:-20:4], positions(t_s[20:-20:4]))
    reference = states(t_ns + 7_000_000, positions(t_s))
    plain = evaluate(estimate, reference).ate_se3.translation_m.rmse
    fitted = time_offset_ate(estimate, reference)
    assert fitted.offset_s == pytest.approx(0.007, abs=2.5e-4)
    assert fitted.translation_m.rmse < 1e-4 < 2e-3 < plain
    with pytest.raises(ValueError, match="span"):
        time_offset_ate(estimate[:2], reference)


def test_ate_agrees_with_evo():
    evo_trajectory = pytest.importorskip("evo.core.trajectory")
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from mapping.frames import quat_wxyz_from_rotation

    reference = trajectory(80, seed=3)
    rng = np.random.default_rng(4)
    estimate = np.array(
        [T @ make_transform(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.2, 3)) for T in reference]
    )
    estimate = np.array([make_transform(so3_exp([0.1, 0.2, 0.3]), [3, 4, 5]) @ T for T in estimate])
    ours = absolute_trajectory_error(estimate, reference, "se3").translation_m

    def to_evo(poses):
        quats = np.array([quat_wxyz_from_rotation(T[:3, :3]) for T in poses])
        return evo_trajectory.PoseTrajectory3D(poses[:, :3, 3], quats, np.arange(len(poses), dtype=float))

    est, ref = to_evo(estimate), to_evo(reference)
    est.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    stats = ape.get_all_statistics()
    assert ours.rmse == pytest.approx(stats["rmse"], rel=1e-9)
    assert ours.max == pytest.approx(stats["max"], rel=1e-9)


def test_errors_in_map_frame_are_the_run_against_truth_moved_by_the_maps_alignment():
    rng = np.random.default_rng(3)
    t_ns = np.arange(40, dtype=np.int64) * 50_000_000
    truth_xyz = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    R = Rotation.from_euler("z", 0.7).as_matrix()
    in_map = truth_xyz @ R.T + np.array([5.0, -2.0, 1.0])  # both runs' frame: truth rotated and moved
    offset = np.array([0.0, 0.3, 0.0])  # the second run is 0.3 m off in that frame
    matched_t, errors = errors_in_map_frame(t_ns[:20], in_map[:20], t_ns[20:], in_map[20:] + offset, t_ns,
                                            truth_xyz)  # fmt: skip
    assert np.array_equal(matched_t, t_ns[20:]) and np.allclose(errors, 0.3, atol=1e-9)

"""Loop closure on real frames: KITTI seq1 driven twice (even frames, then the odd ones with a known drift).

The second pass sees the first pass's places from 0.6-1.2 m away; its odometry carries a rigid drift (a few
metres and degrees), which the verified loops must remove: the corrected poses land near ground truth.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from mapping.datasets import KittiOdometry
from mapping.frames import invert_transform, make_transform, so3_exp, so3_log
from mapping.keyframe_map import KeyframeMap
from mapping.loop_closure import LoopCloser, LoopClosureConfig
from mapping.vocabulary import Vocabulary

SECOND_PASS_NS = 100 * 10**9  # the revisit starts long after the first pass (recent keyframes are excluded)


@pytest.fixture(scope="module")
def kitti(shared_data):
    dataset = KittiOdometry(shared_data / "kitti-seq1")
    frames = [dataset.read_frame(i) for i in range(dataset.num_frames)]
    T_body_cam0 = dataset.rig.cam0.T_body_cam
    T_world_body = np.array([T @ invert_transform(T_body_cam0) for T in dataset.poses_T_world_cam0()])
    U, _, Vt = np.linalg.svd(T_world_body[:, :3, :3])  # KITTI's text poses are orthonormal to ~1e-6 only
    T_world_body[:, :3, :3] = U @ Vt
    return dataset.rig, frames, T_world_body


def _drift(yaw_deg: float, shift_m) -> np.ndarray:
    return make_transform(so3_exp(np.radians([0.0, 0.0, yaw_deg])), np.asarray(shift_m, float))


def _closer(rig, **overrides) -> LoopCloser:
    keyframe_map = KeyframeMap(Vocabulary.load(), rig.cam0.T_body_cam, rig.cam0.K, rig.baseline_m)
    # The odometry here is exact but for the jump back to the start: tight floors say so.
    floors = dict(odometry_sigma_fraction=0.005, odometry_sigma_floor_rad=2e-4, odometry_sigma_rad_per_m=0.0)
    config = LoopClosureConfig(enabled=True, threaded=False, **(floors | overrides))
    return LoopCloser(keyframe_map, config)


def _drive(closer: LoopCloser, frames, T_world_body, indices, drift: np.ndarray, t0_ns: int, first_id: int):
    """Hands over ``frames[indices]`` as keyframes with odometry ``drift @ truth`` (path and covariance from
    the truth)."""
    covariance = np.diag([1e-8] * 3 + [1e-5] * 3)
    # The jump back to the start of the drive is the drifted leg: its odometry is uncertain (as after a
    # VO loss), by about the drift.
    jump = np.diag([np.radians(5.0) ** 2] * 3 + [3.0**2] * 3) if first_id > 0 else 0.0
    path = 0.0
    for n, i in enumerate(indices):
        if n:
            path += float(np.linalg.norm(T_world_body[i, :3, 3] - T_world_body[indices[n - 1], :3, 3]))
        closer.add_keyframe(
            first_id + n, t0_ns + n * 10**8, frames[i].image_left, frames[i].image_right,
            drift @ T_world_body[i], covariance * (first_id + n + 1) + jump, path + 100.0 * (first_id > 0),
        )  # fmt: skip


def _pose_error(T_a, T_b) -> tuple[float, float]:
    E = invert_transform(T_a) @ T_b
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def test_revisit_with_drift_is_found_verified_and_corrected(kitti):
    rig, frames, T_world_body = kitti
    closer = _closer(rig)
    try:
        even, odd = list(range(0, len(frames), 2)), list(range(1, len(frames), 2))
        _drive(closer, frames, T_world_body, even, np.eye(4), 0, 0)
        np.testing.assert_allclose(closer.T_map_odom, np.eye(4), atol=1e-6)  # no loop within one pass
        drift = _drift(3.0, [2.0, -1.0, 0.5])
        _drive(closer, frames, T_world_body, odd, drift, SECOND_PASS_NS, len(even))
        counts = closer.counters()
        assert counts.get("loops_accepted", 0) >= 10, counts
        # Every accepted loop agrees with ground truth (no false loop), and the corrected second pass lands
        # on the truth: T_map_odom undoes the drift.
        for event in closer.events:
            if event.accepted:
                truth = (
                    invert_transform(T_world_body[even[event.candidate_id]])
                    @ T_world_body[odd[event.query_id - len(even)]]
                )
                error_m, error_deg = _pose_error(truth, event.T_candidate_query)
                assert error_m < 0.3 and error_deg < 1.0
        before_m, _ = _pose_error(T_world_body[odd[-1]], drift @ T_world_body[odd[-1]])
        after_m, after_deg = _pose_error(
            T_world_body[odd[-1]], closer.T_map_odom @ drift @ T_world_body[odd[-1]]
        )
        # What is left is the loops' own bias (KITTI's stereo points at 10-50 m: ~0.5 % of scale along the
        # drive) spread over both passes, not the drift.
        assert before_m > 2.0 and after_m < 0.4 and after_deg < 0.3, (before_m, after_m, after_deg)
        # The keyframe map is re-anchored: the second pass's keyframes sit near the truth too.
        errors = [
            _pose_error(T_world_body[odd[k.keyframe_id - len(even)]], k.T_map_body)[0]
            for k in closer.map
            if k.keyframe_id >= len(even)
        ]
        assert np.median(errors) < 0.3 and len(closer.map) == len(frames)
    finally:
        closer.stop()


def test_a_verified_match_far_from_the_odometry_is_refused_with_its_reason(kitti, caplog):
    rig, frames, T_world_body = kitti
    closer = _closer(rig)
    try:
        _drive(closer, frames, T_world_body, list(range(0, 30, 2)), np.eye(4), 0, 0)
        # The second pass believes it is 40 m away: the images match (the forest repeats itself), the
        # odometry says it cannot be the same place. Refused, logged, nothing moves.
        with caplog.at_level(logging.INFO, logger="mapping.loop_closure"):
            _drive(
                closer,
                frames,
                T_world_body,
                list(range(1, 30, 2)),
                _drift(0.0, [40.0, 0, 0]),
                SECOND_PASS_NS,
                15,
            )
        counts = closer.counters()
        assert counts.get("loops_accepted", 0) == 0 and counts.get("loops_refused", 0) >= 5, counts
        assert "disagrees with the odometry" in caplog.text
        np.testing.assert_allclose(closer.T_map_odom, np.eye(4), atol=1e-9)
    finally:
        closer.stop()


def test_a_single_unconfirmed_match_is_not_accepted(kitti):
    rig, frames, T_world_body = kitti
    closer = _closer(rig)
    try:
        _drive(closer, frames, T_world_body, list(range(0, 30, 2)), np.eye(4), 0, 0)
        _drive(closer, frames, T_world_body, [11], _drift(1.0, [1.0, 0, 0]), SECOND_PASS_NS, 15)
        assert closer.counters().get("loops_accepted", 0) == 0
        np.testing.assert_allclose(closer.T_map_odom, np.eye(4), atol=1e-9)
    finally:
        closer.stop()


def _prior_map(rig, frames, T_world_body, indices, poses=None) -> KeyframeMap:
    from mapping.keyframe_map import MapKeyframe
    from mapping.place_features import extract_place_features

    prior = KeyframeMap(Vocabulary.load(), rig.cam0.T_body_cam, rig.cam0.K, rig.baseline_m)
    for n, i in enumerate(indices):
        features = extract_place_features(
            frames[i].image_left, frames[i].image_right, rig.cam0.K, rig.baseline_m
        )
        T = T_world_body[i] if poses is None else poses[n]
        prior.add(MapKeyframe(1000 + n, n, T, features, fixed=True))
    return prior


def _live_closer(rig, prior: KeyframeMap) -> LoopCloser:
    live = KeyframeMap(prior.vocabulary, prior.T_body_cam0, prior.K_rectified, prior.baseline_m)
    for keyframe in prior:
        live.add(keyframe)
    return LoopCloser(live, LoopClosureConfig(enabled=True, threaded=False))


def test_relocalisation_against_a_prior_map_puts_the_odometry_in_the_map_frame(kitti):
    rig, frames, T_world_body = kitti
    prior = _prior_map(rig, frames, T_world_body, range(0, 30, 2))
    closer = _live_closer(rig, prior)
    try:
        # A new flight: its odometry starts at its own origin (the truth moved by 25 m and 20 degrees).
        offset = _drift(20.0, [25.0, -5.0, 0.0])
        _drive(closer, frames, T_world_body, list(range(1, 30, 2)), offset, 0, 0)
        assert closer.relocalised
        after_m, after_deg = _pose_error(T_world_body[29], closer.T_map_odom @ offset @ T_world_body[29])
        assert after_m < 0.3 and after_deg < 0.5, (after_m, after_deg)
        assert all(k.fixed for k in closer.map if k.keyframe_id >= 1000)
        np.testing.assert_allclose(closer.map.get(1000).T_map_body, T_world_body[0], atol=1e-6)
    finally:
        closer.stop()


def test_relocalisation_in_the_wrong_place_is_refused(kitti, caplog):
    rig, frames, T_world_body = kitti
    # The prior map's places look like the drive but sit elsewhere, each one at another's pose (a forest
    # repeats itself): every match verifies, no two agree on where the vehicle is.
    indices = list(range(0, 30, 2))
    rng = np.random.default_rng(4)
    shuffled = T_world_body[indices][rng.permutation(len(indices))]
    shuffled[:, :3, :3] = [so3_exp(rng.uniform(-1, 1, 3)) @ R for R in shuffled[:, :3, :3]]
    closer = _live_closer(rig, _prior_map(rig, frames, T_world_body, indices, poses=shuffled))
    try:
        with caplog.at_level(logging.INFO, logger="mapping.loop_closure"):
            _drive(closer, frames, T_world_body, list(range(1, 30, 2)), np.eye(4), 0, 0)
        assert not closer.relocalised
        np.testing.assert_allclose(closer.T_map_odom, np.eye(4), atol=1e-9)
        assert "no second match agreed" in caplog.text
    finally:
        closer.stop()


def test_a_stopped_pose_graph_degrades_to_vio_with_a_logged_reason(kitti, caplog):
    rig, frames, T_world_body = kitti
    closer = _closer(rig)
    try:
        _drive(closer, frames, T_world_body, list(range(0, 20, 2)), np.eye(4), 0, 0)
        closer._graph.stop()  # the worker ends (as after a crash): its next call raises
        with caplog.at_level(logging.WARNING, logger="mapping.loop_closure"):
            _drive(
                closer,
                frames,
                T_world_body,
                list(range(1, 20, 2)),
                _drift(1.0, [1.0, 0, 0]),
                SECOND_PASS_NS,
                10,
            )
        assert closer.failure is not None and "pose graph" in closer.failure
        assert "flying on VIO" in caplog.text
        np.testing.assert_allclose(closer.T_map_odom, np.eye(4), atol=1e-9)  # the last correction holds
        assert len(closer.map) == 20  # keyframes are still kept (the map is saved after the flight)
    finally:
        closer.stop()


def test_estimator_output_moves_at_a_bounded_rate_when_loops_land_on_euroc(shared_data):
    """The EuRoC MH_01 clip (the MAV swung round its start, views revisited within seconds), VIO with loop
    closure: loops land, the output moves towards them no faster than the configured bound, and it ends no
    worse than VIO alone (the odometry of the same run, which loops never touch)."""
    from mapping.datasets import EurocDataset
    from mapping.estimator import Estimator, EstimatorConfig
    from mapping.evaluation import absolute_trajectory_error
    from mapping.messages import StereoFrame

    data = shared_data / "euroc-mh01-7s"
    dataset = EurocDataset(data, data / "groundtruth_tum.txt")
    loops = LoopClosureConfig(
        enabled=True, threaded=False, exclude_recent_s=1.5, max_candidates=2, keyframe_spacing_m=0.0
    )
    estimator = Estimator(dataset.rig, dataset.imu_noise, None, EstimatorConfig(loop_closure=loops))
    last_frame_ns = dataset.frame_times_ns[110]
    states, odometry = [], []
    try:
        for message in dataset.messages():
            if message.t_ns > last_frame_ns:
                break
            state = estimator.process(message)
            if state is not None and isinstance(message, StereoFrame):
                states.append(state)
                odometry.append(estimator.odometry_state)
        counts = estimator.counters()
        assert counts.get("loop_closure_loops_accepted", 0) >= 5, counts
        assert not np.allclose(estimator.T_map_odom, np.eye(4))
        output = np.array([s.position_world_m for s in states])
        vio = np.array([s.position_world_m for s in odometry])
        dt_s = np.diff([s.t_ns for s in states]) * 1e-9
        extra_step_m = np.linalg.norm(np.diff(output - vio, axis=0), axis=1)
        # The correction's own displacement, frame to frame (the heading part moves the body point as well).
        assert (extra_step_m <= loops.max_correction_speed_mps * dt_s + 1e-6).all(), extra_step_m.max()
        truth = dataset.ground_truth()
        truth_ns = np.array([t.t_ns for t in truth])
        reference = [truth[int(np.abs(truth_ns - s.t_ns).argmin())] for s in states]
        ate_loops = absolute_trajectory_error(states, reference).translation_m.rmse
        ate_vio = absolute_trajectory_error(odometry, reference).translation_m.rmse
        assert ate_loops <= 1.05 * ate_vio, (ate_loops, ate_vio)
    finally:
        estimator.close()


def test_threaded_loop_closure_returns_at_once_and_corrects_once_flushed(kitti):
    rig, frames, T_world_body = kitti
    floors = dict(odometry_sigma_fraction=0.005, odometry_sigma_floor_rad=2e-4, odometry_sigma_rad_per_m=0.0)
    keyframe_map = KeyframeMap(Vocabulary.load(), rig.cam0.T_body_cam, rig.cam0.K, rig.baseline_m)
    closer = LoopCloser(keyframe_map, LoopClosureConfig(enabled=True, threaded=True, queue_size=64, **floors))
    try:
        even, odd = list(range(0, len(frames), 2)), list(range(1, len(frames), 2))
        drift = _drift(3.0, [2.0, -1.0, 0.5])
        tic = time.perf_counter()
        _drive(closer, frames, T_world_body, even, np.eye(4), 0, 0)
        _drive(closer, frames, T_world_body, odd, drift, SECOND_PASS_NS, len(even))
        handed_s = time.perf_counter() - tic
        assert closer.flush(timeout_s=60.0)
        # Handing 51 keyframes over took a fraction of their processing (features, queries, verification).
        assert handed_s < 1.0, handed_s
        assert closer.counters().get("keyframes_dropped", 0) == 0
        assert closer.counters().get("loops_accepted", 0) >= 10
        after_m, _ = _pose_error(T_world_body[odd[-1]], closer.T_map_odom @ drift @ T_world_body[odd[-1]])
        assert after_m < 0.4, after_m
        # Flushed, the map holds the pose graph's final answer: the second pass re-anchored near the truth.
        errors = [
            _pose_error(T_world_body[odd[k.keyframe_id - len(even)]], k.T_map_body)[0]
            for k in closer.map
            if k.keyframe_id >= len(even)
        ]
        assert np.max(errors) < 0.5, np.max(errors)
    finally:
        closer.stop()

"""Loop closure on real frames: KITTI seq1 driven twice (even frames, then the odd ones with a known drift).

The second pass sees the first pass's places from 0.6-1.2 m away; its odometry carries a rigid drift (a few
metres and degrees), which the verified loops must remove: the corrected poses land near ground truth.
"""

from __future__ import annotations

import logging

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

"""The keyframe map on real KITTI seq1 frames: storage, candidates, re-anchoring, the estimator's hooks."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import make_transform
from mapping.keyframe_map import KeyframeMap, KeyframeMapError, MapKeyframe
from mapping.vocabulary import Vocabulary
from tests.mapping._place_data import kitti_sequence


@pytest.fixture(scope="module")
def kitti(shared_data):
    return kitti_sequence(shared_data, step=4)


@pytest.fixture(scope="module")
def vocabulary() -> Vocabulary:
    return Vocabulary.load()


def _map(kitti, vocabulary, fixed: bool = False) -> KeyframeMap:
    keyframe_map = KeyframeMap(vocabulary, np.eye(4), kitti.K, 0.54)
    for i, features in enumerate(kitti.features):
        keyframe_map.add(MapKeyframe(10 + i, i * 10**8, kitti.T_world_cam[i], features, fixed=fixed))
    return keyframe_map


def test_map_keeps_order_and_finds_a_revisit_of_each_keyframe(kitti, vocabulary):
    keyframe_map = _map(kitti, vocabulary)
    assert len(keyframe_map) == len(kitti.features)
    assert [k.keyframe_id for k in keyframe_map] == list(range(10, 10 + len(kitti.features)))
    np.testing.assert_allclose(
        keyframe_map.get(12).T_map_body, kitti.T_world_cam[2], atol=1e-6
    )  # orthonormalised
    # The same image's features find their own keyframe first; excluded ids never come back.
    for i in (0, 5, len(kitti.features) - 1):
        found = keyframe_map.candidates(kitti.features[i], max_results=3)
        assert found[0].keyframe_id == 10 + i
        others = keyframe_map.candidates(kitti.features[i], max_results=3, exclude={10 + i})
        assert len(others) == 3 and all(c.keyframe_id != 10 + i for c in others)


def test_re_anchor_moves_free_keyframes_only_and_refuses_bad_poses(kitti, vocabulary):
    keyframe_map = _map(kitti, vocabulary)
    shift = make_transform(np.eye(3), np.array([1.0, 2.0, 3.0]))
    keyframe_map.re_anchor({10: shift @ kitti.T_world_cam[0]})
    np.testing.assert_allclose(
        keyframe_map.get(10).T_map_body[:3, 3], kitti.T_world_cam[0][:3, 3] + [1, 2, 3]
    )
    np.testing.assert_allclose(keyframe_map.get(11).T_map_body, kitti.T_world_cam[1], atol=1e-6)
    # Candidates are unchanged by re-anchoring (the index is not rebuilt).
    assert keyframe_map.candidates(kitti.features[0], 1)[0].keyframe_id == 10
    with pytest.raises(KeyframeMapError):
        keyframe_map.re_anchor({10: np.eye(4), 999: np.eye(4)})
    np.testing.assert_allclose(
        keyframe_map.get(10).T_map_body[:3, 3], kitti.T_world_cam[0][:3, 3] + [1, 2, 3]
    )
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(KeyframeMapError):
        keyframe_map.re_anchor({11: bad})
    with pytest.raises(KeyframeMapError):
        keyframe_map.add(MapKeyframe(10, 0, np.eye(4), kitti.features[0]))
    with pytest.raises(KeyframeMapError):
        keyframe_map.get(5)
    fixed = _map(kitti, vocabulary, fixed=True)
    fixed.re_anchor({10: shift})
    np.testing.assert_allclose(fixed.get(10).T_map_body, kitti.T_world_cam[0], atol=1e-6)


def test_estimator_takes_a_prior_map_as_fixed_keyframes_and_refuses_another_rig(
    kitti, vocabulary, shared_data
):
    from mapping.datasets import KittiOdometry
    from mapping.estimator import Estimator, EstimatorConfig
    from mapping.imu_preintegration import EUROC_IMU_NOISE

    rig = KittiOdometry(shared_data / "kitti-seq1").rig
    plain = Estimator(rig, EUROC_IMU_NOISE, config=EstimatorConfig(use_gps=False))
    assert len(plain.keyframe_map) == 0 and not plain.relocalised
    np.testing.assert_array_equal(plain.T_map_odom, np.eye(4))
    assert plain.config.loop_closure.enabled in (True, False)

    prior = KeyframeMap(vocabulary, rig.cam0.T_body_cam, rig.cam0.K, rig.baseline_m)
    for i, features in enumerate(kitti.features[:5]):
        prior.add(MapKeyframe(i, i, kitti.T_world_cam[i], features))
    estimator = Estimator(rig, EUROC_IMU_NOISE, config=EstimatorConfig(use_gps=False), prior_map=prior)
    assert [k.keyframe_id for k in estimator.keyframe_map] == list(range(5))
    assert all(k.fixed for k in estimator.keyframe_map)
    other = KeyframeMap(vocabulary, rig.cam0.T_body_cam, rig.cam0.K * 1.1, rig.baseline_m)
    with pytest.raises(KeyframeMapError, match="rig"):
        Estimator(rig, EUROC_IMU_NOISE, config=EstimatorConfig(use_gps=False), prior_map=other)

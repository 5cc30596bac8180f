"""Relocalisation on real frames: a consensus before the first, a gate after it, nothing on another place."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import make_transform
from mapping.keyframe_map import KeyframeMap, MapKeyframe
from mapping.relocalisation import RelocalisationConfig, Relocaliser
from mapping.vocabulary import Vocabulary
from tests.mapping._place_data import euroc_sequence, kitti_sequence

pytestmark = pytest.mark.data

# KITTI's ground truth is of cam0 (rectified, optical): use it as the body, so T_body_cam0 = I.
SIX_DOF = RelocalisationConfig(gravity_aligned=False)


@pytest.fixture(scope="module")
def kitti(shared_data):
    """(a map of KITTI seq1's even frames 0-30 at their true poses, the sequence of every frame)."""
    sequence = kitti_sequence(shared_data, step=1)
    keyframe_map = KeyframeMap(Vocabulary.load(), np.eye(4), sequence.K, 0.537)
    for index in range(0, 31, 2):
        keyframe_map.add(MapKeyframe(index, index, sequence.T_world_cam[index], sequence.features[index]))
    return keyframe_map, sequence


def _odom(sequence, index, T_odom_world):
    return T_odom_world @ sequence.T_world_cam[index]


def test_one_verified_match_is_not_trusted_two_that_agree_are(kitti):
    keyframe_map, sequence = kitti
    # The odometry frame of the relocalising run: 20 m and 30 deg away from the map's.
    T_odom_world = make_transform(
        np.array([[np.cos(0.5), -np.sin(0.5), 0], [np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]]),
        [20.0, -3.0, 1.0],
    )
    relocaliser = Relocaliser(keyframe_map, SIX_DOF)
    first = relocaliser.process(0, 0, sequence.features[5], _odom(sequence, 5, T_odom_world))
    assert not first.accepted and "consensus" in first.reason and first.hypothesis is not None
    assert not relocaliser.relocalised
    second = relocaliser.process(1, 1, sequence.features[7], _odom(sequence, 7, T_odom_world))
    assert second.accepted and second.reason == "relocalised" and relocaliser.first_relocalised_t_ns == 1
    # T_map_odom is the inverse of the odometry frame's offset, to the VO-free accuracy of one PnP.
    error = relocaliser.T_map_odom @ T_odom_world
    assert np.linalg.norm(error[:3, 3]) < 0.15
    assert np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1))) < 0.5


def test_after_relocalising_a_match_that_would_jump_the_estimate_is_refused(kitti):
    keyframe_map, sequence = kitti
    relocaliser = Relocaliser(keyframe_map, SIX_DOF)
    for query, index in enumerate((3, 5)):
        relocaliser.process(query, query, sequence.features[index], sequence.T_world_cam[index])
    assert relocaliser.relocalised
    before = relocaliser.T_map_odom
    # The odometry says the body is 2 m from where the images put it: the match is refused, not followed.
    shifted = make_transform(np.eye(3), [0.0, 2.0, 0.0]) @ sequence.T_world_cam[9]
    result = relocaliser.process(2, 2, sequence.features[9], shifted)
    assert not result.accepted and "disagrees" in result.reason
    np.testing.assert_array_equal(relocaliser.T_map_odom, before)
    assert relocaliser.counters["refused_jumps"] == 1
    # A match consistent with the current correction is taken.
    assert relocaliser.process(3, 3, sequence.features[11], sequence.T_world_cam[11]).reason == "updated"


def test_frames_of_another_place_never_relocalise(kitti, shared_data):
    keyframe_map, _ = kitti
    relocaliser = Relocaliser(keyframe_map, SIX_DOF)
    other = euroc_sequence(shared_data, step=5)
    for query, (features, T_world_cam) in enumerate(zip(other.features, other.T_world_cam, strict=True)):
        assert not relocaliser.process(query, query, features, T_world_cam).accepted
    assert not relocaliser.relocalised and relocaliser.counters.get("verified", 0) == 0

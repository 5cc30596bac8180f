"""A self-similar forest: frames of another seed's world never relocalise on a map of the first; frames of the
same world on a track 1.5 m aside do, at the right place."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import make_transform
from mapping.keyframe_map import KeyframeMap, MapKeyframe
from mapping.place_features import extract_place_features
from mapping.relocalisation import Relocaliser
from mapping.vocabulary import Vocabulary
from sim.world import World
from tests.mapping._sim_frames import camera, pose, world_config

pytestmark = pytest.mark.sim

AGL_M = 3.3  # low among the trees, where the forward stereo sees depth
XS_M = np.arange(-10.0, 10.5, 1.0)
# The relocalising run's odometry frame: 12 m and 0.4 rad from the map's.
T_ODOM_WORLD = make_transform(
    np.array([[np.cos(0.4), -np.sin(0.4), 0.0], [np.sin(0.4), np.cos(0.4), 0.0], [0.0, 0.0, 1.0]]),
    [12.0, -5.0, 0.0],
)


def _features(world: World, poses):
    cam = camera(world, width_px=640)
    try:
        out = []
        for T_world_body in poses:
            rendered = cam.render(T_world_body)
            out.append(
                extract_place_features(
                    rendered.image_left, rendered.image_right, cam.rig.cam0.K, cam.rig.baseline_m
                )
            )
        return out, cam.rig
    finally:
        cam.close()


@pytest.fixture(scope="module")
def forest_map():
    """A map of seed 7's forest along y = 0 (a keyframe per metre, facing +x), and the query poses."""
    config = world_config(relief_m=1.0)
    with World.build(config, 7) as world:
        poses = [pose(world, x, 0.0, 0.0, AGL_M) for x in XS_M]
        features, rig = _features(world, poses)
        queries = [pose(world, x + 0.5, 1.5, 0.05, AGL_M) for x in XS_M[:12]]
        same_world = _features(world, queries)[0]
    keyframe_map = KeyframeMap(Vocabulary.load(), rig.cam0.T_body_cam, rig.cam0.K, rig.baseline_m)
    for k, (T, f) in enumerate(zip(poses, features, strict=True)):
        keyframe_map.add(MapKeyframe(k, k, T, f))
    with World.build(config, 8) as other:
        other_queries = [pose(other, x + 0.5, 1.5, 0.05, AGL_M) for x in XS_M[:12]]
        other_world = _features(other, other_queries)[0]
    return keyframe_map, (queries, same_world), (other_queries, other_world)


def test_the_same_forest_from_another_track_relocalises_at_the_right_place(forest_map):
    keyframe_map, (poses, features), _ = forest_map
    relocaliser = Relocaliser(keyframe_map)
    for query, (T_world_body, f) in enumerate(zip(poses, features, strict=True)):
        relocaliser.process(query, query, f, T_ODOM_WORLD @ T_world_body)
    assert relocaliser.relocalised and relocaliser.first_relocalised_t_ns <= 4
    # The map frame is the world here: T_map_odom undoes the odometry frame's offset.
    error = relocaliser.T_map_odom @ T_ODOM_WORLD
    assert np.linalg.norm(error[:3, 3]) < 0.2 and abs(np.arctan2(error[1, 0], error[0, 0])) < np.radians(1.0)


def test_another_seeds_forest_never_relocalises(forest_map):
    keyframe_map, _, (poses, features) = forest_map
    relocaliser = Relocaliser(keyframe_map)
    results = [
        relocaliser.process(query, query, f, T_ODOM_WORLD @ T)
        for query, (T, f) in enumerate(zip(poses, features, strict=True))
    ]
    assert not relocaliser.relocalised and not any(r.accepted for r in results)
    assert relocaliser.T_map_odom is None and relocaliser.counters["queries"] == len(poses)

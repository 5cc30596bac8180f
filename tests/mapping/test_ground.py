"""Ground segmentation against the simulator's segmentation, plane tracking, no-ground frames."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import make_transform
from mapping.ground import GroundConfig, GroundSegmenter
from sim.world import World

from ._sim_frames import camera, f1_poses, ground_f1, world_config


def _factory(cam):
    fb = cam.rig.cam0.fx_px * cam.rig.baseline_m / 2.0  # the fast matcher works at half resolution
    return lambda: GroundSegmenter(GroundConfig(), fb)


@pytest.mark.sim
@pytest.mark.parametrize("relief_m, target", [(0.0, 0.97), (1.0, 0.95)])
def test_ground_f1_against_segmentation(relief_m, target):
    with World.build(world_config(relief_m), 11) as world:
        cam = camera(world)
        f1 = ground_f1(world, cam, f1_poses(world, 4), _factory(cam))
    assert f1 >= target, f"F1 {f1:.3f} on relief {relief_m} m"


def _plane_points(rng, normal, offset, n=3000):
    xy = rng.uniform([2, -8], [14, 8], (n, 2))
    a, b, c = normal
    z = -(a * xy[:, 0] + b * xy[:, 1] + offset) / c
    return np.column_stack([xy, z + rng.normal(0, 0.02, n)]).astype(np.float32)


def _camera_pose(z=2.5):
    # Camera optical frame looking along world +x, level: x right = -y world, y down = -z world.
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return make_transform(R, [0.0, 0.0, z])


def test_sloped_plane_found_then_tracked_and_obstacles_kept():
    rng = np.random.default_rng(0)
    normal = np.array([-0.1, 0.05, 1.0]) / np.linalg.norm([-0.1, 0.05, 1.0])
    ground = _plane_points(rng, normal, 0.0)
    box = np.column_stack(
        [rng.uniform(6, 6.5, 400), rng.uniform(-0.5, 0.5, 400), rng.uniform(1.6, 2.5, 400)]
    )  # >= 1 m above the slope
    points = np.vstack([ground, box.astype(np.float32)])
    depth = points[:, 0].copy()
    seg = GroundSegmenter(GroundConfig(refit_every_frames=3), focal_baseline_px_m=19.2)
    T = _camera_pose()
    first = seg.segment(points, depth, T)
    assert first.refitted and first.plane is not None
    assert np.degrees(np.arccos(first.plane.normal_world @ normal)) < 2.0
    assert first.is_ground[: len(ground)].mean() > 0.97
    assert not first.is_ground[len(ground) :].any()
    second = seg.segment(points, depth, T)
    assert not second.refitted  # tracked, not refitted
    assert np.degrees(np.arccos(second.plane.normal_world @ normal)) < 2.0


def test_no_ground_in_view_gives_no_plane():
    rng = np.random.default_rng(1)
    # A vertical wall ahead, nothing below the camera.
    wall = np.column_stack([np.full(2000, 8.0), rng.uniform(-5, 5, 2000), rng.uniform(2.6, 8, 2000)])
    seg = GroundSegmenter(GroundConfig(), 19.2)
    result = seg.segment(wall.astype(np.float32), np.full(2000, 8.0, np.float32), _camera_pose())
    assert result.plane is None and not result.is_ground.any()
    empty = seg.segment(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), _camera_pose())
    assert empty.plane is None and empty.is_ground.size == 0


def test_nan_pose_gives_no_plane():
    rng = np.random.default_rng(2)
    points = _plane_points(rng, np.array([0, 0, 1.0]), 0.0)
    T = _camera_pose()
    T[0, 3] = np.nan
    result = GroundSegmenter(GroundConfig(), 19.2).segment(points, points[:, 0].copy(), T)
    assert result.plane is None

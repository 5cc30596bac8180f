"""Ground segmentation against the simulator's segmentation, plane tracking, no-ground frames."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import make_transform, rotation_from_rpy
from mapping.ground import GroundConfig, GroundSegmenter
from sim.world import World

from ._sim_frames import camera, f1_poses, ground_f1, world_config


def _factory(cam):
    fb = cam.rig.cam0.fx_px * cam.rig.baseline_m / 2.0  # the fast matcher works at half resolution
    return lambda: GroundSegmenter(GroundConfig(), fb)


@pytest.mark.sim
@pytest.mark.parametrize(
    "relief_m, width_px, world_seed, target",
    [
        (0.0, 320, 11, 0.97),
        (1.0, 320, 11, 0.95),
        (1.5, 320, 11, 0.95),
        (2.0, 320, 11, 0.95),
        (2.0, 320, 5, 0.95),
        (0.0, 640, 11, 0.97),
        (1.5, 640, 11, 0.95),
        (2.0, 640, 11, 0.95),
        (3.0, 320, 11, 0.93),
        (3.0, 320, 5, 0.93),
        (3.0, 640, 11, 0.93),
    ],
)
def test_ground_f1_against_segmentation(relief_m, width_px, world_seed, target):
    # 1.5 m is the default world's relief; 2.0 m hills are steep (slopes near 30 degrees), 3.0 m hills reach
    # 45-50 degrees.
    with World.build(world_config(relief_m), world_seed) as world:
        cam = camera(world, width_px)
        f1 = ground_f1(world, cam, f1_poses(world, 4), _factory(cam))
    assert f1 >= target, f"F1 {f1:.3f} on relief {relief_m} m at width {width_px}, world {world_seed}"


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


def test_refit_on_tilt_change_not_on_yaw():
    rng = np.random.default_rng(3)
    points = _plane_points(rng, np.array([0, 0, 1.0]), 0.0)
    seg = GroundSegmenter(GroundConfig(refit_every_frames=100, refit_attitude_change_deg=5.0), 19.2)
    T = _camera_pose()
    assert seg.segment(points, points[:, 0].copy(), T).refitted
    yawed = T.copy()
    yawed[:3, :3] = rotation_from_rpy(0.0, 0.0, np.radians(30.0)) @ T[:3, :3]
    assert not seg.segment(points, points[:, 0].copy(), yawed).refitted  # the world plane still holds
    tilted = T.copy()
    tilted[:3, :3] = rotation_from_rpy(0.0, np.radians(10.0), 0.0) @ T[:3, :3]
    assert seg.segment(points, points[:, 0].copy(), tilted).refitted


def test_points_just_below_the_plane_are_ground_and_tolerance_grows_with_range():
    rng = np.random.default_rng(4)
    points = _plane_points(rng, np.array([0, 0, 1.0]), 0.0)
    probes = np.array([[3.0, 0.0, -0.5], [3.0, 0.0, 0.5], [12.0, 0.0, 0.5], [12.0, 0.0, 3.0]], np.float32)
    everything = np.vstack([points, probes])
    result = GroundSegmenter(GroundConfig(), 19.2).segment(
        everything, everything[:, 0].copy(), _camera_pose()
    )
    dip, near_bump, far_bump, far_trunk = result.is_ground[-4:]
    assert dip and not near_bump  # a dip is ground; 0.5 m up at 3 m is above the near tolerance
    assert far_bump and not far_trunk  # 0.5 m at 12 m is within the stereo error there; 3 m is not


def test_local_surface_follows_a_hill_one_plane_cannot():
    # Ground rising ahead along a parabola (2.9 m over 12 m), a box 1.2-2 m above it at 10 m.
    rng = np.random.default_rng(5)
    x = rng.uniform(2.0, 14.0, 6000)
    y = rng.uniform(-6.0, 6.0, 6000)
    ground = np.column_stack([x, y, 0.02 * (x - 2.0) ** 2 + rng.normal(0, 0.02, x.size)])
    bx = rng.uniform(9.8, 10.2, 300)
    box = np.column_stack(
        [bx, rng.uniform(-0.5, 0.5, 300), 0.02 * (bx - 2.0) ** 2 + rng.uniform(1.2, 2.0, 300)]
    )
    points = np.vstack([ground, box]).astype(np.float32)
    result = GroundSegmenter(GroundConfig(), 19.2).segment(points, points[:, 0].copy(), _camera_pose())
    assert result.plane is not None
    is_ground, height = result.is_ground[: len(ground)], result.height_m[: len(ground)]
    assert is_ground.mean() > 0.97
    far = x > 12.0  # where the ground is about 1 m above the global plane (fitted on the near slope)
    assert np.median(result.plane.distance_m(points[: len(ground)][far])) > 0.8
    assert np.median(np.abs(height[far])) < 0.1  # but on the fitted surface
    assert not result.is_ground[len(ground) :].any()


def test_plane_found_through_pixel_locked_disparities():
    # Level ground 2.5 m below a level camera (f·B = 9.6 px·m, the 320 px rig at half resolution), its
    # disparities pulled 70 % of the way to whole pixels as SGBM's sub-pixel step does: the far points form
    # sheets of constant depth (9.6 m, 4.8 m, 3.2 m) along the viewing rays.
    rng = np.random.default_rng(6)
    fb = 9.6
    ground = np.column_stack([rng.uniform(2.0, 14.0, 8000), rng.uniform(-6.0, 6.0, 8000), np.zeros(8000)])
    ray = ground - np.array([0.0, 0.0, 2.5])
    disparity = fb / ground[:, 0]
    locked = disparity + 0.7 * (np.round(disparity) - disparity)
    points = (np.array([0.0, 0.0, 2.5]) + ray * (disparity / locked)[:, None]).astype(np.float32)
    result = GroundSegmenter(GroundConfig(), fb).segment(points, points[:, 0].copy(), _camera_pose())
    assert result.plane is not None
    assert result.plane.tilt_deg() < 3.0
    camera_height = float(result.plane.distance_m(np.array([[0.0, 0.0, 2.5]], np.float32))[0])
    assert abs(camera_height - 2.5) < 0.15
    assert result.is_ground.mean() > 0.97


def test_canopy_tops_with_the_ground_seen_far_below_them_are_not_the_ground():
    """Down a slope: tree tops 1.5 m below the camera, dense and near; the ground 4 m lower between them."""
    rng = np.random.default_rng(3)
    level = np.array([0.0, 0.0, 1.0])
    canopy = _plane_points(rng, level, -4.5, n=3000)  # tops at z = 4.5
    ground = _plane_points(rng, level, -0.5, n=1200)  # ground at z = 0.5, 22 % of the region
    points = np.vstack([canopy, ground])
    seg = GroundSegmenter(GroundConfig(), focal_baseline_px_m=19.2)
    result = seg.segment(points, points[:, 0].copy(), _camera_pose(z=6.0))
    assert result.plane is not None
    assert abs(float(result.plane.distance_m(np.array([[5.0, 0.0, 0.5]]))[0])) < 0.2  # the real ground
    assert not result.is_ground[: len(canopy)].any()
    # With the ground hidden (a closed canopy) the tops are all there is to fit, and are taken.
    hidden = GroundSegmenter(GroundConfig(), focal_baseline_px_m=19.2).segment(
        canopy, canopy[:, 0].copy(), _camera_pose(z=6.0)
    )
    assert (
        hidden.plane is not None and abs(float(hidden.plane.distance_m(np.array([[5.0, 0.0, 4.5]]))[0])) < 0.2
    )


def test_a_rejected_plane_that_holds_every_point_leaves_no_plane_and_no_error():
    """Open3D raises on fewer than three points: the retry without the rejected plane's inliers must stop."""
    rng = np.random.default_rng(5)
    xy = rng.uniform([2, -8], [10, 8], (600, 2))  # all in the expected-ground region
    points = np.column_stack([xy, 3.0 - xy[:, 0]]).astype(np.float32)  # 45°, steeper than max_slope_deg
    result = GroundSegmenter(GroundConfig(max_slope_deg=35.0), focal_baseline_px_m=19.2).segment(
        points, points[:, 0].copy(), _camera_pose(z=2.5)
    )
    assert result.plane is None and not result.is_ground.any()

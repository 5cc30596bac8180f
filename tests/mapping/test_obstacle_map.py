"""ObstacleMapper on simulated frames: trees mapped, ground free, bad input leaves the grid unchanged."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from mapping.messages import StereoFrame
from mapping.obstacle_map import ObstacleMapper
from mission.simulated.determinism import deterministic_numerics
from sim.world import World

from ._sim_frames import camera, pose, world_config


@pytest.fixture(scope="module")
def scene():
    world = World.build(world_config(0.5), 11)
    cam = camera(world)
    # Four headings from the middle of the clearing, a little apart.
    poses = [pose(world, 0.5 * k, 0.0, yaw) for k, yaw in enumerate(np.linspace(0, 2 * np.pi, 8, False))]
    frames = []
    for k, T in enumerate(poses):
        r = cam.render(T)
        frames.append(StereoFrame(k * 100_000_000, r.image_left, r.image_right))
    yield world, cam, poses, frames
    world.close()


@pytest.fixture(scope="module")
def mapped(scene):
    world, cam, poses, frames = scene
    mapper = ObstacleMapper(cam.rig)
    updates = [mapper.update(f, T) for f, T in zip(frames, poses, strict=True)]
    return mapper, updates


def _snapshot(mapper):
    return mapper.grid.to_array()[0].copy(), len(mapper.point_cloud().points)


@pytest.mark.sim
def test_near_trees_are_mapped_and_open_ground_is_free(scene, mapped):
    world, _, poses, _ = scene
    mapper, updates = mapped
    assert all(u.applied for u in updates)
    grid = mapper.grid
    near = [o for o in world.obstacles() if o.kind == "tree" and np.hypot(*o.position_world_m[:2]) < 10.0]
    assert near
    for tree in near:
        x, y = tree.position_world_m[:2]
        assert grid.distance_to_obstacle(x, y, 5.0) < 0.35 + 0.75, f"tree at {x:.1f},{y:.1f} not mapped"
    # Observed cells far from every object are free.
    log_odds, corner = grid.to_array()
    r = grid.config.resolution_m
    rows, cols = np.nonzero(log_odds <= grid.config.log_odds_free)
    free_cells = len(rows)
    occupied = grid.occupied_mask(log_odds)
    orow, ocol = np.nonzero(occupied)
    ox, oy = corner[0] + (ocol + 0.5) * r, corner[1] + (orow + 0.5) * r
    clear = np.ones(len(ox), bool)
    for o in world.obstacles():
        clear &= np.hypot(ox - o.position_world_m[0], oy - o.position_world_m[1]) > o.radius_m + 2 * r
    assert clear.sum() <= 0.02 * free_cells, f"{clear.sum()} false obstacle cells of {free_cells} free"


def test_point_cloud_and_ply_export(mapped, tmp_path):
    mapper, _ = mapped
    cloud = mapper.point_cloud()
    assert len(cloud.points) > 100
    path = tmp_path / "obstacles.ply"
    mapper.save_ply(path)
    again = o3d.io.read_point_cloud(str(path))
    assert len(again.points) == len(cloud.points)
    # Voxel-downsampled: no two points closer than a fraction of the voxel.
    tree = o3d.geometry.KDTreeFlann(again)
    _, _, d2 = tree.search_knn_vector_3d(again.points[0], 2)
    assert np.sqrt(d2[1]) > 0.01


def _bad_frames(frame):
    black = np.zeros_like(frame.image_left)
    white = np.full_like(frame.image_left, 255)
    return {
        "black": StereoFrame(1, black, black.copy()),
        "saturated": StereoFrame(1, white, white.copy()),
        "identical": StereoFrame(1, frame.image_left, frame.image_left.copy()),
    }


@pytest.mark.parametrize("name", ["black", "saturated", "identical"])
def test_bad_frames_leave_the_grid_unchanged(scene, name):
    _, cam, poses, frames = scene
    mapper = ObstacleMapper(cam.rig)
    mapper.update(frames[0], poses[0])
    before, cloud_before = _snapshot(mapper)
    update = mapper.update(_bad_frames(frames[0])[name], poses[0])
    assert not update.applied, name
    after, cloud_after = _snapshot(mapper)
    np.testing.assert_array_equal(after, before)
    assert cloud_after == cloud_before


@pytest.mark.parametrize("bad", ["nan", "not_rigid"])
def test_bad_pose_leaves_the_grid_unchanged(scene, bad):
    _, cam, poses, frames = scene
    mapper = ObstacleMapper(cam.rig)
    T = poses[0].copy()
    if bad == "nan":
        T[0, 3] = np.nan
    else:
        T[:3, :3] *= 2.0
    update = mapper.update(frames[0], T)
    assert not update.applied and update.reason == "bad pose"
    assert mapper.grid.tile_count == 0


@pytest.mark.sim
def test_steeply_tilted_vehicle_looking_at_the_sky_changes_nothing(scene):
    world, cam, _, _ = scene
    mapper = ObstacleMapper(cam.rig)
    T = pose(world, 0.0, 0.0, 0.0, pitch=-np.radians(80.0))  # nose up: only sky and canopy
    r = cam.render(T)
    update = mapper.update(StereoFrame(0, r.image_left, r.image_right), T)
    assert not update.applied
    assert mapper.grid.tile_count == 0


@pytest.mark.sim
def test_a_depth_error_limit_keeps_far_points_out_of_the_obstacles_but_not_out_of_free_space(scene):
    from mapping.obstacle_map import ObstacleMapperConfig

    world, cam, _, _ = scene
    mapper = ObstacleMapper(cam.rig, ObstacleMapperConfig(max_obstacle_depth_error_m=0.3))
    f_b = cam.rig.cam0.fx_px / 2 * cam.rig.baseline_m  # the fast matcher's half resolution
    assert mapper.obstacle_range_m == pytest.approx(np.sqrt(0.3 * f_b / 0.15))
    # Three views of the tree nearest the clearing, from 3.5 m, and the forest beyond it.
    tree = min(
        (o for o in world.obstacles() if o.kind == "tree"), key=lambda o: np.hypot(*o.position_world_m[:2])
    )
    xy = tree.position_world_m[:2]
    poses = []
    for bearing in np.radians([-20.0, 0.0, 20.0]) + np.arctan2(-xy[1], -xy[0]):
        x, y = xy + 3.5 * np.array([np.cos(bearing), np.sin(bearing)])
        poses.append(pose(world, x, y, bearing + np.pi))
    for k, T in enumerate(poses):
        r = cam.render(T)
        mapper.update(StereoFrame(k * 100_000_000, r.image_left, r.image_right), T)
    points = np.asarray(mapper.point_cloud().points)
    T_cams = [T @ cam.rig.cam0.T_body_cam for T in poses]
    # Each obstacle point lies within the range of some camera, as depth along its optical axis.
    depth = np.stack([(points - T[:3, 3]) @ T[:3, 2] for T in T_cams], axis=1)
    seen = (depth > 0) & (depth <= mapper.obstacle_range_m + 0.1)
    assert len(points) and np.all(seen.any(axis=1))
    # The tree within that range is mapped; the free rays still reach past the range.
    grid = mapper.grid
    assert grid.distance_to_obstacle(*xy, 5.0) < 0.35 + 0.75
    log_odds, corner = grid.to_array()
    rows, cols = np.nonzero(log_odds <= grid.config.log_odds_free)
    r = grid.config.resolution_m
    free_xy = np.stack([corner[0] + (cols + 0.5) * r, corner[1] + (rows + 0.5) * r], axis=1)
    reach = np.min(np.linalg.norm(free_xy[:, None, :] - np.array([T[:2, 3] for T in poses])[None], axis=2), 1)
    assert np.max(reach) > mapper.obstacle_range_m + 3.0


@pytest.mark.sim
@pytest.mark.parametrize("failure", ["all ground", "no plane"])
def test_the_flight_band_maps_what_is_at_the_vehicle_height_when_the_ground_segmentation_fails(
    scene, failure
):
    """A ground plane fitted on canopy tops calls everything ground; a steep descent can leave no plane."""
    from mapping.ground import GroundPlane, GroundResult
    from mapping.obstacle_map import ObstacleMapperConfig

    world, cam, poses, frames = scene

    def failed(points, depth, T_world_cam):
        n = len(points)
        if failure == "no plane":
            return GroundResult(np.zeros(n, bool), np.full(n, np.nan, np.float32), None, True)
        return GroundResult(
            np.ones(n, bool), np.zeros(n, np.float32), GroundPlane(np.array([0, 0, 1.0]), 0.0), True
        )

    mapped = {}
    for band in (None, 0.65):
        mapper = ObstacleMapper(cam.rig, ObstacleMapperConfig(flight_band_m=band))
        mapper.ground.segment = failed
        updates = [mapper.update(f, T) for f, T in zip(frames, poses, strict=True)]
        mapped[band] = (mapper, updates)
    blind, _ = mapped[None]
    assert blind.grid.occupied_mask(blind.grid.to_array()[0]).sum() == 0  # the failure hides every tree
    mapper, updates = mapped[0.65]
    assert all(u.applied for u in updates)
    points = np.asarray(mapper.point_cloud().points)
    heights = [T[2, 3] for T in poses]  # 2.5 m above the terrain under each pose
    assert len(points) and np.all(points[:, 2] >= min(heights) - 0.65 - 0.05)  # 0.05: the voxel centroids
    assert np.all(points[:, 2] <= max(heights) + 0.65 + 0.05)
    near = [o for o in world.obstacles() if o.kind == "tree" and np.hypot(*o.position_world_m[:2]) < 10.0]
    for tree in near:
        assert mapper.grid.distance_to_obstacle(*tree.position_world_m[:2], 5.0) < 0.35 + 0.75


def test_prefetched_matching_maps_what_matching_in_the_update_does(scene):
    """Frames matched in the mapper's thread (prefetched; one not; one after another frame's prefetch) build
    the very grid of frames matched in the update, with the numeric libraries on one thread as flights run
    them (SGBM's stripes follow OpenCV's thread count, open3d's RANSAC draws follow its threads' timing)."""
    _, cam, poses, frames = scene
    with deterministic_numerics():
        synchronous, prefetched = ObstacleMapper(cam.rig), ObstacleMapper(cam.rig)
        for k, (frame, T) in enumerate(zip(frames, poses, strict=True)):
            synchronous.update(frame, T)
            if k != 2:
                prefetched.prefetch(frames[(k + 1) % len(frames)] if k == 4 else frame)  # 4: another's
            prefetched.update(frame, T)
    np.testing.assert_array_equal(_snapshot(prefetched)[0], _snapshot(synchronous)[0])
    assert _snapshot(prefetched)[1] == _snapshot(synchronous)[1] > 0

"""Small simulated worlds and rendered frames shared by the mapping tests (module-scoped use)."""

from __future__ import annotations

import numpy as np

from mapping.disparity import StereoMatcher
from mapping.frames import make_transform, rotation_from_rpy
from mapping.obstacle_map import FAST_DISPARITY
from mapping.pointcloud import disparity_to_points, points_to_world
from sim.camera import StereoCamera, StereoCameraConfig
from sim.world import World
from sim.world_config import WorldConfig

WIDTH, HEIGHT = 320, 240


def world_config(relief_m: float) -> WorldConfig:
    return WorldConfig.model_validate(
        {
            "terrain": {"size_m": 60.0, "cell_m": 1.0, "texture_px": 512, "relief_amplitude_m": relief_m},
            "survey_area": {"xmin_m": -25.0, "xmax_m": 25.0, "ymin_m": -25.0, "ymax_m": 25.0},
            "trees": {"density_per_ha": 60.0, "clear_radius_m": 4.0},
            "rocks": {"count": 8},
            "bushes": {"count": 8},
            "specimens": {"count": 0},
        }
    )


def camera(world: World, width_px: int = WIDTH) -> StereoCamera:
    return StereoCamera(StereoCameraConfig(width_px=width_px, height_px=width_px * 3 // 4), world)


def pose(world: World, x: float, y: float, yaw: float, height_m: float = 2.5, roll: float = 0.0, pitch=0.0):
    return make_transform(
        rotation_from_rpy(roll, pitch, yaw), [x, y, world.terrain_height_m(x, y) + height_m]
    )


def ground_f1(
    world: World,
    cam: StereoCamera,
    poses,
    segmenter_factory,
    max_range_m: float = 15.0,
    disparity=FAST_DISPARITY,
) -> float:
    """Pooled F1 of ground vs not over points with a valid disparity (``disparity``: the matcher's
    settings), against the segmentation."""
    matcher = StereoMatcher(disparity)
    rig = cam.rig
    tp = fp = fn = 0
    for T in poses:
        rendered = cam.render(T)
        disparity = matcher.compute(rendered.image_left, rendered.image_right)
        pts = disparity_to_points(disparity, rig.cam0, rig.baseline_m, max_range_m)
        T_world_cam = T @ rig.cam0.T_body_cam
        world_pts = points_to_world(pts.points_cam_m, T_world_cam)
        result = segmenter_factory().segment(world_pts, pts.points_cam_m[:, 2], T_world_cam)
        truth = rendered.segmentation_left[pts.rows, pts.cols] == world.terrain_id
        tp += int((result.is_ground & truth).sum())
        fp += int((result.is_ground & ~truth).sum())
        fn += int((~result.is_ground & truth).sum())
    return 2 * tp / max(2 * tp + fp + fn, 1)


def f1_poses(world: World, count: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        x, y = rng.uniform(-10, 10, 2)
        out.append(pose(world, x, y, rng.uniform(-np.pi, np.pi)))
    return out

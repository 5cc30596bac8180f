"""Occupancy grid over a simulated flight against the world's true obstacles.

A low flight (2.5 m above ground) through a forest world, rendered by the simulator's stereo camera from
ground-truth poses: either the short loop (a circle of radius 12 m) or a lawnmower over a 40 m x 40 m part
of the world (legs 8 m apart, a frame every ``--step-m``; it sees many more trunks). Prints the fraction of
tree trunks that came within 15 m in view and are mapped, and the false obstacle cells as a fraction of
the observed free cells.

    .venv/bin/python bench/occupancy_sim.py [--flight loop|lawnmower] [--frames 60] [--width 320]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mapping.frames import make_transform, rotation_from_rpy
from mapping.messages import StereoFrame
from mapping.obstacle_map import ObstacleMapper
from mission.onboard.survey import lawnmower_rectangle
from sim.camera import StereoCamera, StereoCameraConfig
from sim.world import World
from sim.world_config import WorldConfig

WORLD = {
    "terrain": {"size_m": 60.0, "cell_m": 1.0, "texture_px": 512, "relief_amplitude_m": 0.8},
    "survey_area": {"xmin_m": -25.0, "xmax_m": 25.0, "ymin_m": -25.0, "ymax_m": 25.0},
    "trees": {"density_per_ha": 50.0, "clear_radius_m": 4.0},
    "rocks": {"count": 8},
    "bushes": {"count": 8},
    "specimens": {"count": 0},
}


def flight_poses(world: World, frames: int, altitude_m: float = 2.5) -> list[np.ndarray]:
    """A circle of radius 12 m, heading along the path, at constant height above the terrain."""
    poses = []
    for angle in np.linspace(0.0, 2.0 * np.pi, frames, endpoint=False):
        x, y = 12.0 * np.cos(angle), 12.0 * np.sin(angle)
        z = world.terrain_height_m(x, y) + altitude_m
        poses.append(make_transform(rotation_from_rpy(0.0, 0.0, angle + np.pi / 2.0), [x, y, z]))
    return poses


def lawnmower_poses(
    world: World, half_side_m: float = 20.0, spacing_m: float = 8.0, step_m: float = 1.0, altitude_m=2.5
) -> list[np.ndarray]:
    """Back-and-forth legs along x, ``spacing_m`` apart in y, heading along each leg, a pose every step_m.

    The legs are :func:`mission.onboard.survey.lawnmower_rectangle`'s (the first on ``y = -half_side_m``);
    the poses of every leg are the same x stations, ``step_m`` apart from ``x = -half_side_m``, so the legs
    flown west pass the points the legs flown east do.
    """
    h = half_side_m
    poses = []
    for line in lawnmower_rectangle(-h, h, -h, h, spacing_m):
        (x0, y), (x1, _) = line.start_xy_m, line.end_xy_m
        xs = np.arange(min(x0, x1), max(x0, x1) + 1e-9, step_m)
        yaw = float(np.arctan2(0.0, x1 - x0))
        for x in xs if x1 > x0 else xs[::-1]:
            z = world.terrain_height_m(x, y) + altitude_m
            poses.append(make_transform(rotation_from_rpy(0.0, 0.0, yaw), [x, y, z]))
    return poses


def evaluate(mapper: ObstacleMapper, world: World, poses, seen_range_m: float = 15.0) -> dict:
    grid = mapper.grid
    log_odds, origin = grid.to_array()
    r = grid.config.resolution_m
    occupied = grid.occupied_mask(log_odds)
    observed = log_odds != 0
    ny, nx = log_odds.shape
    xs = origin[0] + (np.arange(nx) + 0.5) * r
    ys = origin[1] + (np.arange(ny) + 0.5) * r
    cx, cy = np.meshgrid(xs, ys)
    near_obstacle = np.zeros_like(occupied)
    trees = [o for o in world.obstacles() if o.kind == "tree"]
    for o in world.obstacles():
        d = np.hypot(cx - o.position_world_m[0], cy - o.position_world_m[1])
        near_obstacle |= d <= o.radius_m + 2 * r
    free_truth = observed & ~near_obstacle
    false_cells = occupied & free_truth
    hfov = np.radians(90.0)
    seen = mapped = 0
    for tree in trees:
        in_view = False
        for T in poses:
            v = tree.position_world_m[:2] - T[:2, 3]
            dist = np.hypot(*v)
            bearing = np.arctan2(v[1], v[0]) - np.arctan2(T[1, 0], T[0, 0])
            bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
            if dist <= seen_range_m and abs(bearing) < hfov / 2 - 0.1:
                in_view = True
                break
        if not in_view:
            continue
        seen += 1
        trunk = np.hypot(cx - tree.position_world_m[0], cy - tree.position_world_m[1]) <= 0.35 + 3 * r
        mapped += bool((occupied & trunk).any())
    return {
        "trunks_seen": seen,
        "trunks_mapped": mapped,
        "trunks_mapped_percent": 100.0 * mapped / max(seen, 1),
        "observed_free_cells": int(free_truth.sum()),
        "false_obstacle_cells": int(false_cells.sum()),
        "false_percent": 100.0 * false_cells.sum() / max(free_truth.sum(), 1),
    }


def run(
    frames: int = 60,
    width: int = 320,
    seed: int = 4,
    flight: str = "loop",
    step_m: float = 1.0,
    trees_per_ha: float | None = None,
) -> dict:
    """Flies the loop (``frames`` poses) or the lawnmower, maps it, returns the figures."""
    world_dict = {**WORLD, "trees": {**WORLD["trees"]}}
    if trees_per_ha is not None:
        world_dict["trees"]["density_per_ha"] = trees_per_ha
    with World.build(WorldConfig.model_validate(world_dict), seed) as world:
        camera = StereoCamera(StereoCameraConfig(width_px=width, height_px=width * 3 // 4), world)
        mapper = ObstacleMapper(camera.rig)
        poses = flight_poses(world, frames) if flight == "loop" else lawnmower_poses(world, step_m=step_m)
        update_ms = []
        for k, T in enumerate(poses):
            rendered = camera.render(T)
            frame = StereoFrame(k * 100_000_000, rendered.image_left, rendered.image_right)
            start = time.perf_counter()
            mapper.update(frame, T)
            update_ms.append(1000 * (time.perf_counter() - start))
        result = {"frames": len(poses), **evaluate(mapper, world, poses)}
        result["median_update_ms"] = float(np.median(update_ms))
        return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--flight", choices=["loop", "lawnmower"], default="loop")
    parser.add_argument("--step-m", type=float, default=1.0, help="lawnmower distance between frames")
    parser.add_argument("--trees-per-ha", type=float, default=None, help="override the world's density")
    args = parser.parse_args()
    result = run(
        args.frames, args.width, flight=args.flight, step_m=args.step_m, trees_per_ha=args.trees_per_ha
    )
    for key, value in result.items():
        print(f"{key:24s} {value:.2f}" if isinstance(value, float) else f"{key:24s} {value}")


if __name__ == "__main__":
    main()

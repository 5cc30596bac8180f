"""How well the mapped flight level matches the true world: cells that block the flight level in the map but
not in truth, for several obstacle-depth limits (``ObstacleMapperConfig.max_obstacle_depth_error_m``).

Frames are rendered from TRUE poses along three survey lines at 3.1 m above the terrain of a suite world
(bench/mission_suite.py's seed 4, 64 trees/ha, 320x240), so only the stereo mapping is measured. A mapped cell
blocks the flight level when its lowest obstacle z is at most ``terrain + 3.1 + 0.65`` (the A* reference's
envelope); it is a false block when the true column of that cell holds nothing up to 0.25 m above that.

    .venv/bin/python bench/flight_level_map.py [--limits 0.3,0.5,none] [--seed 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mapping.frames import make_transform, rotation_from_rpy  # noqa: E402
from mapping.messages import StereoFrame  # noqa: E402
from mapping.obstacle_map import ObstacleMapper, ObstacleMapperConfig  # noqa: E402
from mapping.occupancy import OccupancyConfig  # noqa: E402
from mission.simulated.suite_world import suite_world  # noqa: E402
from sim.camera import StereoCamera  # noqa: E402
from sim.world import World  # noqa: E402

AGL_M, ENVELOPE_M = 3.1, 0.65


def true_lowest_z(world: World, x: float, y: float, probe: int) -> float:
    """Lowest world z (0.2 m steps from 0.3 m above the terrain) of an obstacle in the column at (x, y)."""
    client = world.client_id
    terrain = float(world.terrain_height_m(x, y))
    near = [
        o.object_id
        for o in world.obstacles()
        if np.hypot(*(o.position_world_m[:2] - [x, y])) <= o.radius_m + 0.5
    ]
    for z in np.arange(terrain + 0.3, terrain + 6.0, 0.2):
        p.resetBasePositionAndOrientation(probe, [x, y, z], [0, 0, 0, 1], physicsClientId=client)
        if any(p.getClosestPoints(probe, body, 0.0, physicsClientId=client) for body in near):
            return z - 0.125
    return np.inf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limits", default="0.3,0.5,none", help="depth-error limits, m ('none': 15 m range)")
    parser.add_argument("--seed", type=int, default=4)
    args = parser.parse_args()
    scenario = suite_world(args.seed)
    with World.build(scenario.world, scenario.seed) as world:
        camera = StereoCamera(scenario.camera, world)
        lines = ((-3.7, np.arange(-5, 16, 0.25), 0.0), (0.0, np.arange(16, -5, -0.25), np.pi))
        lines += ((3.5, np.arange(-5, 13, 0.25), 0.0),)
        frames = []
        for y, xs, yaw in lines:
            for x in xs:
                T = make_transform(rotation_from_rpy(0, 0, yaw), [x, y, world.terrain_height_m(x, y) + AGL_M])
                r = camera.render(T)
                frames.append((T, StereoFrame(len(frames) * 100_000_000, r.image_left, r.image_right)))
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.125, physicsClientId=world.client_id)
        probe = p.createMultiBody(0.0, shape, -1, [0, 0, -100.0], physicsClientId=world.client_id)
        truth: dict[tuple[float, float], float] = {}
        print(
            f"seed {args.seed}, {len(frames)} frames from true poses, "
            f"{scenario.camera.width_px}x{scenario.camera.height_px}"
        )
        for text in args.limits.split(","):
            limit = None if text == "none" else float(text)
            config = ObstacleMapperConfig(
                occupancy=OccupancyConfig(vehicle_radius_m=ENVELOPE_M),
                max_obstacle_above_vehicle_m=3.0,
                max_obstacle_depth_error_m=limit,
            )
            mapper = ObstacleMapper(camera.rig, config)
            start = time.process_time()
            for T, frame in frames:
                mapper.update(frame, T)
            cpu_ms = 1000 * (time.process_time() - start) / len(frames)
            grid = mapper.grid
            log_odds, origin = grid.to_array()
            res = grid.config.resolution_m
            low = grid._low_window(grid._cells(origin + 0.5 * res), log_odds.shape)  # noqa: SLF001
            blocking = false = 0
            for row, col in zip(*np.nonzero(grid.occupied_mask(log_odds)), strict=True):
                x, y = origin[0] + (col + 0.5) * res, origin[1] + (row + 0.5) * res
                level = float(world.terrain_height_m(x, y)) + AGL_M + ENVELOPE_M
                if low[row, col] <= level:
                    blocking += 1
                    key = (round(x, 3), round(y, 3))
                    if key not in truth:
                        truth[key] = true_lowest_z(world, x, y, probe)
                    false += truth[key] > level + 0.25
            print(
                f"limit {text:>5} m (obstacle range {mapper.obstacle_range_m:4.1f} m): {blocking:5d} cells "
                f"block the flight level, {false:5d} falsely ({100 * false / max(blocking, 1):4.1f} %); "
                f"{cpu_ms:.1f} ms CPU/frame"
            )


if __name__ == "__main__":
    main()

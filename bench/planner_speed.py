"""Planner + follower cycle time on one core: tangent bug (and Bug2) on an occupancy grid of a forest.

The grid is an :class:`mapping.occupancy.OccupancyGrid` (0.25 m, inflated by 0.6 m) holding random trunks
and canopies as the mapper would, with their lowest heights (canopies 2.6-4.0 m, the vehicle at 3.0 m: the
view's sphere round the flight level); a point vehicle flies through it to successive goals and every cycle
(scan + decision + follower setpoint) is timed. Prints the median and 95th percentile in ms.

    .venv/bin/python bench/planner_speed.py [--cycles 3000] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mapping.occupancy import OccupancyConfig, OccupancyGrid  # noqa: E402
from mission.onboard.bug2 import Bug2  # noqa: E402
from mission.onboard.follower import WaypointFollower  # noqa: E402
from mission.onboard.mapview import GridView  # noqa: E402
from mission.onboard.planning import PlanStatus  # noqa: E402
from mission.onboard.tangent_bug import TangentBug  # noqa: E402

FLIGHT_Z_M = 3.0


def forest_grid(seed: int) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    cells, lows = [], []
    for cx, cy, r in zip(
        rng.uniform(-30, 30, 60), rng.uniform(-30, 30, 60), rng.uniform(0.2, 2.0, 60), strict=True
    ):
        if np.hypot(cx, cy) < 4:
            continue
        xs, ys = np.meshgrid(np.arange(cx - r, cx + r, 0.25), np.arange(cy - r, cy + r, 0.25))
        inside = (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r
        cells.append(np.floor(np.c_[xs[inside], ys[inside]] / 0.25).astype(np.int64))
        # Trunks reach the ground; canopies (r >= 0.5 m) have their lowest point round the flight level.
        lows.append(np.full(int(inside.sum()), 0.0 if r < 0.5 else rng.uniform(2.6, 4.0), np.float32))
    cells, first = np.unique(np.concatenate(cells), axis=0, return_index=True)
    grid._add(cells, 3.0)  # noqa: SLF001 - a known map for the bench
    grid._lower(cells, np.concatenate(lows)[first])  # noqa: SLF001
    return grid


def bench(planner_cls, grid, cycles: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    view = GridView(grid)
    view.set_vehicle_z(FLIGHT_Z_M)
    planner = planner_cls(view)
    follower = WaypointFollower()
    x = np.zeros(2)
    yaw = 0.0
    follower.reset(yaw)
    planner.set_goal(rng.uniform(-25, 25, 2), x)
    times = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        step = planner.step(x)
        sp = follower.update(step.direction_xy, step.speed_mps, 0.0, 0.1, yaw)
        times.append(time.perf_counter() - t0)
        if step.status is not PlanStatus.ACTIVE:
            planner.set_goal(rng.uniform(-25, 25, 2), x)
        x = x + sp.velocity_world_mps[:2] * 0.1
        yaw = sp.yaw_rad
    return 1000 * np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    grid = forest_grid(args.seed)
    print(
        f"{'planner':<12} {'median ms':>10} {'p95 ms':>8}  "
        f"(planner + follower cycle, one core, {args.cycles} cycles)"
    )
    for name, cls in (("tangent_bug", TangentBug), ("bug2", Bug2)):
        ms = bench(cls, grid, args.cycles, args.seed)
        print(f"{name:<12} {np.median(ms):>10.3f} {np.percentile(ms, 95):>8.3f}")


if __name__ == "__main__":
    main()

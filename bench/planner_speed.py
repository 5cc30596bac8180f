"""Planner + follower cycle time on one core: tangent bug (and Bug2) on an occupancy grid of a forest.

The grid is an :class:`mapping.occupancy.OccupancyGrid` (0.25 m, inflated by 0.6 m) holding random trunks
and canopies as the mapper would, with their lowest heights (canopies 2.6-4.0 m, the vehicle at 3.0 m: the
view's sphere round the flight level), seen free between them but for unseen patches the size of a trunk's
shadow; a point vehicle flies through it to successive goals and every cycle (scan + decision + the speed
bound by the seen space, :func:`mission.onboard.planning.seen_speed_limit`, as the runner applies it +
follower setpoint) is timed, at each mission speed (the look-ahead grows with it). Prints the median and
95th percentile in ms.

    .venv/bin/python bench/planner_speed.py [--cycles 3000] [--seed 0] [--speeds 2,4,6]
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
from mission.onboard.follower import FollowerConfig, WaypointFollower  # noqa: E402
from mission.onboard.mapview import GridView  # noqa: E402
from mission.onboard.planning import PlanStatus, TangentBugConfig, seen_speed_limit  # noqa: E402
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
    seen_x, seen_y = np.meshgrid(np.arange(-140, 140), np.arange(-140, 140))
    seen = np.c_[seen_x.ravel(), seen_y.ravel()]
    shadows = np.floor(rng.uniform(-30, 30, (200, 2)) / 0.25).astype(np.int64)
    seen = seen[~np.isin(seen @ [1, 1 << 20], shadows @ [1, 1 << 20])]  # single unseen cells
    grid._add(seen, -2.0)  # noqa: SLF001
    resolved = np.zeros((280, 280), bool)
    resolved[seen[:, 1] + 140, seen[:, 0] + 140] = True
    grid.mark_resolved(np.array([-140, -140]), resolved)
    cells, first = np.unique(np.concatenate(cells), axis=0, return_index=True)
    grid._add(cells, 5.0)  # noqa: SLF001 - a known map for the bench
    grid._lower(cells, np.concatenate(lows)[first])  # noqa: SLF001
    return grid


def bench(planner_cls, grid, cycles: int, seed: int, speed_mps: float, seen: bool = True) -> np.ndarray:
    rng = np.random.default_rng(seed)
    view = GridView(grid)
    view.set_vehicle_z(FLIGHT_Z_M)
    planner = planner_cls(view, TangentBugConfig(max_speed_mps=speed_mps))
    follower = WaypointFollower(FollowerConfig(max_speed_mps=speed_mps))
    x = np.zeros(2)
    yaw = 0.0
    follower.reset(yaw)
    planner.set_goal(rng.uniform(-25, 25, 2), x)
    times = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        step = planner.step(x)
        speed = step.speed_mps
        if seen and step.status is PlanStatus.ACTIVE:
            d_goal = float(np.linalg.norm(planner.goal_xy - x))
            speed = min(speed, seen_speed_limit(planner.config, view, x, step.direction_xy, d_goal)[0])
        sp = follower.update(step.direction_xy, speed, 0.0, 0.1, yaw)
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
    parser.add_argument("--speeds", default="2,4,6", help="mission speeds, m/s, comma-separated")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    grid = forest_grid(args.seed)
    print(
        f"{'planner':<12} {'m/s':>4} {'median ms':>10} {'p95 ms':>8}  "
        f"(planner + seen-space speed + follower cycle, one core, {args.cycles} cycles)"
    )
    for speed in (float(v) for v in args.speeds.split(",")):
        for name, cls, seen in (
            ("tangent_bug", TangentBug, True),
            ("bug2", Bug2, True),
            ("tangent_bug, without the seen-space bound", TangentBug, False),
        ):
            ms = bench(cls, grid, args.cycles, args.seed, speed, seen)
            print(f"{name:<12} {speed:>4.1f} {np.median(ms):>10.3f} {np.percentile(ms, 95):>8.3f}")


if __name__ == "__main__":
    main()

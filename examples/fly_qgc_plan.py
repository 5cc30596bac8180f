"""Fly a QGroundControl waypoint file (QGC WPL 110) in the simulator.

``two_waypoints.waypoints`` beside this script holds home and two waypoints 3 m and 6 m west of it, 3 m
above home, as QGroundControl saves a mission; the flight takes off, flies them in order at that altitude,
comes home and lands.

    .venv/bin/python examples/fly_qgc_plan.py [--plan FILE.waypoints] [--out out/fly_qgc_plan]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mission.scripting import FlightResult, SimulatedVehicle, fly, load_qgc_plan

HERE = Path(__file__).parent
WORLD = HERE / "small_forest.yaml"
PLAN = HERE / "two_waypoints.waypoints"


def run(out_dir: str | Path, plan_path: str | Path = PLAN, progress: bool = False) -> FlightResult:
    """Loads the QGC WPL plan and flies it in the examples' small forest (whose home is the plan's).

    Args:
        out_dir: where the report goes.
        plan_path: the ``.waypoints`` file.
        progress: a progress bar over the waypoints.
    """
    plan = load_qgc_plan(plan_path)
    return fly(plan, SimulatedVehicle(world=WORLD), out_dir, station=False, progress=progress)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", type=Path, default=PLAN, help="QGC WPL 110 file")
    parser.add_argument("--out", type=Path, default=Path("out/fly_qgc_plan"), help="report folder")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    result = run(args.out, args.plan, progress=True)
    report = result.report
    for k, ((x, y), status) in enumerate(zip(result.waypoints_xy_m, result.waypoint_status, strict=True)):
        print(f"waypoint {k}: ({x:.1f}, {y:.1f}) m ENU {status}")
    print(
        f"{report.collisions} collisions, landed {result.home_offset_m:.1f} m from home; "
        f"report: {result.report_dir / 'report.md'}"
    )
    return 0 if report.completed and report.collisions == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Plan a lawnmower survey of a small polygon and fly it in the simulator, on the estimate.

The polygon is 3.5 m x 2 m, 3-6.5 m west of home in the examples' small forest; with 4 m between lines it is
one line, two waypoints. The flight takes off, flies the line, comes home and lands, and writes its report.

    .venv/bin/python examples/survey_polygon.py [--out out/survey_polygon] [--station]
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from mission.scripting import FlightResult, SimulatedVehicle, fly, plan_survey

WORLD = Path(__file__).with_name("small_forest.yaml")
POLYGON_ENU_M = [(-6.5, -1.0), (-3.0, -1.0), (-3.0, 1.0), (-6.5, 1.0)]


def run(
    out_dir: str | Path,
    polygon_enu_m: Sequence[tuple[float, float]] = tuple(POLYGON_ENU_M),
    line_spacing_m: float = 4.0,
    station: bool = False,
    progress: bool = False,
) -> FlightResult:
    """Plans the survey of ``polygon_enu_m`` (world ENU metres about home) and flies it.

    Args:
        out_dir: where the report goes.
        polygon_enu_m: the area's vertices.
        line_spacing_m: distance between survey lines.
        station: fly the species detector and the embedded base station too.
        progress: a progress bar over the waypoints.
    """
    plan = plan_survey(polygon_enu_m, "enu", line_spacing_m=line_spacing_m, inset_m=0.5)
    return fly(plan, SimulatedVehicle(world=WORLD), out_dir, station=station, progress=progress)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/survey_polygon"), help="report folder")
    parser.add_argument("--station", action="store_true", help="fly the detector and the base station")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    result = run(args.out, station=args.station, progress=True)
    report = result.report
    print(
        f"{report.waypoints_reached}/{report.waypoints_total} waypoints, {report.collisions} collisions, "
        f"coverage {100 * report.coverage_fraction:.0f} %, ATE {report.ate_rmse_m:.2f} m, "
        f"landed {result.home_offset_m:.1f} m from home, {len(result.sightings)} sightings; "
        f"report: {result.report_dir / 'report.md'}"
    )
    return 0 if report.completed and report.collisions == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

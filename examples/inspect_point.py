"""Fly to one point, look at what the camera sees there, come back and land.

The vehicle flies on its estimate to the point (world ENU metres about home), keeps the camera frames it
takes within ``look_radius_m`` of it and writes the one nearest the point as ``point.png`` beside the
report, then returns home and lands.

    .venv/bin/python examples/inspect_point.py [--x -5] [--y 0] [--out out/inspect_point]
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mission.scripting import FlightResult, SimulatedVehicle, fly, plan_route

WORLD = Path(__file__).with_name("small_forest.yaml")


@dataclass
class Inspection:
    """The flight, and what the camera saw at the point.

    Attributes:
        flight: the flight's result.
        frames_near_point: frames taken with the estimate within ``look_radius_m`` of the point.
        nearest_estimate_m: horizontal distance (m) of the estimate from the point at the nearest frame.
        picture: the left image of that frame (None when no frame was near).
    """

    flight: FlightResult
    frames_near_point: int
    nearest_estimate_m: float
    picture: Path | None


def run(
    out_dir: str | Path,
    point_xy_m: tuple[float, float] = (-5.0, 0.0),
    altitude_agl_m: float = 3.0,
    look_radius_m: float = 1.0,
    progress: bool = False,
) -> Inspection:
    """Flies to ``point_xy_m`` at ``altitude_agl_m`` above the ground, looks, and comes back.

    Args:
        out_dir: where the report and ``point.png`` go.
        point_xy_m: the point, world ENU metres about home.
        altitude_agl_m: flight altitude above the ground.
        look_radius_m: frames taken this close (horizontal, on the estimate) count as seen at the point.
        progress: a progress bar over the waypoints.
    """
    point = np.asarray(point_xy_m, dtype=float)
    near = {"count": 0, "distance_m": float("inf"), "image": None}

    def look(frame, state) -> None:
        distance = float(np.hypot(*(state.position_world_m[:2] - point)))
        if distance <= look_radius_m:
            near["count"] += 1
        if distance < near["distance_m"]:
            near["distance_m"], near["image"] = distance, frame.image_left

    plan = plan_route([point], "enu", altitude_agl_m=altitude_agl_m)
    vehicle = SimulatedVehicle(world=WORLD)
    flight = fly(plan, vehicle, out_dir, station=False, progress=progress, on_frame=look)
    picture = None
    if near["count"]:
        picture = Path(out_dir) / "point.png"
        cv2.imwrite(str(picture), near["image"])
    return Inspection(flight, near["count"], near["distance_m"], picture)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--x", type=float, default=-5.0, help="east of home, m")
    parser.add_argument("--y", type=float, default=0.0, help="north of home, m")
    parser.add_argument("--out", type=Path, default=Path("out/inspect_point"), help="report folder")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    inspection = run(args.out, (args.x, args.y), progress=True)
    report = inspection.flight.report
    print(
        f"point {inspection.flight.waypoint_status[0]}: {inspection.frames_near_point} frames within reach, "
        f"nearest {inspection.nearest_estimate_m:.2f} m ({inspection.picture}); {report.collisions} "
        f"collisions, landed {inspection.flight.home_offset_m:.1f} m from home"
    )
    return 0 if report.completed and report.collisions == 0 and inspection.picture else 1


if __name__ == "__main__":
    raise SystemExit(main())

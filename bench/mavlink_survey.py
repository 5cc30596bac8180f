"""Figure: the full default-world survey (as ``sylvan fly``) flown by the mission runner THROUGH MAVLink, the
simulated vehicle served by ``sylvan sim serve --camera`` in another process (lockstep, 320 x 240).

Prints waypoints reached / total, collisions, ATE, the simulated duration, wall time and CPU time (this
process and the server's), and the server's link counters. Usage:

    .venv/bin/python bench/mavlink_survey.py [--out /tmp/mavlink_survey] [--seed N] [--camera-width 320]
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import time
from pathlib import Path

from mission.simulated.fly import flight_scenario, run
from mission.simulated.sim_process import SimProcess


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/mavlink_survey"))
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--camera-width", type=int, default=320)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    scenario = flight_scenario(seed=args.seed, camera_width_px=args.camera_width)
    server = SimProcess(scenario, args.out, frames_ahead=0)
    try:
        summary = run(
            args.out / "report",
            scenario,
            camera_width_px=None,  # the scenario's, as served
            progress=True,
            vehicle_url=server.vehicle_url,
            camera_url=server.camera_url,
        )
    finally:
        served = server.stop()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    server_cpu = children.ru_utime + children.ru_stime
    figures = {
        "waypoints": f"{summary.waypoints_reached}/{summary.waypoints_total}",
        "collisions": summary.collisions,
        "completed": summary.completed,
        "ate_rmse_m": round(summary.ate_rmse_m, 3),
        "path_ratio": None if summary.path_ratio is None else round(summary.path_ratio, 3),
        "coverage": round(summary.coverage_fraction, 3),
        "duration_s": round(summary.duration_s, 1),
        "wall_s": round(wall, 1),
        "cpu_s_companion": round(cpu, 1),
        "cpu_s_server": round(server_cpu, 1),
        "server": served,
    }
    (args.out / "figures.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures, indent=2))  # noqa: T201 - the bench's output


if __name__ == "__main__":
    main()

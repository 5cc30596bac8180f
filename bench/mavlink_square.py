"""Figure: take-off to 10 m, a 10 m square by GUIDED setpoints, RTL and land, through MAVLink on loopback.

Prints the worst height error after settling, the worst error at each corner after reaching it, the time to
land, and the GCS-failsafe latency. Usage: ``.venv/bin/python bench/mavlink_square.py [--runs 3]``.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from mission.vehicle.vehicle import Vehicle
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import SimAutopilot

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the test helpers
from tests.sim.autopilot.testing import free_port, light_scenario  # noqa: E402

SPEEDUP = 10.0


def _worst(vehicle, value, duration_s: float) -> float:
    worst, end = 0.0, time.monotonic() + duration_s
    while time.monotonic() < end:
        worst = max(worst, value(vehicle.telemetry.snapshot()))
        time.sleep(0.02)
    return worst


def one_run(scenario) -> dict:
    listen = f"tcp:127.0.0.1:{free_port()}"
    config = AutopilotConfig(gcs_failsafe_timeout_s=2.0)
    with SimAutopilot(scenario, listen, config, speedup=SPEEDUP).start() as ap, Vehicle.connect(listen) as v:
        v.action.set_mode("GUIDED")
        v.action.arm()
        v.action.takeoff(10.0)
        v.telemetry.wait_relative_altitude(10.0, 0.3, 30)
        time.sleep(0.3)
        height_error = _worst(v, lambda t: abs(t.relative_altitude_m - 10.0), 0.5)
        z = ap.logic.home_world_m[2] + 10.0
        corner_errors = []
        for east, north in [(10, 0), (10, 10), (0, 10), (0, 0)]:
            corner = np.array([east, north, z], float)
            v.offboard.set_position_enu(corner)
            v.telemetry.wait_position_enu(corner, 0.5, 30)
            time.sleep(0.2)
            corner_errors.append(
                _worst(v, lambda t, c=corner: float(np.linalg.norm(t.position_enu_m - c)), 0.3)
            )
        v.connection.set_gcs_heartbeat(False)
        stopped = time.monotonic()
        v.telemetry.wait_mode("RTL", 10)
        failsafe_s = time.monotonic() - stopped
        sim_start = ap.sim.t_s
        v.telemetry.wait_disarmed(90)
        return {
            "height_error_m": height_error,
            "corner_error_m": max(corner_errors),
            "failsafe_latency_s": failsafe_s,
            "rtl_sim_s": ap.sim.t_s - sim_start,
            "landed_from_home_m": float(
                np.linalg.norm(ap.sim.state.position_world_m[:2] - ap.logic.home_world_m[:2])
            ),
            "collisions": len(ap.sim.collisions),
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    scenario = light_scenario()
    runs = [one_run(scenario) for _ in range(args.runs)]
    for key in runs[0]:
        values = [r[key] for r in runs]
        median, worst = statistics.median(values), max(values)
        print(f"{key:22s} median {median:8.3f}   worst {worst:8.3f}   (n={args.runs})")
    print(f"speedup {SPEEDUP}x; GCS failsafe timeout 2.0 s (wall); targets: height 0.3 m, corners 0.5 m")


if __name__ == "__main__":
    main()

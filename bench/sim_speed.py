"""Simulated seconds per wall-clock second, with stereo rendering at 640x480 and at 320x240.

Flies the default world's drone forward at survey height with the full sensor set (stereo + depth +
segmentation, IMU, GPS) and reports the median over repeats, plus the share of time spent rendering.

    .venv/bin/python bench/sim_speed.py [--seconds 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import itertools
import platform
import statistics
import time

import numpy as np

from mapping.messages import VelocitySetpoint
from sim.scenario import load_scenario
from sim.simulator import Simulator


def measure(width_px: int, height_px: int, seconds: float, parallel: bool) -> tuple[float, float]:
    """Returns (simulated s per wall s, fraction of wall time in StereoCamera.render)."""
    scenario = load_scenario()
    camera = {"width_px": width_px, "height_px": height_px, "parallel_right_image": parallel}
    scenario = scenario.model_copy(update={"camera": scenario.camera.model_copy(update=camera)})
    with Simulator(scenario) as simulator:
        # Climb first (not timed), then cruise forward at 4 m/s.
        simulator.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, 2.0])))
        simulator.run(3.0)
        simulator.set_setpoint(VelocitySetpoint(np.array([4.0, 0.0, 0.0])))
        render_s = 0.0
        original_render = simulator.camera.render

        def timed_render(T_world_body):
            nonlocal render_s
            start = time.perf_counter()
            result = original_render(T_world_body)
            render_s += time.perf_counter() - start
            return result

        simulator.camera.render = timed_render
        start = time.perf_counter()
        simulator.run(seconds)
        wall_s = time.perf_counter() - start
    return seconds / wall_s, render_s / wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    for (width, height), parallel in itertools.product(((640, 480), (320, 240)), (False, True)):
        runs = [measure(width, height, args.seconds, parallel) for _ in range(args.repeats)]
        speed = statistics.median(r[0] for r in runs)
        render_share = statistics.median(r[1] for r in runs)
        mode = "right image in a 2nd process" if parallel else "serial"
        print(
            f"stereo {width}x{height}, {mode}: {speed:.2f} simulated s per wall s "
            f"(median of {args.repeats} x {args.seconds:.0f} s; "
            f"rendering {100 * render_share:.0f} % of wall time)"
        )


if __name__ == "__main__":
    main()

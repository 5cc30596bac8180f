"""Georeferencing error of the Spotter by range, from the flight's 320x240 camera and the 640x480 one.

For each range, a level camera at that distance from each of the first six specimens of each world (never
trained on: validation seeds 29, 34, 39 as test-style worlds, with every species), the shipped detector and
SGBM depth at the box (:func:`detection.training.bench.georeference_fixes`): how many were detected with
depth, the median and p90 horizontal error, the median stated 1-sigma, and the share of errors within two
sigma (is the stated uncertainty honest?). ``bench detection`` reports 10 m on the 640x480 camera (target ≤ 1
m).

Usage: ``.venv/bin/python bench/georeference_range.py [--ranges 5,10,15,20,25,30]``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from detection.runtime.detector import SpeciesDetector
from detection.training.bench import georeference_fixes
from sim.camera import StereoCameraConfig

SEEDS = [29, 34, 39]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ranges", default="5,10,15,20,25,30", help="metres, comma-separated")
    args = parser.parse_args()
    torch.set_num_threads(1)
    detector = SpeciesDetector.load()
    for width, height in ((320, 240), (640, 480)):
        camera = StereoCameraConfig(width_px=width, height_px=height)
        for range_m in (float(r) for r in args.ranges.split(",")):
            fixes = np.array(georeference_fixes(detector, SEEDS, range_m, camera)).reshape(-1, 2)
            error, sigma = fixes[:, 0], fixes[:, 1]
            print(
                f"{width}x{height} {range_m:4.0f} m: {len(fixes)}/{6 * len(SEEDS)} fixes, error median "
                f"{np.median(error):.2f} p90 {np.quantile(error, 0.9):.2f} m, stated sigma median "
                f"{np.median(sigma):.2f} m, within 2 sigma {np.mean(error <= 2 * sigma):.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()

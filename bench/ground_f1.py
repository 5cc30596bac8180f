"""Ground segmentation F1 on simulated frames against the segmentation ground truth, flat to hilly terrain.

For each terrain relief (standard deviation of the heightfield, metres) a forest world is built, frames are
rendered from random poses 2.5 m above the ground, the mapper's fast disparity is computed, and every point
with a valid disparity within 15 m is classified ground / not; F1 is pooled over the frames.

    .venv/bin/python bench/ground_f1.py [--frames 8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapping.ground import GroundConfig, GroundSegmenter  # noqa: E402
from sim.world import World  # noqa: E402
from tests.mapping._sim_frames import camera, f1_poses, ground_f1, world_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args()
    for relief_m in (0.0, 0.5, 1.0, 1.5, 2.0):
        with World.build(world_config(relief_m), 11) as world:
            cam = camera(world)
            fb = cam.rig.cam0.fx_px * cam.rig.baseline_m / 2.0
            poses = f1_poses(world, args.frames, seed=1)
            f1 = ground_f1(world, cam, poses, lambda fb=fb: GroundSegmenter(GroundConfig(), fb))
        print(f"relief {relief_m:.1f} m: ground F1 {f1:.3f} over {args.frames} frames (320x240, seed 11)")


if __name__ == "__main__":
    main()

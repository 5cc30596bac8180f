"""Ground segmentation F1 on simulated frames against the segmentation ground truth, flat to hilly terrain.

For each terrain relief (standard deviation of the heightfield, metres) a forest world is built, frames are
rendered from random poses 2.5 m above the ground, the mapper's fast disparity is computed (half the input
resolution, grey), and every point with a valid disparity within 15 m is classified ground / not by a fresh
segmenter (so every frame runs the RANSAC refit); F1 is pooled over two random pose sets. The default
world's relief is 1.5 m. ``--world-seed`` builds another forest (trees, rocks and hills) to check that a
change is not tuned to the default one.

    .venv/bin/python bench/ground_f1.py [--frames 8] [--width 320] [--world-seed 11]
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
    parser.add_argument("--width", type=int, default=320, help="input width, px (4:3)")
    parser.add_argument("--world-seed", type=int, default=11, help="seed of the world (trees, rocks, hills)")
    args = parser.parse_args()
    for relief_m in (0.0, 0.5, 1.0, 1.5, 2.0):
        with World.build(world_config(relief_m), args.world_seed) as world:
            cam = camera(world, args.width)
            fb = cam.rig.cam0.fx_px * cam.rig.baseline_m / 2.0  # the fast matcher works at half resolution

            def factory(fb=fb):
                return GroundSegmenter(GroundConfig(), fb)

            # Two pose sets (seeds 0 and 1): views differ so much that one set alone misleads.
            sets = [f1_poses(world, args.frames, seed=seed) for seed in (0, 1)]
            per_set = [ground_f1(world, cam, poses, factory) for poses in sets]
            pooled = ground_f1(world, cam, sets[0] + sets[1], factory)
        print(
            f"relief {relief_m:.1f} m: ground F1 {pooled:.3f} pooled over {2 * args.frames} frames "
            f"(pose set 0: {per_set[0]:.3f}, set 1: {per_set[1]:.3f}; "
            f"{args.width}x{args.width * 3 // 4}, world seed {args.world_seed})"
        )


if __name__ == "__main__":
    main()

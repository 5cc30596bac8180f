"""Ground segmentation F1 on simulated frames against the segmentation ground truth, flat to steep terrain.

For each terrain relief (standard deviation of the heightfield, metres) and world seed a forest world is
built, frames are rendered from random poses 2.5 m above the ground, the flying mapper's fast disparity is
computed (:func:`mapping.obstacle_map.fast_disparity`: matched about 320 px wide, grey), and every point
with a valid disparity within 15 m is classified ground / not by a fresh segmenter (so every frame runs the
RANSAC refit); F1 is pooled over two random pose sets of ``--frames`` each. OpenCV and open3d run on one
thread (:mod:`mission.simulated.determinism`), so a figure is the same run to run. The default world's relief
is 1.5 m; 3 m of relief has hillsides of 45-50°.

    .venv/bin/python bench/ground_f1.py [--world-seeds 11] [--reliefs 0,0.5,1,1.5,2] [--widths 320]

With several world seeds it prints one line per world and a summary per relief and width (worst, mean, how
many worlds below the target). ``--write`` puts the summary into BENCHMARKS.md (section "Harder forests
(issue 23)", subsection "Ground on steep terrain"). Worlds 9700-9712 were used to tune the ground stage;
report on others.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks_md import write_subsection  # noqa: E402  (the sibling module)

from mapping.cli_args import parse_seed_range  # noqa: E402
from mapping.ground import GroundConfig, GroundSegmenter  # noqa: E402
from mapping.obstacle_map import fast_disparity  # noqa: E402
from mission.simulated.determinism import deterministic_numerics  # noqa: E402
from sim.world import World  # noqa: E402
from tests.mapping._sim_frames import camera, f1_poses, ground_f1, world_config  # noqa: E402

SECTION = "## Harder forests (issue 23)"
SUBSECTION = "### Ground on steep terrain"
TUNING_SEEDS = range(9700, 9713)
# The targets: >= 0.95 up to 2 m of relief, >= 0.93 at 3 m.
TARGETS = {2.0: 0.95, 3.0: 0.93}


def world_f1(world_seed: int, relief_m: float, width_px: int, frames: int) -> tuple[float, list[float]]:
    """F1 pooled over two pose sets (seeds 0 and 1) of ``frames`` each -> (pooled, [set 0, set 1])."""
    with World.build(world_config(relief_m), world_seed) as world:
        cam = camera(world, width_px)
        disparity = fast_disparity(width_px)
        fb = cam.rig.cam0.fx_px * cam.rig.baseline_m / disparity.downscale  # matched pixels x metres

        def factory():
            return GroundSegmenter(GroundConfig(), fb)

        # Two pose sets: views differ so much that one set alone misleads.
        sets = [f1_poses(world, frames, seed=seed) for seed in (0, 1)]
        per_set = [ground_f1(world, cam, poses, factory, disparity=disparity) for poses in sets]
        return ground_f1(world, cam, sets[0] + sets[1], factory, disparity=disparity), per_set


def summary_table(results: dict, seeds: list[int], frames: int, command: str, machine: str) -> str:
    tuned = sorted(set(seeds) & set(TUNING_SEEDS))
    lines = [
        SUBSECTION,
        "",
        f"Command: `{command}` ({datetime.date.today().isoformat()}; {machine}). "
        f"Worlds {seeds[0]}-{seeds[-1]} ({len(seeds)}; {'none' if not tuned else len(tuned)} of them used "
        "for tuning), F1 pooled over "
        f"2 x {frames} random poses 2.5 m above the ground, 15 m range.",
        "",
        "| relief (m) | width (px) | worlds | worst F1 | mean F1 | worlds below the target | target |",
        "|---|---|---|---|---|---|---|",
    ]
    for (relief_m, width_px), values in sorted(results.items()):
        v = np.array(values)
        target = TARGETS.get(relief_m)
        below = "" if target is None else str(int((v < target).sum()))
        lines.append(
            f"| {relief_m:.1f} | {width_px} | {len(v)} | {v.min():.3f} | {v.mean():.3f} | {below} "
            f"| {'' if target is None else f'>= {target:.2f}'} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8, help="poses per set (two sets)")
    parser.add_argument("--widths", default="320", help="input widths, px (4:3), comma-separated")
    parser.add_argument("--world-seeds", default="11", help="world seeds (trees, rocks, hills): 'A-B' or 'N'")
    parser.add_argument("--reliefs", default="0,0.5,1,1.5,2", help="terrain reliefs, m, comma-separated")
    parser.add_argument("--machine", default="2-core AMD EPYC VM, shared with other jobs")
    parser.add_argument("--write", action="store_true", help="write the summary into BENCHMARKS.md")
    args = parser.parse_args()
    seeds = parse_seed_range(args.world_seeds)
    widths = [int(w) for w in args.widths.split(",")]
    reliefs = [float(r) for r in args.reliefs.split(",")]
    results: dict[tuple[float, int], list[float]] = {}
    with deterministic_numerics():
        for width_px in widths:
            for relief_m in reliefs:
                for seed in seeds:
                    pooled, per_set = world_f1(seed, relief_m, width_px, args.frames)
                    results.setdefault((relief_m, width_px), []).append(pooled)
                    print(
                        f"relief {relief_m:.1f} m: ground F1 {pooled:.3f} pooled over "
                        f"{2 * args.frames} frames "
                        f"(pose set 0: {per_set[0]:.3f}, set 1: {per_set[1]:.3f}; "
                        f"{width_px}x{width_px * 3 // 4}, world seed {seed})",
                        flush=True,
                    )
    text = summary_table(
        results,
        seeds,
        args.frames,
        ".venv/bin/python bench/ground_f1.py " + " ".join(sys.argv[1:]),
        args.machine,
    )
    print(text)
    if args.write:
        write_subsection(SECTION, SUBSECTION, text)


if __name__ == "__main__":
    main()

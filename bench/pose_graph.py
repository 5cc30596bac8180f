"""Pose-graph back end: published graphs, iSAM2 update time at 2,000 keyframes, robustness to wrong loops.

Prints per graph the initial and final error of batch LM, its iterations and time; the p50/p90 of an iSAM2
update that adds a loop to a 2,000-keyframe simulated survey (target <= 50 ms); and the ATE against the
clean optimum with 10 % wrong loops, per robust kernel. Needs ../shared/data/pose-graphs.

    .venv/bin/python bench/pose_graph.py [--keyframes 2000] [--skip-sphere]
"""

from __future__ import annotations

import argparse
import platform
import time

import gtsam
import numpy as np

from mapping.paths import shared_data_dir
from mapping.pose_graph import PoseGraph
from mapping.pose_graph_batch import (
    add_wrong_loops,
    aligned_position_rmse,
    anchored,
    fly_survey,
    optimize_lm,
    position_rmse,
    read_g2o,
    robustify_loops,
    simulate_survey,
)

KERNELS = [("none", 1.0), ("huber", 1.0), ("cauchy", 3.0), ("geman_mcclure", 3.0)]


def published_graphs(skip_sphere: bool) -> None:
    folder = shared_data_dir() / "pose-graphs"
    graphs = [
        ("intel.g2o", folder / "intel.g2o", False),
        ("manhattanOlson3500.g2o", folder / "manhattanOlson3500.g2o", False),
        ("parking-garage.g2o", folder / "parking-garage.g2o", True),
    ]
    if not skip_sphere:
        graphs.append(("sphere2500.txt", gtsam.findExampleDataFile("sphere2500.txt"), True))
    print(
        f"{'graph':<24}{'nodes':>7}{'factors':>9}{'initial error':>16}{'final error':>14}"
        f"{'iters':>7}{'time s':>8}"
    )
    for name, path, is_3d in graphs:
        graph, initial = read_g2o(path, is_3d)
        graph = anchored(graph, initial, is_3d)
        result = optimize_lm(graph, initial)
        print(
            f"{name:<24}{initial.size():>7}{graph.size():>9}{result.initial_error:>16.1f}"
            f"{result.final_error:>14.4f}{result.iterations:>7}{result.time_s:>8.2f}"
        )
        if name.startswith("sphere"):
            _, truth = read_g2o(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"), True)
            print(
                f"  sphere2500 position RMSE to ground truth (rigid fit): initial "
                f"{aligned_position_rmse(initial, truth):.2f} m, "
                f"optimised {aligned_position_rmse(result.values, truth):.2f} m"
            )


def isam2_update_time(keyframes: int) -> None:
    """Time each update that adds a loop; the last 20 loops are the ones at ~``keyframes`` nodes."""
    survey = simulate_survey(keyframes, seed=0)
    loops = {key_to: (key_from, key_to, T) for key_from, key_to, T in survey.loops}
    graph = PoseGraph()
    graph.add_first(0, survey.truth[0], np.eye(6) * 1e-10)
    keyframe_ms, loop_ms = [], []
    for key_from, key_to, T in survey.odometry:
        graph.add_odometry(key_from, key_to, T, survey.odometry_covariance)
        keyframe_ms.append(_timed_update(graph))
        if key_to in loops:
            graph.add_loop(*loops[key_to], survey.loop_covariance)
            loop_ms.append(_timed_update(graph))
    late = np.array(loop_ms[-20:])
    batch = graph.optimize_batch()
    print(f"\niSAM2 on a simulated survey of {keyframes} keyframes, {len(loop_ms)} loops (GemanMcClure k=3):")
    print(
        f"  update adding a loop, last 20 (at {keyframes - 200}-{keyframes} nodes): "
        f"p50 {np.percentile(late, 50):.1f} ms, p90 {np.percentile(late, 90):.1f} ms, max {late.max():.1f} ms"
    )
    print(
        f"  update adding a keyframe, last 200: p50 {np.percentile(keyframe_ms[-200:], 50):.1f} ms, "
        f"p90 {np.percentile(keyframe_ms[-200:], 90):.1f} ms"
    )
    print(f"  iSAM2 vs batch LM position RMSE: {position_rmse(graph.values, batch) * 100:.1f} cm")


def _timed_update(graph: PoseGraph) -> float:
    tic = time.perf_counter()
    graph.update()
    return (time.perf_counter() - tic) * 1e3


def robustness() -> None:
    print("\n10 % wrong loops (random pairs, random relative poses): position RMSE to the clean optimum, m")
    print(
        f"{'kernel':<20}{'M3500 (batch LM)':>18}{'survey 400 kf (iSAM2)':>24}"
        f"{'wrong refused':>15}{'true refused':>14}"
    )
    graph, initial = read_g2o(shared_data_dir() / "pose-graphs" / "manhattanOlson3500.g2o", False)
    graph = anchored(graph, initial, False)
    clean_m3500 = optimize_lm(graph, initial).values
    corrupted, _ = add_wrong_loops(graph, initial, 0.1, np.random.default_rng(0))
    survey = simulate_survey(400, seed=1, loop_every=5)
    clean_survey = PoseGraph(kernel="none")
    fly_survey(clean_survey, survey)
    for kernel, k in KERNELS:
        m3500 = optimize_lm(robustify_loops(corrupted, kernel, k), initial, max_iterations=50).values
        flown = PoseGraph(kernel=kernel, kernel_k=k)
        wrong = set(fly_survey(flown, survey, wrong_fraction=0.1, seed=2))
        refused = {(c.key_from, c.key_to) for c in flown.loop_checks() if c.refused}
        print(
            f"{kernel + f' k={k:g}':<20}{position_rmse(m3500, clean_m3500):>18.3f}"
            f"{position_rmse(flown.values, clean_survey.values):>24.3f}"
            f"{len(refused & wrong):>10}/{len(wrong):<4}{len(refused - wrong):>14}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=2000)
    parser.add_argument("--skip-sphere", action="store_true")
    args = parser.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        "gtsam LM defaults"
    )
    published_graphs(args.skip_sphere)
    isam2_update_time(args.keyframes)
    robustness()


if __name__ == "__main__":
    main()

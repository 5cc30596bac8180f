"""The mission suite: closed-loop surveys of seeded forest worlds, sparse to dense, on the estimate.

For each seed a small world (60 m terrain, no specimens, a few rocks and bushes) with a tree density from
20 to 120 per hectare (``seed % 10`` sets it) is flown with each planner over the same survey, without the
detector and the station; every flight writes its own report under ``--out``. Prints one row per flight
and, per planner: the share of missions that visited every reachable waypoint (reachable on the true map,
A*) with zero collisions, the median path ratio against A* on the true map, and collisions. Each flight's
wall and CPU seconds (this process) are printed and, with the rows, written to ``--out/suite.json``.

    .venv/bin/python bench/mission_suite.py --seeds 0-49 [--planners tangent_bug,bug2] [--out /tmp/suite]
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from mapping.cli_args import parse_seed_range
from mission.onboard.mission_config import MissionConfig
from mission.onboard.runner import RunnerConfig
from mission.simulated.fly import run
from sim.scenario import Scenario, load_scenario

SURVEY = [(-6.0, -7.0), (16.0, -7.0), (16.0, 7.0), (-6.0, 7.0)]


def density_per_ha(seed: int) -> float:
    return 20.0 + 100.0 * (seed % 10) / 9.0


def suite_world(seed: int) -> Scenario:
    scenario = load_scenario(seed=seed)
    w = scenario.world
    world = w.model_copy(
        update={
            "terrain": w.terrain.model_copy(update={"size_m": 60.0, "texture_px": 1024}),
            "survey_area": w.survey_area.model_copy(
                update={"xmin_m": -25.0, "xmax_m": 25.0, "ymin_m": -25.0, "ymax_m": 25.0}
            ),
            "specimens": w.specimens.model_copy(update={"count": 0}),
            "trees": w.trees.model_copy(
                update={"density_per_ha": density_per_ha(seed), "clear_radius_m": 4.0}
            ),
            "rocks": w.rocks.model_copy(update={"count": 6}),
            "bushes": w.bushes.model_copy(update={"count": 6}),
        }
    )
    camera = scenario.camera.model_copy(update={"width_px": 320, "height_px": 240})
    return scenario.model_copy(update={"world": world, "camera": camera})


def suite_mission() -> MissionConfig:
    return MissionConfig(area={"vertices": SURVEY}, line_spacing_m=7.0, inset_m=1.0, speed_mps=2.0)


def success(summary: dict) -> bool:
    return summary["collisions"] == 0 and summary["waypoints_reached"] >= summary["waypoints_reachable"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=parse_seed_range, default="0-49", help="A-B or a comma list")
    parser.add_argument("--planners", default="tangent_bug,bug2")
    parser.add_argument("--out", type=Path, default=Path("/tmp/sylvan_mission_suite"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seeds = args.seeds
    planners = args.planners.split(",")
    results: dict[str, list[dict]] = {p: [] for p in planners}
    print(
        f"{'seed':>4} {'trees/ha':>8} {'planner':<12} {'wp':>7} {'reach':>5} {'coll':>4} {'ratio':>6} "
        f"{'ate m':>6} {'sim s':>6} {'wall s':>6} {'cpu s':>6}"
    )
    for seed in seeds:
        for planner in planners:
            start, cpu_start = time.perf_counter(), time.process_time()
            summary = run(
                args.out / f"seed{seed:03d}_{planner}",
                suite_world(seed),
                mission=suite_mission(),
                progress=False,
                runner_config=RunnerConfig(planner_kind=planner, max_mission_s=240.0),
                station=False,  # navigation only: the suite worlds hold no specimens
            )
            data = json.loads(json.dumps(summary.__dict__, default=float))
            data["wall_s"] = time.perf_counter() - start
            data["cpu_s"] = time.process_time() - cpu_start
            data["planner"] = planner
            results[planner].append(data)
            ratio = f"{data['path_ratio']:.2f}" if data["path_ratio"] else "n/a"
            print(
                f"{seed:>4} {density_per_ha(seed):>8.0f} {planner:<12} "
                f"{data['waypoints_reached']:>3}/{data['waypoints_total']:<3} "
                f"{data['waypoints_reachable']:>5} "
                f"{data['collisions']:>4} {ratio:>6} {data['ate_rmse_m']:>6.2f} {data['duration_s']:>6.0f} "
                f"{data['wall_s']:>6.0f} {data['cpu_s']:>6.0f}",
                flush=True,
            )
            (args.out / "suite.json").write_text(json.dumps(results, indent=1))
    print()
    print(f"{'planner':<12} {'missions':>8} {'success %':>9} {'median ratio':>12} {'collisions':>10}")
    for planner, rows in results.items():
        ratios = [r["path_ratio"] for r in rows if r["path_ratio"]]
        ok = 100.0 * np.mean([success(r) for r in rows]) if rows else float("nan")
        print(
            f"{planner:<12} {len(rows):>8} {ok:>9.1f} {np.median(ratios) if ratios else float('nan'):>12.2f} "
            f"{sum(r['collisions'] for r in rows):>10}"
        )
    print(
        "success = every waypoint reachable on the true map visited and zero collisions; ratio = true path "
        "flown / A* on the true map over the same tour"
    )


if __name__ == "__main__":
    main()

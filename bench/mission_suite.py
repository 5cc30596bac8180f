"""The mission suite: closed-loop surveys of seeded forest worlds, sparse to dense, on the estimate.

The worlds, the flight and the figures are :mod:`mission.simulated.suite_world`'s (``sylvan suite run`` flies
the same worlds, in parallel and resumable); this script flies them one after another in this process.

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
from pathlib import Path

import numpy as np

from mapping.cli_args import parse_seed_range
from mission.simulated.suite_world import WorldSpec, density_per_ha, fly_world, success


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
            spec = WorldSpec(f"seed{seed:03d}_{planner}", seed, planner)
            data = fly_world(spec, args.out / spec.key)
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

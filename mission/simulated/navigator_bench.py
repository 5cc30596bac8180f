"""``sylvan bench navigators``: every navigator flown on the same seeded worlds, one table per world type.

The worlds are the suite's (:func:`mission.simulated.suite_world.suite_world`, seeds 0-999, never used for
the policies' training data, which takes seeds from 10000 on), static, or with animals walking their own
seeded paths (``moving_world``, the same trees). The mission is the same for every navigator on a world: take
off at home, fly to one goal :data:`GOAL_RANGE_M` away across the forest (:func:`bench_goal`: clear of the
trees, on the world's flattest line from home that a blind straight flight would crash on) and land there, at
:data:`mission.simulated.learning.dataset.FLIGHT_ALTITUDE_AGL_M` above the terrain (low, between the trunks)
at 2 m/s. A collision ends the flight (the simulator's crash). Each flight is
:func:`mission.simulated.suite_world.fly_world` (worker processes of
:func:`mission.simulated.suite_pool.fly_worlds`, so a world flies the same bit for bit serially and in
a pool) and its row carries :func:`mission.simulated.navigator_metrics.traverse_figures`.

Each avoid-only learned policy (:data:`mission.onboard.navigators.AVOID_ONLY_NAVIGATORS`; the DQN is
goal-directed as published) is also flown as published (``goal_term=False``: avoid only, straight on, no
bearing to the goal) for :data:`PUBLISHED_DEADLINE_S`: the papers' own task, the distance flown in the forest
before a collision (the flight also ends where it leaves the forest, or at the deadline).


Output: per-world reports under ``out/KEY/``, every row in ``out/rows.json`` (a run resumes from it: the row
of a flight already flown with the same definition, its ``spec`` with the checkpoint's hash, is kept), the
tables (:func:`tables`), and last, one line per navigator over every world flown (both world types
together): :func:`mission.simulated.navigator_metrics.contract_line`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from mapping.cli_args import ArgumentError, parse_seed_range
from mapping.errors import ConfigError
from mission.onboard.learned.checkpoints import default_policy_path
from mission.onboard.navigators import AVOID_ONLY_NAVIGATORS, LEARNED_NAVIGATORS, NAVIGATOR_NAMES
from mission.simulated.learning.dataset import FLIGHT_ALTITUDE_AGL_M
from mission.simulated.navigator_metrics import (
    NavigatorFigures,
    aggregate,
    contract_line,
    markdown_table,
    published_table,
)
from mission.simulated.suite_world import PRESENTATION_FIELDS, WorldSpec

logger = logging.getLogger(__name__)


WORLD_TYPES = ("static", "moving")
BENCH_AREA_XY_M = ((-25.0, -25.0), (25.0, -25.0), (25.0, 25.0), (-25.0, 25.0))  # the worlds' survey area
GOAL_RANGE_M = 25.0
GOAL_BEARINGS_DEG = tuple(float(b) for b in range(0, 360, 10))  # world ENU, from east, counter-clockwise
GOAL_CLEARANCE_M = 1.0  # the goal this far clear of every inflated obstacle at the flight height
FOREST_HALF_M = 29.0  # trees stand on the whole 60 m terrain
TRAVERSE_DEADLINE_S = 60.0  # the goal is 25 m out, 13 s at 2 m/s, plus the take-off, detours and the landing
PUBLISHED_DEADLINE_S = 30.0  # straight on from home leaves the forest in ~15 s
INFLATION_M = 0.6  # vehicle radius 0.25 m + the flight's safety margin 0.35 m (the A* reference's)


def parse_navigators(text: str) -> tuple[str, ...]:
    """``"tangent_bug,dronet"`` -> the names, each one of :data:`NAVIGATOR_NAMES`.

    Raises:
        ArgumentError: an unknown or repeated name, or none (the message names the known ones).
    """
    names = tuple(n.strip() for n in str(text).split(",") if n.strip())
    unknown = [n for n in names if n not in NAVIGATOR_NAMES]
    if unknown or not names or len(set(names)) != len(names):
        what = f"unknown navigator(s) {unknown}" if unknown else "give each navigator once"
        raise ArgumentError(f"--navigators {text!r}: {what}; known: {', '.join(NAVIGATOR_NAMES)}")
    return names


def parse_world_types(text: str) -> tuple[str, ...]:
    """``static``, ``moving`` or ``both`` -> the world types flown."""
    if text == "both":
        return WORLD_TYPES
    if text not in WORLD_TYPES:
        raise ArgumentError(f"--world-type {text!r}: expected static, moving or both")
    return (text,)


def bench_goal(seed: int) -> tuple[float, float]:
    """The world's goal (world ENU m): of the points :data:`GOAL_RANGE_M` out at the bearings
    :data:`GOAL_BEARINGS_DEG`, clear of the static obstacles at the flight height (by
    :data:`GOAL_CLEARANCE_M` over the inflation), the one whose straight line from home climbs and falls the
    least (the least range of terrain heights along it; the first bearing on a tie) among those a blind
    straight flight would crash on (:func:`blind_line_hits`); the flattest of all when no line has an
    obstacle on it.

    Why blocked: a line nothing stands on measures no avoidance (the straight navigator flies it). Why the
    flattest: at 1.5 m above the ground, a map navigator takes a hillside rising beside or ahead of it for an
    obstacle (the mapper keeps every point within the inflation of the vehicle's height), so the bench
    measures the avoidance of trees and animals on the world's gentlest blocked traverse, not the terrain
    following. The animals of a moving world come and go: the goal is the same for both world types.
    """
    from mission.simulated.astar import true_obstacle_view
    from mission.simulated.suite_world import suite_world
    from sim.world import World

    scenario = suite_world(seed)
    world = World.build(scenario.world, scenario.seed)
    try:
        half = GOAL_RANGE_M + 2.0
        view = true_obstacle_view(
            world.obstacles(),
            FLIGHT_ALTITUDE_AGL_M,
            INFLATION_M + GOAL_CLEARANCE_M,
            (-half, half, -half, half),
        )
        candidates = []  # (not blocked, rise, bearing index, goal): the best sorts first
        for k, bearing in enumerate(np.radians(GOAL_BEARINGS_DEG)):
            direction = np.array([np.cos(bearing), np.sin(bearing)])
            goal = GOAL_RANGE_M * direction
            if view.blocked(goal[0], goal[1]):
                continue
            along = np.linspace(0.0, GOAL_RANGE_M, 26)
            rise = float(np.ptp([world.terrain_height_m(*(t * direction)) for t in along]))
            hits = blind_line_hits(world, goal, scenario.vehicle.radius_m)
            candidates.append((hits == 0, round(rise, 9), k, goal))
    finally:
        world.close()
    if not candidates:
        raise ConfigError(f"world {seed}: no free goal {GOAL_RANGE_M} m out", origin="bench navigators")
    goal = min(candidates, key=lambda c: c[:3])[3]
    return round(float(goal[0]), 3), round(float(goal[1]), 3)


def blind_line_hits(world, goal_xy_m, vehicle_radius_m: float, step_m: float = 0.05) -> int:
    """How many static obstacles the straight line from home to ``goal_xy_m`` (world ENU m) passes within the
    vehicle's radius of, at :data:`FLIGHT_ALTITUDE_AGL_M`: a tree's trunk (``ground_radius_m``), a rock or
    bush as tall as the flight height (``radius_m``); the line's first and last metre are left out (the
    take-off and the goal's clearance)."""
    goal = np.asarray(goal_xy_m, dtype=float)
    length = float(np.linalg.norm(goal))
    t = np.arange(1.0, length - 1.0, step_m)[:, None] / length
    points = t * goal[None, :]
    hits = 0
    for o in world.obstacles():
        if o.kind == "tree":
            radius = o.ground_radius_m if o.ground_radius_m is not None else o.radius_m
        elif o.height_m >= FLIGHT_ALTITUDE_AGL_M - vehicle_radius_m:
            radius = o.radius_m
        else:
            continue
        distance = np.linalg.norm(points - np.asarray(o.position_world_m[:2])[None, :], axis=1)
        hits += bool(np.any(distance < radius + vehicle_radius_m))
    return hits


def bench_specs(
    seeds: list[int],
    navigators: tuple[str, ...],
    world_types: tuple[str, ...] = WORLD_TYPES,
    published: bool = True,
    altitude_agl_m: float = FLIGHT_ALTITUDE_AGL_M,
    published_seeds: list[int] | None = None,
) -> list[WorldSpec]:
    """The flights of a bench run: per world type and seed, each navigator to the world's goal and, with
    ``published``, each avoid-only learned one as published (on ``published_seeds`` only, when given). The
    bench's flights draw no report figures."""
    specs = []
    for seed in seeds:
        route = (bench_goal(seed),)
        for world_type in world_types:
            common = dict(
                world_type=world_type,
                route_xy_m=route,
                altitude_agl_m=altitude_agl_m,
                survey_xy_m=BENCH_AREA_XY_M,
                forest_half_m=FOREST_HALF_M,
                end="land",
                figures=False,
            )
            for name in navigators:
                key = f"{world_type}_seed{seed:03d}_{name}"
                specs.append(WorldSpec(key, seed, name, max_mission_s=TRAVERSE_DEADLINE_S, **common))
            for name in navigators:
                if published and name in AVOID_ONLY_NAVIGATORS and seed in (published_seeds or seeds):
                    key = f"{world_type}_seed{seed:03d}_{name}_published"
                    specs.append(
                        WorldSpec(
                            key, seed, name, max_mission_s=PUBLISHED_DEADLINE_S, goal_term=False, **common
                        )
                    )
    return specs


def _load_rows(path: Path) -> dict[str, dict]:
    if not path.exists():
        return {}
    try:
        return {row["key"]: row for row in json.loads(path.read_text())}
    except (ValueError, KeyError, TypeError) as error:
        raise ConfigError(f"{path}: not a bench's rows ({error})", origin="bench navigators") from None


def run_bench(
    seeds: list[int],
    navigators: tuple[str, ...],
    world_types: tuple[str, ...],
    out: str | Path,
    workers: int = 1,
    progress: bool = True,
    published: bool = True,
    altitude_agl_m: float = FLIGHT_ALTITUDE_AGL_M,
    published_seeds: list[int] | None = None,
) -> list[dict]:
    """Flies the bench (resuming from ``out/rows.json``) and returns the rows of its flights.

    Raises:
        ConfigError: an unknown navigator or world type, no seed, or ``workers`` < 1 (before any world flies).
    """
    from mission.simulated.suite_pool import fly_worlds

    parse_navigators(",".join(navigators))
    for world_type in world_types:
        parse_world_types(world_type)
    if not seeds or workers < 1:
        raise ConfigError(f"need seeds and workers >= 1 (got {len(seeds)} seeds, {workers} workers)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "rows.json"
    specs = bench_specs(seeds, navigators, world_types, published, altitude_agl_m, published_seeds)
    done = {k: r for k, r in _load_rows(rows_path).items() if not r.get("failed")}
    # A row is kept only for the very flight asked now (same world, navigator, goal, height, deadline).
    rows = {s.key: done[s.key] for s in specs if same_flight(done.get(s.key, {}).get("spec"), spec_json(s))}
    todo = [s for s in specs if s.key not in rows]
    logger.info("%d flights (%d flown before), %d workers", len(specs), len(rows), workers)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), initial=len(rows), desc="flights", unit="flight")
    try:
        for spec, row in fly_worlds(todo, out, workers) if todo else ():
            if row.get("failed"):  # a failed row names the world only: count it in its world type's table
                row = {**row, "world_type": spec.world_type, "goal_term": spec.goal_term}
            row = {**row, "spec": spec_json(spec)}
            rows[spec.key] = row
            everything = [*_load_rows(rows_path).values(), *rows.values()]
            merged = {r["key"]: r for r in everything}
            # Written beside, then renamed: a bench killed mid-write keeps every row flown before.
            partial = rows_path.with_suffix(".json.partial")
            partial.write_text(json.dumps(list(merged.values()), indent=1, default=float))
            os.replace(partial, rows_path)
            if bar is not None:
                bar.set_postfix_str(f"{spec.key} {_outcome(row)}", refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return [rows[s.key] for s in specs]


def spec_json(spec: WorldSpec) -> dict:
    """The flight's definition as its row keeps it (JSON: tuples become lists), with the SHA-256 of the
    shipped checkpoint a learned navigator flies (None when there is none yet)."""
    definition = json.loads(json.dumps(dataclasses.asdict(spec)))
    if spec.planner in LEARNED_NAVIGATORS:
        path = default_policy_path(spec.planner)
        definition["weights_sha256"] = (
            hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None
        )
    return definition


def same_flight(stored: dict | None, wanted: dict) -> bool:
    """Whether a stored row's ``spec`` defines the flight ``wanted``: every field equal, a field missing on
    one side standing for its default (so a field added to :class:`WorldSpec` later, at its default, keeps
    the rows flown before it); the fields that change only the report (``PRESENTATION_FIELDS``) aside."""
    if stored is None:
        return False
    defaults = {
        f.name: json.loads(json.dumps(f.default, default=str))
        for f in dataclasses.fields(WorldSpec)
        if f.default is not dataclasses.MISSING
    }
    fields = {*stored, *wanted} - set(PRESENTATION_FIELDS)
    return all(stored.get(k, defaults.get(k)) == wanted.get(k, defaults.get(k)) for k in fields)


def _outcome(row: dict) -> str:
    if row.get("failed"):
        return "failed"
    return "goal" if row.get("goal_reached") and not row["collisions"] else row.get("ended", "?")


def navigator_figures(rows: list[dict], navigators, world_type: str | None, goal_term: bool = True):
    """Per navigator, its figures over the rows of ``world_type`` (None: every type) with that goal term."""
    chosen = [
        r
        for r in rows
        if r.get("goal_term", True) == goal_term and (world_type is None or r.get("world_type") == world_type)
    ]
    field = "distance_m" if goal_term else "forest_distance_m"
    return [
        aggregate(name, chosen, field) for name in navigators if any(r["planner"] == name for r in chosen)
    ]


def tables(rows: list[dict], navigators: tuple[str, ...]) -> str:
    """The Markdown tables: per world type the goal-directed table, then the as-published one."""
    parts = []
    for world_type in WORLD_TYPES:
        typed = [r for r in rows if r.get("world_type") == world_type]
        if not typed:
            continue
        seeds = sorted({r["seed"] for r in typed})
        parts.append(f"{world_type.capitalize()} worlds, seeds {_seed_text(seeds)}, goal-directed:\n")
        parts.append("\n".join(markdown_table(navigator_figures(rows, navigators, world_type))) + "\n")
        learned = navigator_figures(rows, navigators, world_type, goal_term=False)
        if learned:
            parts.append(f"{world_type.capitalize()} worlds, as published (no goal term):\n")
            published = [r for r in typed if not r.get("goal_term", True)]
            parts.append("\n".join(published_table(learned, published)) + "\n")
    return "\n".join(parts)


def _seed_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(str(s) for s in seeds)


def contract_lines(rows: list[dict], navigators: tuple[str, ...]) -> list[str]:
    """One line per navigator over every goal-directed world flown (both world types together)."""
    figures: list[NavigatorFigures] = navigator_figures(rows, navigators, None)
    return [contract_line(f) for f in figures]


def add_navigators_subcommand(bench_subparsers) -> argparse.ArgumentParser:
    """Registers ``navigators`` under ``sylvan bench``'s sub-commands."""
    parser = bench_subparsers.add_parser(
        "navigators", help="every navigator on the same seeded worlds (static and moving), one table each"
    )
    parser.add_argument(
        "--seeds", type=parse_seed_range, required=True, help="suite world seeds, A-B or A,B,C"
    )
    parser.add_argument(
        "--navigators",
        type=parse_navigators,
        default=NAVIGATOR_NAMES,
        help=f"comma list (default all: {','.join(NAVIGATOR_NAMES)})",
    )
    parser.add_argument(
        "--world-type", type=parse_world_types, default=WORLD_TYPES, help="static|moving|both"
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (one world each at a time)")
    parser.add_argument(
        "--out", type=Path, default=Path("out/bench_navigators"), help="reports and rows.json"
    )
    parser.add_argument("--no-published", action="store_true", help="skip the as-published flights")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_main)
    return parser


def _main(args: argparse.Namespace) -> int:
    try:
        rows = run_bench(
            args.seeds,
            args.navigators,
            args.world_type,
            args.out,
            args.workers,
            progress=not args.no_progress,
            published=not args.no_published,
        )
    except ConfigError as error:
        logger.error("%s", error)
        return 2
    failed = [r["key"] for r in rows if r.get("failed")]
    if failed:
        logger.warning("%d flights failed to fly: %s", len(failed), ", ".join(failed))
    print(tables(rows, args.navigators))
    for line in contract_lines(rows, args.navigators):
        print(line)
    return 0 if not failed else 1

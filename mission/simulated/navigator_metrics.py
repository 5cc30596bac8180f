"""The navigator bench's figures: one point-to-goal flight's, and a navigator's over many worlds.

:func:`traverse_figures` reads one flight (:class:`mission.simulated.fly.Flight`, flown with a route of
goals) against the simulator's truth: the goals reached, the time from take-off to the last goal, the true
horizontal distance flown, the distance flown inside the forest before the first collision (the papers'
metric when a policy flies without goals), how the flight ended, and the decision cost per control cycle.

:func:`aggregate` turns the rows of one navigator into its line of the table (and the contract line of
``sylvan bench navigators``, :func:`contract_line`):

* ``goal_rate``: share of the worlds flown where every goal was reached;
* ``collisions``: their sum (a collision ends a flight: the simulator's crash, so at most one per world);
* ``collisions_per_km``: collisions over the true distance flown, all worlds together;
* ``mdbc_m``: mean distance between collisions, the distance flown over the collisions (``inf`` with none;
  Kouris & Bouganis' and DroNet's metric);
* ``path_ratio``: median over the worlds flown to the end without a collision of path length / A* on the
  true map over the same tour (home, the goals reached, home);
* ``ms_per_decision``: median over worlds of each flight's median decision time (the navigator's step,
  plus the median of its ``observe``, the policy's inference, for a navigator without a map);
  ``cycle_ms``: the same for the whole control cycle (the map update included);
* ``time_to_goal_s``: median over the worlds where every goal was reached.

Worlds that failed to fly (a row with ``failed``) are counted apart and left out of every figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission.simulated.astar import path_length_m


def _first_index(values: list[str], wanted: str, start: int = 0) -> int | None:
    return next((k for k in range(start, len(values)) if values[k] == wanted), None)


def traverse_figures(flight, forest_half_m: float) -> dict:
    """One point-to-goal flight's figures (JSON-ready).

    Args:
        flight: the :class:`mission.simulated.fly.Flight` (its log carries the truth).
        forest_half_m: the trees stand within this half-width of the origin (world ENU, m): the distance
            flown counts for ``forest_distance_m`` only until the vehicle first leaves that square (the
            vehicle does not move on the ground before take-off, nor after a crash, so the whole true track
            is counted).

    Returns:
        ``goals``, ``goals_reached``, ``goal_reached`` (every goal reached), ``time_to_goal_s`` (take-off to
        the last goal, None when not reached), ``distance_m`` (true horizontal path while airborne, as the
        report's ``path_length_m``), ``forest_distance_m`` (the true horizontal track up to the first exit
        from the forest; a collision ends the flight), ``ended`` ("collision", "forest edge", "done" or
        "deadline"), ``collision_kind`` (None without one), ``decision_ms_median`` and ``cycle_ms_median``.
    """
    summary, log = flight.summary, flight.log
    status = list(flight.waypoint_status)
    reached = sum(s == "reached" for s in status)
    goal_reached = bool(status) and reached == len(status)
    # phases[k] and ground_estimate[k] are appended in the same control cycle.
    times_s = [t for t, _ in log.ground_estimate]
    time_to_goal = None
    takeoff = _first_index(log.phases, "takeoff")
    if goal_reached and takeoff is not None:
        # The last goal is reached where the flight turns home ("return") or lands there ("land").
        ends = [
            k for k in (_first_index(log.phases, p, takeoff) for p in ("return", "land")) if k is not None
        ]
        last_goal = min(ends, default=None)
        if last_goal is not None:
            time_to_goal = float(times_s[last_goal] - times_s[takeoff])
    truth = np.array([s.position_world_m for s in log.truth]).reshape(-1, 3)
    forest_distance, left_forest = 0.0, False
    if len(truth) > 1:
        inside = np.all(np.abs(truth[:, :2]) <= forest_half_m, axis=1)
        exit_index = int(np.argmin(inside)) if not inside.all() else len(truth)
        left_forest = exit_index < len(truth)
        forest_distance = path_length_m(truth[:exit_index, :2])
    if summary.collisions and not (
        left_forest and _collided_outside(summary.collision_details, forest_half_m)
    ):
        ended = "collision"
    elif left_forest:
        ended = "forest edge"
    elif summary.completed:
        ended = "done"
    else:
        ended = "deadline"
    # A map-less navigator decides in observe (the runner's decision_ms, CPU) and steps after (planner_ms).
    observe_ms = list(getattr(log, "decision_ms", None) or [])
    decision_ms = None
    if log.planner_ms:
        decision_ms = float(np.median(log.planner_ms)) + (float(np.median(observe_ms)) if observe_ms else 0.0)
    return {
        "goals": len(status),
        "goals_reached": reached,
        "goal_reached": goal_reached,
        "time_to_goal_s": time_to_goal,
        "distance_m": float(summary.path_length_m),
        "forest_distance_m": forest_distance,
        "ended": ended,
        "collision_kind": summary.collision_details[0]["kind"] if summary.collision_details else None,
        "decision_ms_median": decision_ms,
        "cycle_ms_median": float(summary.cycle_ms_median),
    }


def _collided_outside(details: list[dict], forest_half_m: float) -> bool:
    """The first collision happened outside the forest square."""
    x, y = details[0]["position_world_m"][:2]
    return max(abs(x), abs(y)) > forest_half_m


@dataclass(frozen=True)
class NavigatorFigures:
    """One navigator's figures over the worlds of one bench run (see the module docstring)."""

    navigator: str
    worlds: int
    failed: int
    goal_rate: float
    collisions: int
    distance_km: float
    collisions_per_km: float
    mdbc_m: float
    path_ratio: float
    ms_per_decision: float
    cycle_ms: float
    time_to_goal_s: float


def _median(values) -> float:
    values = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.median(values)) if values else math.nan


def per_km(collisions: int, distance_m: float) -> float:
    """Collisions per km flown (nan when nothing was flown)."""
    return 1000.0 * collisions / distance_m if distance_m > 0 else math.nan


def mean_distance_between_collisions(collisions: int, distance_m: float) -> float:
    """Distance flown over the collisions, m (``inf`` with none)."""
    return distance_m / collisions if collisions else math.inf


def aggregate(navigator: str, rows: list[dict], distance_field: str = "distance_m") -> NavigatorFigures:
    """The figures of ``navigator`` over its rows (rows of other navigators are ignored).

    Args:
        navigator: the navigator's name (rows carry it as ``planner``).
        rows: rows of :func:`mission.simulated.suite_world.fly_world` for bench worlds.
        distance_field: the distance a collision is counted against: ``distance_m`` (the whole flight) or
            ``forest_distance_m`` (inside the forest, before the first collision: flights without goals).
    """
    mine = [r for r in rows if r.get("planner") == navigator]
    flown = [r for r in mine if not r.get("failed")]
    collisions = sum(int(r["collisions"]) for r in flown)
    if distance_field == "forest_distance_m":
        collisions = sum(r["ended"] == "collision" for r in flown)
    distance = float(sum(r[distance_field] for r in flown))
    clean = [r for r in flown if r["goal_reached"] and r["collisions"] == 0 and r["completed"]]
    return NavigatorFigures(
        navigator=navigator,
        worlds=len(flown),
        failed=len(mine) - len(flown),
        goal_rate=sum(bool(r["goal_reached"]) for r in flown) / len(flown) if flown else math.nan,
        collisions=collisions,
        distance_km=distance / 1000.0,
        collisions_per_km=per_km(collisions, distance),
        mdbc_m=mean_distance_between_collisions(collisions, distance),
        path_ratio=_median(r["path_ratio"] for r in clean),
        ms_per_decision=_median(r["decision_ms_median"] for r in flown),
        cycle_ms=_median(r["cycle_ms_median"] for r in flown),
        time_to_goal_s=_median(r["time_to_goal_s"] for r in flown if r["goal_reached"]),
    )


def _f(value: float, digits: int) -> str:
    """A float for the contract line: fixed digits, ``inf`` and ``nan`` spelled so ``float()`` reads them."""
    if math.isinf(value):
        return "inf"
    if math.isnan(value):
        return "nan"
    return f"{value:.{digits}f}"


def contract_line(f: NavigatorFigures) -> str:
    """The line ``sylvan bench navigators`` prints last for one navigator (a stable format)."""
    return (
        f"navigator={f.navigator} worlds={f.worlds} goal_rate={_f(f.goal_rate, 3)} collisions={f.collisions}"
        f" collisions_per_km={_f(f.collisions_per_km, 3)} mdbc_m={_f(f.mdbc_m, 1)}"
        f" path_ratio={_f(f.path_ratio, 3)} ms_per_decision={_f(f.ms_per_decision, 3)}"
    )


def markdown_table(figures: list[NavigatorFigures]) -> list[str]:
    """The goal-directed table, one row per navigator (Markdown lines)."""
    lines = [
        "| navigator | worlds | goal rate | collisions | km flown | collisions / km | mean distance between"
        " collisions (m) | time to goal (s, median) | path / A* (median) | ms per decision (median) | ms per"
        " cycle (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in figures:
        failed = f" (+{f.failed} failed to fly)" if f.failed else ""
        lines.append(
            f"| {f.navigator} | {f.worlds}{failed} | {_f(f.goal_rate, 2)} | {f.collisions} |"
            f" {_f(f.distance_km, 3)} | {_f(f.collisions_per_km, 2)} | {_f(f.mdbc_m, 1)} |"
            f" {_f(f.time_to_goal_s, 1)} | {_f(f.path_ratio, 3)} | {_f(f.ms_per_decision, 2)} |"
            f" {_f(f.cycle_ms, 1)} |"
        )
    return lines


def published_table(figures: list[NavigatorFigures], rows: list[dict]) -> list[str]:
    """The as-published table (no goal term): distance flown in the forest before a collision.

    Args:
        figures: per policy, :func:`aggregate` of its as-published rows on ``forest_distance_m``.
        rows: the as-published rows (``goal_term`` False) of the same worlds.
    """
    lines = [
        "| policy (as published) | worlds | collisions | km flown in the forest | mean distance between"
        " collisions (m) | distance before the end (m, median) | ended: collision / forest edge / deadline |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in figures:
        mine = [
            r for r in rows if r.get("planner") == f.navigator and not r.get("failed") and not r["goal_term"]
        ]
        ends = [sum(r["ended"] == e for r in mine) for e in ("collision", "forest edge", "deadline")]
        lines.append(
            f"| {f.navigator} | {f.worlds} | {f.collisions} | {_f(f.distance_km, 3)} | {_f(f.mdbc_m, 1)} |"
            f" {_f(_median(r['forest_distance_m'] for r in mine), 1)} | {ends[0]} / {ends[1]} / {ends[2]} |"
        )
    return lines

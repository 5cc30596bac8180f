"""The navigator bench: its figures on hand-made rows, its command's contract line, bad input refused before
any world flies, and real flights where the blind straight line hits a tree that tangent bug goes round."""

from __future__ import annotations

import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from mapping.errors import ConfigError
from mapping.messages import NavState
from mission.cli import main
from mission.onboard.runner import FlightLog
from mission.simulated.learning.dataset import FLIGHT_ALTITUDE_AGL_M
from mission.simulated.navigator_bench import (
    BENCH_AREA_XY_M,
    NAVIGATOR_NAMES,
    bench_goal,
    bench_specs,
    blind_line_hits,
    contract_lines,
    parse_navigators,
    run_bench,
    same_flight,
    spec_json,
    tables,
)
from mission.simulated.navigator_metrics import aggregate, contract_line, traverse_figures
from mission.simulated.report import FlightSummary
from mission.simulated.suite_world import WorldSpec, fly_world, suite_world
from sim.world import World

CONTRACT = re.compile(
    r"^navigator=(?P<navigator>[a-z0-9_]+) worlds=(?P<worlds>\d+) goal_rate=(?P<goal_rate>\S+)"
    r" collisions=(?P<collisions>\d+) collisions_per_km=(?P<per_km>\S+) mdbc_m=(?P<mdbc>\S+)"
    r" path_ratio=(?P<path_ratio>\S+) ms_per_decision=(?P<ms>\S+)$"
)


def row(navigator, seed, *, collisions=0, distance_m=50.0, reached=True, ratio=1.1, ms=0.5, world="static"):
    """A bench row as fly_world returns it, with the fields the figures read."""
    return {
        "key": f"{world}_seed{seed:03d}_{navigator}",
        "seed": seed,
        "planner": navigator,
        "world_type": world,
        "goal_term": True,
        "collisions": collisions,
        "distance_m": distance_m,
        "forest_distance_m": distance_m,
        "goal_reached": reached,
        "completed": collisions == 0,
        "path_ratio": ratio,
        "decision_ms_median": ms,
        "cycle_ms_median": 10 * ms,
        "time_to_goal_s": 14.0 + seed if reached else None,
        "ended": "collision" if collisions else "done",
        "success": reached and not collisions,
    }


def test_no_collision_gives_infinite_mean_distance_between_collisions():
    rows = [row("tangent_bug", s, distance_m=40.0 + s) for s in range(3)]
    f = aggregate("tangent_bug", rows)
    assert f.worlds == 3 and f.collisions == 0 and f.goal_rate == 1.0
    assert math.isinf(f.mdbc_m) and f.collisions_per_km == 0.0
    assert f.distance_km == pytest.approx(0.123)
    assert f.time_to_goal_s == 15.0  # median of 14, 15, 16


def test_collisions_per_km_goal_rate_and_the_clean_worlds_path_ratio():
    rows = [
        row(
            "straight", 0, collisions=1, distance_m=30.0, reached=False, ratio=0.4
        ),  # crashed: ratio not kept
        row("straight", 1, distance_m=50.0, ratio=1.0),
        row("straight", 2, collisions=1, distance_m=20.0, reached=True, ratio=0.7),  # crashed on the way home
        row("straight", 3, distance_m=100.0, ratio=1.2),
        row("tangent_bug", 0, distance_m=999.0),  # another navigator's row
        {
            "key": "static_seed004_straight",
            "seed": 4,
            "planner": "straight",
            "failed": "boom",
            "success": False,
        },
    ]
    f = aggregate("straight", rows)
    assert f.worlds == 4 and f.failed == 1
    assert f.goal_rate == 0.75
    assert f.collisions == 2
    assert f.distance_km == pytest.approx(0.2)
    assert f.collisions_per_km == pytest.approx(10.0)  # 2 collisions in 200 m
    assert f.mdbc_m == pytest.approx(100.0)
    assert f.path_ratio == pytest.approx(1.1)  # median of the two clean worlds, 1.0 and 1.2
    assert f.time_to_goal_s == pytest.approx(16.0)  # worlds 1, 2, 3 reached the goal: 15, 16, 17 s


def test_the_contract_line_parses_back_to_the_figures():
    rows = [
        row("dronet", 0, collisions=1, distance_m=250.0, reached=False),
        row("dronet", 1, distance_m=250.0),
    ]
    line = contract_line(aggregate("dronet", rows))
    match = CONTRACT.match(line)
    assert match, line
    assert match["navigator"] == "dronet" and int(match["worlds"]) == 2 and int(match["collisions"]) == 1
    assert float(match["goal_rate"]) == 0.5
    assert float(match["per_km"]) == pytest.approx(2.0)
    assert float(match["mdbc"]) == pytest.approx(500.0)
    assert float(match["path_ratio"]) == pytest.approx(1.1)
    assert float(match["ms"]) == pytest.approx(0.5)
    line = contract_line(aggregate("dronet", rows[1:]))
    assert CONTRACT.match(line)["mdbc"] == "inf"


def test_the_command_prints_one_contract_line_per_navigator_last(tmp_path, capsys):
    """Rows already in ``rows.json`` are kept (the run resumes), so the command flies nothing here."""
    specs = {s.key: s for s in bench_specs([0, 1], ("tangent_bug", "bug2"))}
    rows = [row(n, s, world=w) for w in ("static", "moving") for s in (0, 1) for n in ("tangent_bug", "bug2")]
    for r in rows:
        r["spec"] = spec_json(specs[r["key"]])
    rows[0]["collisions"], rows[0]["goal_reached"], rows[0]["completed"] = 1, False, False
    (tmp_path / "rows.json").write_text(json.dumps(rows))
    argv = [
        "bench",
        "navigators",
        "--seeds",
        "0-1",
        "--navigators",
        "tangent_bug,bug2",
        "--out",
        str(tmp_path),
    ]
    assert main([*argv, "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-2:]
    matches = [CONTRACT.match(line) for line in last]
    assert all(matches), last
    assert [m["navigator"] for m in matches] == ["tangent_bug", "bug2"]
    assert [int(m["worlds"]) for m in matches] == [4, 4]  # both world types together
    assert [int(m["collisions"]) for m in matches] == [1, 0]
    assert float(matches[0]["goal_rate"]) == 0.75
    assert contract_lines(rows, ("tangent_bug", "bug2")) == last


def test_an_unknown_navigator_is_refused_naming_the_known_ones_before_any_world_flies(tmp_path, capsys):
    with pytest.raises(ConfigError, match="known: tangent_bug, bug2, straight"):
        parse_navigators("tangent_bug,teleport")
    with pytest.raises(ConfigError, match="unknown navigator"):
        run_bench([0], ("teleport",), ("static",), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "navigators", "--seeds", "0", "--navigators", "teleport", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert "teleport" in error and all(name in error for name in NAVIGATOR_NAMES)
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "navigators", "--seeds", "5-2", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "A <= B" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_bench_specs_give_every_navigator_the_same_goal_and_the_learned_ones_a_published_flight():
    specs = bench_specs([3], ("tangent_bug", "dronet"), ("static", "moving"))
    assert [s.key for s in specs] == [
        "static_seed003_tangent_bug",
        "static_seed003_dronet",
        "static_seed003_dronet_published",
        "moving_seed003_tangent_bug",
        "moving_seed003_dronet",
        "moving_seed003_dronet_published",
    ]
    assert len({s.route_xy_m for s in specs}) == 1 and specs[0].route_xy_m == (bench_goal(3),)
    assert [s.goal_term for s in specs] == [True, True, False] * 2
    goal = specs[0].route_xy_m[0]
    assert math.hypot(*goal) == pytest.approx(25.0, abs=0.01)
    assert {s.end for s in specs} == {"land"}  # one way: land at the goal
    scenario = suite_world(3)
    with World.build(scenario.world, scenario.seed) as world:
        assert blind_line_hits(world, goal, scenario.vehicle.radius_m) >= 1  # a blind flight would crash


def test_a_blind_line_hits_a_trunk_within_the_vehicle_radius_and_flies_over_low_rocks():
    def thing(kind, x, y, radius, height, ground=None):
        return SimpleNamespace(
            kind=kind,
            position_world_m=np.array([x, y, 0.0]),
            radius_m=radius,
            height_m=height,
            ground_radius_m=ground,
        )

    things = [
        thing("tree", 0.2, 0.0, radius=2.0, height=12.0, ground=0.1),  # within the take-off metre
        thing("tree", 5.0, 0.4, radius=2.0, height=12.0, ground=0.2),  # trunk 0.2 m + 0.25 m > 0.4 m off
        thing("tree", 8.0, 0.5, radius=2.0, height=12.0, ground=0.2),  # only its canopy overhead
        thing("rock", 15.0, 0.0, radius=0.5, height=0.4),  # flown over at 1.5 m
        thing("bush", 18.0, 0.3, radius=0.5, height=1.6),  # as tall as the flight height
    ]
    world = SimpleNamespace(obstacles=lambda: things)
    assert blind_line_hits(world, (25.0, 0.0), 0.25) == 2
    assert blind_line_hits(world, (25.0, 0.0), 0.35) == 3  # a wider vehicle touches the second trunk too
    assert blind_line_hits(world, (-25.0, 0.0), 0.25) == 0


# Seed 56: a trunk 6.4 m out at (-3.08, 5.61) on the straight line from home to this goal, on level ground.
TRUNK_XY_M = (-3.08, 5.61)
GOAL_BEHIND_TRUNK_XY_M = (-5.01, 9.11)


@pytest.mark.slow
def test_the_straight_line_hits_the_tree_tangent_bug_goes_round(tmp_path):
    """Real closed-loop flights at the bench's height: the blind straight line crashes into the trunk on its
    line; tangent bug, on the map it builds, reaches the goal behind it and comes home without a touch."""
    rows = {}
    for name in ("straight", "tangent_bug"):
        spec = WorldSpec(
            f"static_seed056_{name}",
            56,
            name,
            max_mission_s=40.0,
            route_xy_m=(GOAL_BEHIND_TRUNK_XY_M,),
            altitude_agl_m=FLIGHT_ALTITUDE_AGL_M,
            survey_xy_m=BENCH_AREA_XY_M,
        )
        rows[name] = fly_world(spec, tmp_path / name)
    straight, bug = rows["straight"], rows["tangent_bug"]
    assert straight["collisions"] == 1 and straight["collision_kind"] == "tree"
    assert straight["ended"] == "collision" and not straight["goal_reached"]
    hit_xy = straight["collision_details"][0]["position_world_m"][:2]
    assert math.dist(hit_xy, TRUNK_XY_M) < 1.0  # at the trunk on the line, not elsewhere
    assert bug["collisions"] == 0 and bug["goal_reached"] and bug["completed"]
    assert bug["time_to_goal_s"] > math.dist((0, 0), GOAL_BEHIND_TRUNK_XY_M) / 2.0  # 2 m/s at most
    assert 1.0 <= bug["path_ratio"] < 1.5
    figures = {n: aggregate(n, [r]) for n, r in rows.items()}
    assert math.isinf(figures["tangent_bug"].mdbc_m)
    assert figures["straight"].mdbc_m == pytest.approx(straight["distance_m"])


def flight_along(xs_m, phases, status, collisions=()):
    """A flight along the x axis at 10 Hz: the truth at each x, the runner's phases, the goals' status."""
    log = FlightLog()
    for k, (x, phase) in enumerate(zip(xs_m, phases, strict=True)):
        pose = np.eye(4)
        pose[:3, 3] = (x, 0.0, 1.5)
        log.truth.append(NavState(k * 100_000_000, pose, np.zeros(3)))
        log.ground_estimate.append((0.1 * k, 0.0))
        log.phases.append(phase)
        log.planner_ms.append(0.5 + 0.1 * (k % 3))
    xs = np.asarray(xs_m, dtype=float)
    summary = FlightSummary(
        collisions=len(collisions),
        waypoints_total=len(status),
        waypoints_reached=status.count("reached"),
        path_length_m=float(np.sum(np.abs(np.diff(xs)))),
        astar_length_m=0.0,
        ate_rmse_m=0.0,
        duration_s=0.1 * len(xs),
        completed=phases[-1] == "done",
        collision_details=[{"kind": "tree", "position_world_m": list(c)} for c in collisions],
    )
    return SimpleNamespace(summary=summary, log=log, waypoint_status=status)


def test_traverse_figures_read_the_time_to_goal_and_stop_the_forest_distance_at_the_edge():
    # 1 s on the ground, take-off at t = 1 s, the goal reached at t = 3 s (the return begins), home, done.
    phases = ["idle"] * 10 + ["takeoff"] * 5 + ["transit"] * 15 + ["return"] * 10 + ["done"]
    xs = [0.0] * 15 + [2.0 * k for k in range(1, 16)] + [30.0 - 3.0 * k for k in range(1, 11)] + [0.0]
    f = traverse_figures(flight_along(xs, phases, ["reached"]), forest_half_m=100.0)
    assert f["goal_reached"] and f["time_to_goal_s"] == pytest.approx(2.0)
    assert f["ended"] == "done" and f["forest_distance_m"] == pytest.approx(60.0)
    assert f["decision_ms_median"] == pytest.approx(0.6)
    # The same track where the trees end at 19 m: the distance counts to the last point inside.
    f = traverse_figures(flight_along(xs, phases, ["reached"]), forest_half_m=19.0)
    assert f["ended"] == "forest edge" and f["forest_distance_m"] == pytest.approx(18.0)
    # Landing at the goal (no return): the goal is reached where the landing begins.
    landing = ["idle"] * 10 + ["takeoff"] * 5 + ["transit"] * 15 + ["land"] * 5 + ["done"]
    f = traverse_figures(flight_along(xs[:41][: len(landing)], landing, ["reached"]), forest_half_m=100.0)
    assert f["goal_reached"] and f["time_to_goal_s"] == pytest.approx(2.0) and f["ended"] == "done"
    # A crash into a tree at 10 m before the goal: no time to goal, the flight ended by the collision.
    crash = flight_along(xs[:20], phases[:20], ["pending"], collisions=[(10.0, 0.0, 1.5)])
    f = traverse_figures(crash, forest_half_m=100.0)
    assert not f["goal_reached"] and f["time_to_goal_s"] is None
    assert f["ended"] == "collision" and f["collision_kind"] == "tree"
    assert f["forest_distance_m"] == pytest.approx(10.0)


def test_a_stored_flight_is_the_same_flight_when_only_a_field_at_its_default_is_missing():
    spec = bench_specs([3], ("tangent_bug",), ("static",))[0]
    wanted = spec_json(spec)
    older = {k: v for k, v in wanted.items() if k != "goal_term"}  # flown before the field existed
    assert same_flight(older, wanted) and same_flight(wanted, wanted)
    assert not same_flight({**wanted, "max_mission_s": wanted["max_mission_s"] + 30.0}, wanted)
    assert not same_flight({**older, "goal_term": False}, wanted)
    assert not same_flight(None, wanted)


def test_the_as_published_table_counts_the_as_published_flights_only():
    goal_directed = [row("dronet", s, collisions=1, reached=False) for s in (0, 1)]
    published = [
        {**row("dronet", s, distance_m=d), "key": f"static_seed{s:03d}_dronet_published", "goal_term": False}
        for s, d in ((0, 30.0), (1, 50.0))
    ]
    published[0].update(collisions=1, ended="collision")
    published[1].update(ended="forest edge")
    text = tables(goal_directed + published, ("dronet",))
    line = next(x for x in text.splitlines() if x.startswith("| dronet | 2 | 1 |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[3:] == ["0.080", "80.0", "40.0", "1 / 1 / 0"]  # km, m between collisions, median, ends

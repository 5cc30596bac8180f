"""`sylvan fly`: run() flies a tiny survey and writes report.json / report.md; bad input fails before
take-off."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pytest

from mapping.errors import MissionError
from mission.onboard.mission_config import MissionConfig
from mission.simulated.fly import run
from mission.simulated.fly_cli import _main, add_subcommand
from tests.mission.onboard.test_runner import small_forest

REQUIRED = (
    "collisions",
    "waypoints_total",
    "waypoints_reached",
    "path_length_m",
    "astar_length_m",
    "ate_rmse_m",
)


@pytest.mark.sim
def test_fly_writes_a_consistent_report(tmp_path):
    mission = MissionConfig(
        area={"vertices": [(-8, -1), (-3, -1), (-3, 1), (-8, 1)]}, line_spacing_m=4.0, inset_m=0.5
    )
    summary = run(tmp_path, small_forest(seed=11, density_per_ha=40.0), mission=mission, progress=False)
    data = json.loads((tmp_path / "report.json").read_text())
    for key in (*REQUIRED, "duration_s"):
        assert key in data
    assert data["waypoints_total"] == 2 and data["collisions"] == 0
    assert data["waypoints_reached"] == 2 and data["completed"]
    # Home -> (-3.5, 0) -> (-7.5, 0) -> home in the open (seed 11 has no tree there): a straight 15 m tour.
    assert data["astar_length_m"] == pytest.approx(15.0, abs=0.3)
    assert 0.9 * data["astar_length_m"] < data["path_length_m"] < 1.6 * data["astar_length_m"]
    assert 0.0 < data["ate_rmse_m"] < 1.5
    assert data["duration_s"] == pytest.approx(summary.duration_s)
    text = (tmp_path / "report.md").read_text()
    for image in ("trajectory_true_map.png", "trajectory_occupancy.png", "estimator_error.png"):
        assert image in text and (tmp_path / image).stat().st_size > 1000


@pytest.mark.parametrize(
    ("mission", "words"),
    [
        ("area: {vertices: [[0, 0], [10, 10], [10, 0], [0, 10]]}\n", "cross"),
        ("area: {vertices: [[0, 0], [1, 0], [1, 1]]}\ninset_m: 5\n", "no waypoints"),
        (
            "altitude_reference: home\naltitude_agl_m: 0.6\n"
            "area: {vertices: [[-40, -40], [40, -40], [40, 40]]}\n",
            "above the terrain",
        ),
    ],
)
def test_bad_missions_fail_before_take_off(tmp_path, mission, words):
    path = tmp_path / "m.yaml"
    path.write_text(mission)
    start = time.perf_counter()
    with pytest.raises(MissionError, match=words):
        run(tmp_path / "r", small_forest(), mission=path, progress=False)
    assert not (tmp_path / "r" / "report.json").exists()
    assert time.perf_counter() - start < 30.0  # no flight happened


def test_waypoint_inside_a_known_tree_is_rejected(tmp_path):
    scenario = small_forest(seed=5)
    from sim.world import World

    with World.build(scenario.world, scenario.seed) as world:
        tree = next(o for o in world.obstacles() if o.kind == "tree")
    x, y = tree.position_world_m[:2]
    mission = MissionConfig(
        area={"vertices": [(x - 0.6, y - 0.3), (x + 0.6, y - 0.3), (x + 0.6, y + 0.3)]}, inset_m=0.0
    )
    with pytest.raises(MissionError, match="inside a tree"):
        run(tmp_path, scenario, mission=mission, known_map=True, progress=False)


def test_subcommand_parses_the_stable_interface():
    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers())
    args = parser.parse_args(
        ["fly", "--world", "w.yaml", "--seed", "3", "--report", "out", "--mission", "m.yaml"]
    )
    assert (str(args.world), args.seed, str(args.report), str(args.mission)) == ("w.yaml", 3, "out", "m.yaml")
    assert callable(args.func)
    assert np.isfinite(args.camera_width)
    assert args.func is _main and args.camera_width == 320  # the command's entry and its documented default
    assert not args.pipeline  # in-process unless asked
    assert parser.parse_args(["fly", "--report", "out", "--pipeline"]).pipeline


def test_a_pipelined_flight_serves_its_own_vehicle_and_takes_no_urls_or_faults(tmp_path):
    with pytest.raises(ValueError, match="serves its own vehicle"):
        run(tmp_path, small_forest(), pipeline=True, vehicle_url="tcp:127.0.0.1:5760", progress=False)
    with pytest.raises(ValueError, match="in-process vehicle"):
        run(tmp_path, small_forest(), pipeline=True, link_loss_s=(1.0, 2.0), progress=False)

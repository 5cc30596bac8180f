"""The mission-scripting surface: plans from a polygon, a route and a QGC WPL file, and the errors it raises
before take-off (the flights themselves are in tests/examples)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapping.errors import ConfigError, MissionError
from mapping.frames import LocalTangentPlane
from mission.onboard.survey import WaypointFileError
from mission.scripting import (
    MavlinkVehicle,
    SimulatedVehicle,
    fly,
    load_qgc_plan,
    plan_route,
    plan_survey,
)
from sim.world import World
from tests.mission.onboard.test_runner import small_forest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
HOME = LocalTangentPlane(46.5, 7.9, 1200.0)  # the examples' world's home


def test_plan_survey_carries_every_setting():
    plan = plan_survey(
        [(0, 0), (30, 0), (30, 10), (0, 10)],
        altitude_agl_m=2.5,
        speed_mps=1.5,
        line_spacing_m=4.0,
        sweep_angle_deg=90.0,
        inset_m=1.0,
        failsafe={"max_duration_s": 120, "action": "land"},
    )
    mission = plan.mission
    assert plan.route is None
    assert (mission.altitude_agl_m, mission.speed_mps, mission.line_spacing_m) == (2.5, 1.5, 4.0)
    assert (mission.sweep_angle_deg, mission.inset_m, mission.failsafe.action) == (90.0, 1.0, "land")
    np.testing.assert_array_equal(mission.polygon_enu(None), [(0, 0), (30, 0), (30, 10), (0, 10)])


def test_plan_survey_in_wgs84_converts_about_home():
    corners = [(0, 0), (30, 0), (30, 20), (0, 20)]
    lat_lon = [HOME.to_wgs84(np.array([x, y, 0.0]))[:2] for x, y in corners]
    plan = plan_survey(lat_lon, "wgs84")
    np.testing.assert_allclose(plan.mission.polygon_enu(HOME), corners, atol=0.01)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"polygon": [(0, 0), (10, 10), (10, 0), (0, 10)]}, "plan_survey: field area.vertices: .*cross"),
        ({"polygon": [(0, 0), (1, 0), (1, 1)], "altitude_agl_m": 0.2}, "field altitude_agl_m"),
        ({"polygon": [(0, 0), (1, 0), (1, 1)], "frame": "utm"}, "field area.frame"),
    ],
)
def test_bad_surveys_name_the_field(kwargs, words):
    with pytest.raises(MissionError, match=words) as info:
        plan_survey(**kwargs)
    assert isinstance(info.value, ConfigError)


def test_a_route_is_framed_by_its_bounding_box():
    plan = plan_route([(-4.0, 1.0), (2.0, 3.0)], altitude_agl_m=2.0)
    assert plan.route.frame == "enu" and plan.route.points == ((-4.0, 1.0), (2.0, 3.0))
    np.testing.assert_allclose(plan.mission.polygon_enu(None), [(-6, -1), (4, -1), (4, 5), (-6, 5)])
    # In WGS84 the same 2 m margin, in degrees at the route's latitude: a 4 m x 4 m square round one point.
    lat, lon, _ = HOME.to_wgs84(np.array([10.0, -5.0, 0.0]))
    square = plan_route([(lat, lon)], "wgs84").mission.polygon_enu(HOME)
    np.testing.assert_allclose(np.ptp(square, axis=0), [4.0, 4.0], atol=0.02)
    np.testing.assert_allclose(square.mean(axis=0), [10.0, -5.0], atol=0.01)
    for bad in ([], [(0.0, np.nan)], [1.0, 2.0]):
        with pytest.raises(MissionError, match="plan_route"):
            plan_route(bad)


def test_the_example_qgc_plan_is_two_waypoints_3_m_above_home():
    plan = load_qgc_plan(EXAMPLES / "two_waypoints.waypoints")
    assert plan.route.frame == "wgs84"
    np.testing.assert_allclose(plan.route.xy_enu_m(HOME), [(-3.0, 0.0), (-6.0, 0.0)], atol=0.01)
    assert plan.mission.altitude_agl_m == pytest.approx(3.0) and plan.mission.altitude_reference == "home"


def test_a_qgc_plan_at_two_altitudes_or_without_waypoints_is_refused(tmp_path):
    home = "0\t1\t0\t16\t0\t0\t0\t0\t46.5\t7.9\t1200.0\t1\n"
    (tmp_path / "two.waypoints").write_text(
        "QGC WPL 110\n" + home + "1\t0\t3\t16\t0\t0\t0\t0\t46.5\t7.8999\t3.0\t1\n"
        "2\t0\t3\t16\t0\t0\t0\t0\t46.5\t7.8998\t5.0\t1\n"
    )
    with pytest.raises(MissionError, match="3.00 to 5.00 m above home"):
        load_qgc_plan(tmp_path / "two.waypoints")
    (tmp_path / "none.waypoints").write_text("QGC WPL 110\n" + home)
    with pytest.raises(WaypointFileError, match="no NAV_WAYPOINT"):
        load_qgc_plan(tmp_path / "none.waypoints")


def test_examples_world_is_the_small_forest_the_flight_tests_know():
    from sim.scenario import load_scenario

    scenario = load_scenario(EXAMPLES / "small_forest.yaml")
    assert scenario.model_dump() == small_forest(seed=11, density_per_ha=40.0).model_dump()


def test_a_route_into_a_known_tree_fails_before_take_off(tmp_path):
    scenario = small_forest(seed=5)
    with World.build(scenario.world, scenario.seed) as world:
        tree = next(o for o in world.obstacles() if o.kind == "tree")
    plan = plan_route([tree.position_world_m[:2]])
    with pytest.raises(MissionError, match="waypoint 0 .* inside a tree"):
        fly(plan, SimulatedVehicle(world=scenario), tmp_path, station=False, known_map=True)
    assert not (tmp_path / "report.json").exists()


def test_fly_refuses_what_is_not_a_vehicle(tmp_path):
    with pytest.raises(TypeError, match="SimulatedVehicle or a MavlinkVehicle"):
        fly(plan_route([(1.0, 0.0)]), "tcp:127.0.0.1:5760", tmp_path)
    vehicle = MavlinkVehicle("tcp:127.0.0.1:1", "tcp:127.0.0.1:1")
    with pytest.raises(ValueError, match="'nonsense'"):  # before any connection is tried
        fly(plan_route([(1.0, 0.0)]), vehicle, tmp_path, station_http="nonsense")


def test_the_api_and_sylvan_fly_fly_through_one_function(tmp_path, monkeypatch):
    """`sylvan fly`'s run() and fly() hand the same scenario and mission to fly_mission."""
    from mission.simulated import fly as simulated_flight

    calls = []

    def record(report_dir, scenario, mission, **kwargs):
        calls.append((scenario, mission, kwargs))
        raise RuntimeError("recorded")

    monkeypatch.setattr(simulated_flight, "fly_mission", record)
    plan = plan_survey([(-8, -1), (-3, -1), (-3, 1), (-8, 1)], line_spacing_m=4.0, inset_m=0.5)
    world = small_forest(seed=11, density_per_ha=40.0)
    with pytest.raises(RuntimeError, match="recorded"):
        simulated_flight.run(tmp_path, world, mission=plan.mission, station=False)
    with pytest.raises(RuntimeError, match="recorded"):
        fly(plan, SimulatedVehicle(world=world), tmp_path, station=False)
    (cli_scenario, cli_mission, cli_kwargs), (api_scenario, api_mission, api_kwargs) = calls
    assert cli_scenario == api_scenario and cli_mission == api_mission
    assert api_kwargs["route"] is None and cli_kwargs["station"] is api_kwargs["station"] is False

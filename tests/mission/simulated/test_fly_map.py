"""``sylvan fly --save-map / --load-map``: a second flight of the same area relocalises on the first's map;
a refused map leaves the flight as it would have been without it."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mission.onboard.mission_config import MissionConfig
from mission.simulated.fly import flight_scenario, fly_mission
from mission.simulated.fly_cli import add_subcommand
from tests.mission.onboard.test_runner import small_forest

# tests/mission/simulated/test_fly.py's tiny survey, 3 m above the ground (the default: among the trees, where
# the forward stereo sees depth): home -> (-3.5, 0) -> (-7.5, 0) -> home.
MISSION = MissionConfig(
    area={"vertices": [(-8, -1), (-3, -1), (-3, 1), (-8, 1)]}, line_spacing_m=4.0, inset_m=0.5
)


@pytest.fixture(scope="module")
def first_flight(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fly-map")
    scenario = flight_scenario(small_forest(seed=11, density_per_ha=40.0))
    flight = fly_mission(
        folder / "a", scenario, MISSION, progress=False, station=False, save_map=folder / "a.map"
    )
    return flight, scenario, folder


@pytest.mark.sim
def test_a_second_flight_relocalises_on_the_first_flights_map(first_flight):
    first, scenario, folder = first_flight
    assert first.survey_map["saved"] == str(folder / "a.map") and first.survey_map["keyframes_added"] >= 10
    second = fly_mission(
        folder / "b", scenario, MISSION, progress=False, station=False, load_map=folder / "a.map"
    )
    figures = second.survey_map
    assert figures["refused"] is None and figures["relocalisations"] == 1
    errors_m = np.array(figures["map_error_m"])
    relocalised = np.isfinite(errors_m)
    # Both flights' worlds are local ENU at the same GPS origin: the map frame is the first flight's estimate,
    # within its GPS-fused error of the truth.
    # Relocalised early (the same home, the same first views): 88 % of the frames, 0.6 m at most when run.
    assert relocalised.mean() > 0.8 and np.max(errors_m[relocalised]) < 1.0


@pytest.mark.sim
@pytest.mark.slow  # a third flight (~30 s); the refusals themselves are tested fast in tests/mapping
def test_a_refused_map_leaves_the_flight_without_it(first_flight, tmp_path):
    _, scenario, folder = first_flight
    (tmp_path / "bad.map").write_bytes((folder / "a.map").read_bytes()[:-100])  # truncated
    flight = fly_mission(
        tmp_path / "r", scenario, MISSION, progress=False, station=False, load_map=tmp_path / "bad.map"
    )
    assert flight.survey_map["refused"].startswith("CorruptMapError")
    assert (
        flight.summary.collisions == 0 and flight.summary.waypoints_reached == flight.summary.waypoints_total
    )
    assert (
        flight.survey_map.get("relocalisations", 0) == 0 and np.isnan(flight.survey_map["map_error_m"]).all()
    )


def test_map_flags_parse():
    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fly", "--report", "r", "--save-map", "a.map", "--load-map", "b.map"])
    assert (str(args.save_map), str(args.load_map)) == ("a.map", "b.map")
    assert parser.parse_args(["fly", "--report", "r"]).load_map is None

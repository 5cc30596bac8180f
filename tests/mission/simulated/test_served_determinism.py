"""One short world flown twice through ``sylvan sim serve --camera`` in lockstep, each time in a fresh server
process: the true trajectory, the map and the report (wall-clock figures aside) are identical byte for byte
(issue 21: deterministic flights through the served path, as in-process). Both ways a served flight goes:
the simulation waiting at every frame (``frames_ahead=0``, a server started apart), and pipelined, the
simulation one frame ahead of the companion (``frames_ahead=1``, the child process that ``sylvan fly
--pipeline`` starts)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mission.onboard.mission_config import MissionConfig
from mission.onboard.runner import RunnerConfig
from mission.onboard.survey import Route
from mission.simulated.determinism import deterministic_numerics
from mission.simulated.fly import flight_scenario, fly_mission
from mission.simulated.sim_process import SimProcess
from mission.simulated.suite_world import WALL_CLOCK_FIELDS, grid_digest, trajectory_digest
from tests.mission.onboard.test_runner import small_forest

pytestmark = pytest.mark.sim
SUMMARY = "server_summary.json"  # what the served vehicle writes at exit


def _without_wall_clock(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in WALL_CLOCK_FIELDS}


def _fly_served(folder, pipeline: bool) -> tuple[dict, dict]:
    """Flies the short world once through a fresh served vehicle: take-off (GUIDED, arm, NAV_TAKEOFF while
    lockstep holds the simulation), a 1 m hop, LAND until the vehicle says it is down. Returns the flight's
    digests and report, and the server's summary. ``pipeline``: the flight starts its own server."""
    scenario = flight_scenario(small_forest(seed=11, density_per_ha=40.0), camera_width_px=160)
    mission = MissionConfig(
        area={"vertices": [(-8, -1), (-3, -1), (-3, 1), (-8, 1)]}, altitude_agl_m=1.0, end="land"
    )
    folder.mkdir()
    server = None if pipeline else SimProcess(scenario, folder, frames_ahead=0)
    urls = {} if pipeline else {"vehicle_url": server.vehicle_url, "camera_url": server.camera_url}
    try:
        with deterministic_numerics():
            flight = fly_mission(
                folder / "report",
                scenario,
                mission,
                route=Route(((-1.0, 0.0),)),
                progress=False,
                runner_config=RunnerConfig(max_mission_s=20.0),
                station=False,
                figures=False,
                pipeline=pipeline,
                **urls,
            )
    finally:
        if server is not None:
            server.stop()
    served = json.loads(
        ((folder / "report" / "served") if pipeline else folder).joinpath(SUMMARY).read_text()
    )
    report = json.loads((folder / "report" / "report.json").read_text())
    return {
        "flight_digest": trajectory_digest(flight.log.truth),
        "map_digest": grid_digest(flight.grid),
        "estimates": len(flight.log.estimated),
        "completed": flight.summary.completed,
        "report": json.dumps(_without_wall_clock(report)),
    }, served


@pytest.mark.parametrize("pipeline", [False, True], ids=["frames_ahead_0", "pipeline_frames_ahead_1"])
def test_the_same_world_served_twice_in_lockstep_is_bit_identical(tmp_path, monkeypatch, pipeline):
    a, served_a = _fly_served(tmp_path / "a", pipeline)
    monkeypatch.chdir(tmp_path)  # the second from a relative folder, as `sylvan fly --report DIR` gets it
    b, served_b = _fly_served(Path("b"), pipeline)
    for served in (served_a, served_b):  # really in lockstep: every frame waited for, none given up on
        assert served.get("camera_ack_timeouts", 0) == 0 and served["camera_frames_sent"] > 50
        assert served.get("mavlink_wait_timeouts", 0) == 0 and served.get("camera_connect_timeouts", 0) == 0
    assert a["completed"] and a["estimates"] > 50  # landed: the phase that ends on the vehicle's word
    assert served_a["landed"] and not served_a["armed"]
    assert a["flight_digest"] == b["flight_digest"]
    assert a["map_digest"] == b["map_digest"]
    assert a["report"] == b["report"]

"""Real ground stations against ``sylvan sim serve --listen tcp:127.0.0.1:PORT`` (issue 22's contract).

MAVSDK-Python (native binding) and MAVProxy (typed through a pty) each fly a pilot's whole session: take off,
go to a lat/lon point, upload a mission with a speed change, download and compare it, fly AUTO to the end,
change WPNAV_SPEED and see the speed change, RTL, land, disarm, each step with a deadline
(:mod:`tests.sim.autopilot.ground_stations`). The figures are asserted on what the client itself saw:
cruise speeds within 5 % of WPNAV_SPEED (and of DO_CHANGE_SPEED's), the last waypoint within WPNAV_RADIUS
and held, home within a metre after landing. The slow variant flies each three times in a row.
"""

from __future__ import annotations

import pytest

from tests.sim.autopilot.ground_stations import (
    MISSION_SPEED_MPS,
    NEW_WPNAV_SPEED_CMS,
    WP_RADIUS_M,
    FlightRecord,
    ServedVehicle,
    fly_mavproxy,
    fly_mavsdk,
)
from tests.sim.autopilot.testing import clear_scenario

pytestmark = pytest.mark.sim
STEPS = [
    "connect",
    "parameters",
    "arm and take off",
    "go to a lat/lon point",
    "upload a mission with a speed change",
    "download and compare",
    "fly AUTO to the end",
    "change WPNAV_SPEED and fly",
    "RTL, land, disarm",
]


@pytest.fixture(scope="module")
def scenario():
    return clear_scenario()


def check_flight(record: FlightRecord) -> None:
    """The issue's figures on one client's record."""
    assert [s for s in STEPS if s in record.steps] == STEPS, record.steps
    expected = {
        "goto at WPNAV_SPEED 500": 5.0,
        "mission leg 1 (WPNAV_SPEED)": 5.0,
        "mission leg 2 (DO_CHANGE_SPEED 3)": MISSION_SPEED_MPS,
        f"goto at WPNAV_SPEED {NEW_WPNAV_SPEED_CMS}": NEW_WPNAV_SPEED_CMS / 100.0,
    }
    for leg, speed_mps in expected.items():
        assert abs(record.cruise_mps[leg] / speed_mps - 1.0) <= 0.05, (leg, record.cruise_mps[leg])
    assert record.download_matches
    assert max(record.errors_m.values()) < WP_RADIUS_M, record.errors_m
    assert record.held_m < WP_RADIUS_M
    assert record.home_error_m < 1.0


def _fly(client: str, scenario, folder) -> FlightRecord:
    with ServedVehicle(scenario, folder) as served:
        record = fly_mavsdk(served.url) if client == "mavsdk" else fly_mavproxy(served.url, folder)
    assert served.summary["collisions"] == 0 and served.summary["landed"] and not served.summary["armed"]
    return record


@pytest.mark.parametrize("client", ["mavsdk", "mavproxy"])
def test_a_pilots_session(client, scenario, tmp_path):
    check_flight(_fly(client, scenario, tmp_path))


@pytest.mark.slow
@pytest.mark.parametrize("client", ["mavsdk", "mavproxy"])
def test_a_pilots_session_three_runs_in_a_row(client, scenario, tmp_path):
    for run in range(3):
        folder = tmp_path / f"run{run}"
        folder.mkdir()
        check_flight(_fly(client, scenario, folder))

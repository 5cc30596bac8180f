"""AUTO, GUIDED and the failsafes as ArduCopter flies them, stepped in this thread (no client, deterministic).

Figures of issue 22: waypoint speed within 5 % of WPNAV_SPEED, the last waypoint reached within WPNAV_RADIUS
and held there, the heading toward the next waypoint within 10 deg in AUTO with WP_YAW_BEHAVIOR=1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.autopilot.config import AutopilotConfig
from sim.autopilot.connection import mavlink
from sim.autopilot.mission_items import StoredItem
from sim.autopilot.modes import CopterMode
from sim.autopilot.server import SimAutopilot
from tests.sim.autopilot.testing import clear_scenario, free_port

pytestmark = pytest.mark.sim
RELATIVE = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.fixture(scope="module")
def scenario():
    return clear_scenario()


def _vehicle(scenario, **config) -> SimAutopilot:
    """A vehicle that nobody connects to: the test steps it (``run_s``) and reads its ground truth."""
    return SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", AutopilotConfig(**config))


def run_s(ap: SimAutopilot, seconds: float, sample=None, until=None) -> list:
    """Steps ``seconds`` of simulated time, ``sample(ap)`` after each step; stops early on ``until(ap)``."""
    samples = []
    end_ns = ap.sim.t_ns + round(seconds * 1e9)
    while ap.sim.t_ns < end_ns:
        ap._step()
        if sample is not None:
            samples.append(sample(ap))
        if until is not None and until(ap):
            break
    return samples


def _item(
    seq: int, command: int, east_north_m=(0.0, 0.0), alt_m=10.0, frame=RELATIVE, **params
) -> StoredItem:
    item = StoredItem(seq, frame, command, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, alt_m)
    for name, value in params.items():
        setattr(item, name, value)
    item._east_north = east_north_m  # placed on the globe by _load
    return item


def _load(ap: SimAutopilot, items: list[StoredItem]) -> None:
    home = StoredItem(0, mavlink.MAV_FRAME_GLOBAL, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)
    for item in items:
        east_north = getattr(item, "_east_north", None)
        if east_north is not None and item.command in (16, 21) and east_north != (0.0, 0.0):
            lat, lon, _ = ap.sim.tangent_plane.to_wgs84(np.array([*east_north, 0.0]))
            item.x, item.y = round(lat * 1e7), round(lon * 1e7)
    ap.mission.items = [home, *items]


def _take_off(ap: SimAutopilot, height_m: float = 10.0) -> None:
    assert ap.logic.set_mode(CopterMode.GUIDED)[0]
    assert ap.logic.arm()[0]
    assert ap.logic.takeoff(height_m)[0]
    run_s(ap, 15.0, until=lambda a: a.logic.height_above_home_m > height_m - 0.2)
    run_s(ap, 2.0)


def _speed_xy(ap) -> float:
    return float(np.hypot(*ap.sim.state.velocity_world_mps[:2]))


@pytest.mark.parametrize("wpnav_speed_cms", [500, pytest.param(300, marks=pytest.mark.slow)])
def test_auto_speed_heading_and_hold_on_the_last_waypoint(scenario, wpnav_speed_cms):
    """Figures: cruise within 5 % of WPNAV_SPEED; with WP_YAW_BEHAVIOR=1 the heading within 10 deg of the
    bearing to the next waypoint; the last waypoint reached within WPNAV_RADIUS and held there."""
    with _vehicle(scenario) as ap:
        assert ap.params.set("WPNAV_SPEED", wpnav_speed_cms) == ""
        assert ap.params.set("WP_YAW_BEHAVIOR", 1) == ""
        _take_off(ap, 5.0)
        corners = [(0.0, 30.0), (20.0, 30.0)]
        _load(ap, [_item(i + 1, 16, corner, alt_m=5.0) for i, corner in enumerate(corners)])
        assert ap.logic.set_mode(CopterMode.AUTO)[0]
        leg_start_ns: dict[int, int] = {}

        def sample(a):
            seq = a.mission.current_seq
            leg_start_ns.setdefault(seq, a.sim.t_ns)
            offset = np.array(corners[seq - 1]) - a.sim.state.position_world_m[:2]
            heading_error_deg = None
            # Settled: 2 s into the leg (a 90 deg turn takes 1 s), far enough for the bearing to be defined.
            if not a.mission.complete and np.hypot(*offset) > 5.0 and a.sim.t_ns - leg_start_ns[seq] > 2e9:
                error = (a.sim.state.yaw_rad - math.atan2(offset[1], offset[0]) + math.pi) % (2 * math.pi)
                heading_error_deg = abs(math.degrees(error - math.pi))
            return seq, _speed_xy(a), heading_error_deg

        log = run_s(ap, 60.0, sample=sample, until=lambda a: a.mission.complete)
        assert ap.mission.complete
        first_leg = [speed for seq, speed, _ in log if seq == 1]
        cruise = first_leg[len(first_leg) // 3 : 2 * len(first_leg) // 3]  # the middle third: at speed
        target = wpnav_speed_cms / 100.0
        assert abs(np.median(cruise) / target - 1.0) <= 0.05, (np.median(cruise), target)
        assert max(speed for _, speed, _ in log) <= target * 1.05
        headings = [error for _, _, error in log if error is not None]
        assert len(headings) > 100 and max(headings) <= 10.0, max(headings)
        last = np.array(corners[-1])
        held = run_s(ap, 5.0, sample=lambda a: np.linalg.norm(a.sim.state.position_world_m[:2] - last))
        assert max(held) <= ap.config.wp_radius_m, max(held)
        assert held[-1] <= 0.3  # it converges on the waypoint, not 2 m short of it
        assert ap.mission.current_seq == 2 and ap.logic.mode is CopterMode.AUTO


@pytest.mark.slow
def test_wp_yaw_behavior_0_keeps_the_heading(scenario):
    with _vehicle(scenario, wp_yaw_behavior=0) as ap:
        _take_off(ap)
        yaw0 = ap.sim.state.yaw_rad
        _load(ap, [_item(1, 16, (0.0, 30.0))])
        assert ap.logic.set_mode(CopterMode.AUTO)[0]
        run_s(ap, 30.0, until=lambda a: a.mission.complete)
        assert ap.mission.complete and abs(ap.sim.state.yaw_rad - yaw0) < math.radians(2.0)


@pytest.mark.slow
def test_do_change_speed_in_a_mission_changes_the_cruise(scenario):
    with _vehicle(scenario) as ap:
        _take_off(ap)
        change = _item(2, 178, frame=mavlink.MAV_FRAME_MISSION, param1=1.0, param2=2.0)
        _load(ap, [_item(1, 16, (0.0, 10.0)), change, _item(3, 16, (0.0, 30.0))])
        assert ap.logic.set_mode(CopterMode.AUTO)[0]
        log = run_s(
            ap,
            60.0,
            sample=lambda a: (a.mission.current_seq, _speed_xy(a)),
            until=lambda a: a.mission.complete,
        )
        second_leg = [speed for seq, speed in log if seq == 3]
        cruise = second_leg[len(second_leg) // 4 : len(second_leg) // 2]
        assert abs(np.median(cruise) / 2.0 - 1.0) <= 0.05, np.median(cruise)


def test_low_battery_failsafe_lands(scenario):
    with _vehicle(scenario, battery_capacity_mah=100.0, battery_low_mah=60.0, battery_low_action=1) as ap:
        _take_off(ap, 3.0)
        assert ap.logic.mode is CopterMode.GUIDED
        run_s(ap, 120.0, until=lambda a: a.logic.mode is CopterMode.LAND)
        assert ap.logic.mode is CopterMode.LAND
        assert ap.logic.battery.capacity_mah - ap.logic.battery.consumed_mah < 60.0
        run_s(ap, 60.0, until=lambda a: not a.logic.armed)
        assert not ap.logic.armed and ap.sim.landed
        assert not ap.logic.arm()[0]  # the pre-arm check refuses a battery in failsafe


def test_fence_breach_triggers_the_fence_action(scenario):
    with _vehicle(scenario, fence_enabled=True, fence_radius_m=30.0, fence_action=2) as ap:
        _take_off(ap, 3.0)
        ap.logic.guided_position(ap.logic.home_world_m + np.array([45.0, 0.0, 3.0]), None)
        run_s(ap, 30.0, until=lambda a: a.logic.mode is CopterMode.LAND)
        assert ap.logic.mode is CopterMode.LAND and ap.logic.fence_breached == "radius"
        offset = ap.sim.state.position_world_m[:2] - ap.logic.home_world_m[:2]
        assert 30.0 < np.hypot(*offset) < 36.0  # caught at the fence, not at the target

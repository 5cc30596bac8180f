"""The RC-override routines against the simulated ArduCopter: the sequence ends landed, channels released."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mission.vehicle.rc_override import (
    AltitudeHold,
    RcOverride,
    guided_hold,
    guided_land,
    guided_move,
    guided_takeoff,
    rc_land,
    rc_move,
    rc_takeoff,
)
from mission.vehicle.vehicle import Vehicle
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import SimAutopilot
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim


# The RC routines pace themselves by the wall clock, as on a real transmitter link; at 10x the hold loop's
# corrections lagged in simulated time whenever the machine was busy, so these tests run at 5x.
SPEEDUP = 5


@pytest.fixture(scope="module")
def scenario():
    return light_scenario()


@pytest.fixture
def pair(scenario):
    listen = f"tcp:127.0.0.1:{free_port()}"
    with SimAutopilot(
        scenario, listen, AutopilotConfig(rc_override_timeout_s=1.0), speedup=SPEEDUP
    ).start() as ap:
        with Vehicle.connect(listen) as vehicle:
            yield ap, vehicle


def _eventually(predicate, timeout_s: float = 1.0) -> bool:
    """The autopilot handles messages asynchronously: poll for a moment."""
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)
    return bool(predicate())


def _wait_released(ap, timeout_s: float = 2.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while ap.logic.active_overrides() and time.monotonic() < deadline:
        time.sleep(0.02)
    return ap.logic.active_overrides()


def test_rc_takeoff_hold_move_land_ends_on_the_ground_released(pair):
    ap, v = pair
    target_m = 5.0
    with RcOverride(v) as rc:
        reached = rc_takeoff(v, rc, target_m, timeout_s=30)
        assert reached >= 0.95 * target_m
        assert _eventually(lambda: ap.logic.active_overrides().get(3) == 1500)
        heights = []
        with AltitudeHold(v, rc, target_m, tolerance_m=0.3):
            # 10 simulated seconds: a busy machine runs the simulation slower than SPEEDUP
            end_sim_s, deadline = ap.sim.t_s + 10.0, time.monotonic() + 30.0
            while ap.sim.t_s < end_sim_s and time.monotonic() < deadline:
                heights.append(v.telemetry.snapshot().relative_altitude_m)
                time.sleep(0.02)
            assert ap.sim.t_s >= end_sim_s, "the simulation did not run 10 s within 30 s"
            for channel in (1, 2, 4):
                for delta in (5, -5):
                    rc_move(rc, channel, delta, duration_s=0.1)
                    assert _eventually(lambda ch=channel: ap.logic.active_overrides().get(ch) == 1500)
        assert max(abs(h - target_m) for h in heights[len(heights) // 2 :]) < 0.5, heights
        rc_land(v, rc, timeout_s=60)
    assert not v.telemetry.armed and ap.sim.landed and not ap.sim.collisions
    assert _wait_released(ap) == {}
    assert v.connection.wait_message("RC_CHANNELS").chan3_raw == 1500  # the idle transmitter again


def test_channels_are_released_when_a_routine_fails(pair):
    ap, v = pair
    with pytest.raises(RuntimeError, match="boom"):
        with RcOverride(v) as rc:
            rc.set(throttle=1500, yaw=1520)
            assert _eventually(lambda: ap.logic.active_overrides() == {3: 1500, 4: 1520})
            raise RuntimeError("boom")
    assert _wait_released(ap) == {}


def test_override_conventions_ignore_release_and_expiry(pair):
    ap, v = pair
    v.rc.override({1: 1600, 2: 1400, 10: 1700})
    assert _eventually(lambda: ap.logic.active_overrides() == {1: 1600, 2: 1400, 10: 1700})
    v.rc.override({2: None})  # release ch2; UINT16_MAX on the others leaves them alone
    assert _eventually(lambda: ap.logic.active_overrides() == {1: 1600, 10: 1700})
    v.rc.override({10: None})  # ch9-18 release with UINT16_MAX - 1
    assert _eventually(lambda: ap.logic.active_overrides() == {1: 1600})
    time.sleep(1.2)  # nothing re-sent for longer than RC_OVERRIDE_TIME: the override expires
    assert ap.logic.active_overrides() == {}
    with pytest.raises(ValueError, match="outside 800-2200"):
        v.rc.override({3: 3000})
    with pytest.raises(ValueError, match="1-18"):
        v.rc.override({19: 1500})


def test_altitude_hold_corrections_are_small_and_signed():
    hold = AltitudeHold.__new__(AltitudeHold)
    AltitudeHold.__init__(hold, None, None, 10.0, tolerance_m=0.3, deadzone_pwm=100, gain_pwm_per_m=40,
                          max_correction_pwm=100)  # fmt: skip
    assert hold.throttle_for(10.2) == 1500
    assert hold.throttle_for(9.0) == 1500 + 100 + 40
    assert hold.throttle_for(11.0) == 1500 - 100 - 40
    assert hold.throttle_for(0.0) == 1700 and hold.throttle_for(30.0) == 1300  # capped


def test_guided_equivalents(pair):
    ap, v = pair
    assert guided_takeoff(v, 4.0, tolerance_m=0.3, timeout_s=20) == pytest.approx(4.0, abs=0.3)
    held = guided_hold(v)
    reached = guided_move(v, [3.0, 2.0, 0.0], tolerance_m=0.3, timeout_s=20)
    assert np.linalg.norm(reached - (held + [3.0, 2.0, 0.0])) <= 0.3
    guided_land(v, timeout_s=60)
    assert not v.telemetry.armed and ap.sim.landed and not ap.sim.collisions

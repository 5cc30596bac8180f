"""The follower's limits hold cycle by cycle and the commands converge."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import wrap_angle
from mission.onboard.follower import FollowerConfig, WaypointFollower

DT = 0.1


def _run(follower, direction, cycles, speed=2.0, yaw_follows=True, alt_error=0.0):
    yaw = follower.state.yaw_rad if follower.state else 0.0
    out = []
    for _ in range(cycles):
        sp = follower.update(direction, speed, alt_error, DT, yaw)
        if yaw_follows:
            yaw = sp.yaw_rad  # an ideal yaw loop
        out.append(sp)
    return out


def test_acceleration_and_yaw_rate_limits_hold_and_commands_converge():
    config = FollowerConfig(max_accel_mps2=1.0, max_yaw_rate_radps=np.radians(45.0))
    follower = WaypointFollower(config)
    follower.reset(yaw_rad=0.0)
    commands = _run(follower, (0.0, 1.0), 80)
    velocities = np.array([c.velocity_world_mps[:2] for c in commands])
    yaws = np.array([c.yaw_rad for c in commands])
    accel = np.linalg.norm(np.diff(np.vstack([[0, 0], velocities]), axis=0), axis=1) / DT
    assert accel.max() <= 1.0 + 1e-9
    turns = np.angle(np.exp(1j * np.diff(np.concatenate([[0.0], yaws]))))
    assert np.abs(turns).max() <= np.radians(45.0) * DT + 1e-9
    assert yaws[-1] == pytest.approx(np.pi / 2, abs=1e-6)
    assert np.allclose(velocities[-1], [0.0, 2.0], atol=1e-6)


def test_no_fast_flight_outside_the_camera_view():
    follower = WaypointFollower(FollowerConfig(blind_speed_mps=0.2, max_yaw_rate_radps=np.radians(30.0)))
    follower.reset(yaw_rad=0.0)
    # Asked to fly backwards while still facing forwards: crawl until the camera looks that way.
    commands = _run(follower, (-1.0, 0.0), 20, yaw_follows=True)
    for c in commands:
        facing = abs(wrap_angle(np.pi - c.yaw_rad))
        if facing > np.radians(45.0):
            assert np.linalg.norm(c.velocity_world_mps[:2]) <= 0.2 + 1e-9


def test_stop_on_zero_direction_and_altitude_limits():
    follower = WaypointFollower(FollowerConfig(max_accel_mps2=2.0, max_climb_mps=1.0, max_descent_mps=0.5))
    follower.reset(yaw_rad=1.0, velocity_xy_mps=(2.0, 0.0))
    commands = _run(follower, (0.0, 0.0), 15, alt_error=10.0)
    assert np.allclose(commands[-1].velocity_world_mps[:2], 0.0)
    assert commands[-1].yaw_rad == pytest.approx(1.0)
    assert commands[-1].velocity_world_mps[2] == pytest.approx(1.0)
    down = follower.update((0.0, 0.0), 0.0, -10.0, DT, 1.0)
    assert down.velocity_world_mps[2] == pytest.approx(-0.5)
    bad = follower.update((np.nan, 0.0), 1.0, np.nan, DT, np.nan)
    assert np.all(np.isfinite(bad.velocity_world_mps))


@pytest.mark.parametrize("alt_error_m, share", [(0.5, 1.0), (2.0, 0.5), (-3.2, 0.25)])
def test_the_horizontal_speed_yields_to_a_saturated_altitude_loop(alt_error_m, share):
    # kp 1 1/s: an error of 2 m asks 2 m/s of climb against the 1.0 m/s limit, so half the horizontal
    # speed; -3.2 m asks 3.2 m/s of descent against 0.8 m/s, a quarter; 0.5 m is within the limit.
    follower = WaypointFollower(FollowerConfig(max_speed_mps=4.0))
    follower.reset(0.0)
    for _ in range(100):
        sp = follower.update(np.array([1.0, 0.0]), 4.0, alt_error_m, 0.1, 0.0)
    assert np.linalg.norm(sp.velocity_world_mps[:2]) == pytest.approx(4.0 * share, rel=1e-6)
    assert sp.velocity_world_mps[2] == pytest.approx(np.clip(alt_error_m, -0.8, 1.0))

"""Waypoint navigation as ArduCopter's WPNAV flies it: speed limits, braking, and the heading (auto yaw).

AUTO waypoints, RTL's return, DO_REPOSITION and GUIDED position targets fly at WPNAV_SPEED (horizontal),
WPNAV_SPEED_UP / WPNAV_SPEED_DN (vertical), accelerating and braking at WPNAV_ACCEL; DO_CHANGE_SPEED
replaces a speed until the next mode change. The heading follows WP_YAW_BEHAVIOR: 0 keeps it, 1 faces the
target, 2 faces it except in RTL, 3 faces along the ground course; close to the target (where the bearing
is noise) the heading is kept, as ArduCopter does within about 2 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.controller import PositionSetpoint

YAW_HOLD_DISTANCE_M = 2.0  # nearer than this the bearing to the target no longer steers the heading
COURSE_MIN_SPEED_MPS = 1.0  # WP_YAW_BEHAVIOR 3: slower than this the course is noise
RAMP_AHEAD_S = 0.5  # speed limit ramps up at WPNAV_ACCEL this far ahead of the present speed


@dataclass
class SpeedOverride:
    """DO_CHANGE_SPEED values in force (None: the parameter's), m/s."""

    xy_mps: float | None = None
    up_mps: float | None = None
    down_mps: float | None = None


def auto_yaw_rad(logic, target_world_m: np.ndarray, rtl: bool = False) -> float | None:
    """The heading (world ENU, rad) WP_YAW_BEHAVIOR asks for on the way to ``target_world_m``; None: keep."""
    behaviour = logic.config.wp_yaw_behavior
    state = logic.sim.state
    if behaviour == 0 or (behaviour == 2 and rtl):
        return None
    if behaviour == 3:
        v = state.velocity_world_mps
        return math.atan2(v[1], v[0]) if math.hypot(v[0], v[1]) > COURSE_MIN_SPEED_MPS else None
    offset = np.asarray(target_world_m, float)[:2] - state.position_world_m[:2]
    if math.hypot(offset[0], offset[1]) < YAW_HOLD_DISTANCE_M:
        return None
    return math.atan2(offset[1], offset[0])


def waypoint_setpoint(
    logic,
    target_world_m: np.ndarray,
    yaw_rad: float | None = None,
    rtl: bool = False,
    speed_xy_mps: float | None = None,
) -> PositionSetpoint:
    """A position setpoint toward ``target_world_m`` (world ENU, m) at the WPNAV speeds.

    Args:
        logic: the vehicle's :class:`sim.autopilot.modes.CopterLogic` (config, state, speed override).
        yaw_rad: heading to hold (ENU, rad); None lets WP_YAW_BEHAVIOR decide.
        rtl: the target is RTL's (WP_YAW_BEHAVIOR 2 keeps the heading).
        speed_xy_mps: horizontal speed instead of WPNAV_SPEED / DO_CHANGE_SPEED (RTL_SPEED).
    """
    config, override = logic.config, logic.speed_override
    cruise = speed_xy_mps or override.xy_mps or config.wp_speed_mps
    speed_now = float(np.hypot(*logic.sim.state.velocity_world_mps[:2]))
    # The limit rises at WPNAV_ACCEL from the present speed: a start from rest accelerates as WPNAV does.
    limit = min(cruise, max(speed_now, 0.5) + config.wp_accel_mps2 * RAMP_AHEAD_S)
    if yaw_rad is None:
        yaw_rad = auto_yaw_rad(logic, target_world_m, rtl)
    return PositionSetpoint(
        np.asarray(target_world_m, float).copy(),
        yaw_rad,
        max_speed_xy_mps=limit,
        max_speed_up_mps=override.up_mps or config.wp_speed_up_mps,
        max_speed_down_mps=override.down_mps or config.wp_speed_down_mps,
        accel_mps2=config.wp_accel_mps2,
    )

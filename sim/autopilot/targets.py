"""SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as ArduCopter's GUIDED mode takes them.

Type masks (ArduCopter 4.x ``handle_set_position_target_*``): position only, velocity only, acceleration
only, position + velocity, velocity + acceleration, position + velocity + acceleration; yaw and yaw rate
each used unless their ignore bit is set. Any other combination stops the vehicle where it is (ArduCopter's
"invalid mask: hold"). Local frames: LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED; global:
GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT), GLOBAL_TERRAIN_ALT(_INT) (terrain flies as home-relative). Outside
GUIDED, in another frame, or with a non-finite number the target is ignored, as on ArduCopter (the message
has no acknowledgement); each refusal is counted and announced once per kind in a STATUSTEXT.

The simulated controller has no acceleration input: an acceleration target becomes a velocity target
``ACCEL_LEAD_S`` ahead (the velocity the vehicle would reach), added to any velocity given.
"""

from __future__ import annotations

import math

import numpy as np

from mapping.frames import frd_to_flu, ned_to_enu, yaw_ned_to_enu
from sim.autopilot.connection import mavlink
from sim.autopilot.modes import CopterMode, Severity

ACCEL_LEAD_S = 0.5
POSITION_BITS, VELOCITY_BITS, ACCEL_BITS = 0b111, 0b111000, 0b111000000
LOCAL_FRAMES = {
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
}
RELATIVE_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
GLOBAL_FRAMES = RELATIVE_FRAMES | {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}


def _uses(mask: int) -> tuple[bool, bool, bool]:
    return (
        mask & POSITION_BITS != POSITION_BITS,
        mask & VELOCITY_BITS != VELOCITY_BITS,
        mask & ACCEL_BITS != ACCEL_BITS,
    )


def _refuse(autopilot, kind: str, text: str) -> None:
    autopilot.counters[kind] += 1
    if autopilot.counters[kind] == 1:  # once: a stream of targets must not flood the link with texts
        autopilot.logic.say(Severity.WARNING, text)


def apply_target(
    autopilot, mask: int, position, velocity, accel, yaw_ned: float, yaw_rate_ned: float
) -> None:
    """Applies one decoded target (world ENU position, velocity and acceleration; NED yaw, rad)."""
    logic = autopilot.logic
    autopilot.counters["position_targets"] += 1
    if logic.mode is not CopterMode.GUIDED:
        _refuse(autopilot, "target_not_guided", "Position target ignored: not in GUIDED")
        return
    if not all(np.all(np.isfinite(v)) for v in (position, velocity, accel)):
        _refuse(autopilot, "non_finite_target", "Position target ignored: not a number")
        return
    use_position, use_velocity, use_accel = _uses(mask)
    yaw = None if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else yaw_ned_to_enu(yaw_ned)
    yaw_rate = 0.0 if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else -yaw_rate_ned
    if use_accel:
        base = velocity if use_velocity else autopilot.sim.state.velocity_world_mps
        velocity, use_velocity = base + ACCEL_LEAD_S * accel, True
    if use_position:
        logic.guided_position(position, yaw, velocity_world_mps=velocity if use_velocity else None)
    elif use_velocity:
        logic.guided_velocity(velocity, yaw, yaw_rate)
    else:  # nothing usable: ArduCopter holds where it is
        _refuse(autopilot, "invalid_type_mask", f"Position target: type mask {mask} holds position")
        logic.guided_position(autopilot.sim.state.position_world_m.copy(), None)


def on_local_ned(autopilot, msg) -> None:
    """SET_POSITION_TARGET_LOCAL_NED."""
    frame = msg.coordinate_frame
    if frame not in LOCAL_FRAMES:
        _refuse(autopilot, "unsupported_frame", f"Position target: frame {frame} unsupported")
        return
    state = autopilot.sim.state
    position = ned_to_enu([msg.x, msg.y, msg.z])
    velocity, accel = ned_to_enu([msg.vx, msg.vy, msg.vz]), ned_to_enu([msg.afx, msg.afy, msg.afz])
    if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
        # Body-heading frames: x forward, y right (in NED terms), rotated by the current heading.
        c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        position = R @ frd_to_flu([msg.x, msg.y, msg.z])
        velocity = R @ frd_to_flu([msg.vx, msg.vy, msg.vz])
        accel = R @ frd_to_flu([msg.afx, msg.afy, msg.afz])
    if frame != mavlink.MAV_FRAME_LOCAL_NED:
        position = position + state.position_world_m
    apply_target(autopilot, msg.type_mask, position, velocity, accel, msg.yaw, msg.yaw_rate)


def global_position_world_m(
    autopilot, frame: int, lat_deg: float, lon_deg: float, alt_m: float
) -> np.ndarray:
    """World ENU (m) of a global position in a MAVLink global frame (relative frames: above home)."""
    plane = autopilot.sim.tangent_plane
    xy = plane.to_enu(lat_deg, lon_deg, plane.alt_m)[:2]
    if frame in RELATIVE_FRAMES:
        z = autopilot.logic.home_world_m[2] + alt_m
    else:
        z = float(plane.to_enu(plane.lat_deg, plane.lon_deg, alt_m)[2])
    return np.array([xy[0], xy[1], z])


def on_global_int(autopilot, msg) -> None:
    """SET_POSITION_TARGET_GLOBAL_INT."""
    frame = msg.coordinate_frame
    if frame not in GLOBAL_FRAMES:
        _refuse(autopilot, "unsupported_frame", f"Position target: frame {frame} unsupported")
        return
    use_position = _uses(msg.type_mask)[0]
    if use_position and not (abs(msg.lat_int) <= 90e7 and abs(msg.lon_int) <= 180e7):
        _refuse(autopilot, "non_finite_target", "Position target ignored: latitude/longitude invalid")
        return
    position = (
        global_position_world_m(autopilot, frame, msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt)
        if use_position
        else np.zeros(3)
    )
    velocity, accel = ned_to_enu([msg.vx, msg.vy, msg.vz]), ned_to_enu([msg.afx, msg.afy, msg.afz])
    apply_target(autopilot, msg.type_mask, position, velocity, accel, msg.yaw, msg.yaw_rate)

"""COMMAND_LONG / COMMAND_INT as ArduCopter answers them: every command gets a COMMAND_ACK.

:func:`handle_command` runs one command on a :class:`sim.autopilot.server.SimAutopilot` and acknowledges it
with ArduCopter's result: ACCEPTED, FAILED (valid but not now, e.g. DO_REPOSITION outside GUIDED without
the change-mode flag, or a mode the vehicle cannot enter), DENIED (bad position), UNSUPPORTED (a command
ArduCopter does not run either, or one the simulation cannot: reboot, calibration, servos and motors; the
STATUSTEXT says which). The reasons of a refusal go out as STATUSTEXT first.

Supported: ARM_DISARM (with ArduPilot's force magic), DO_SET_MODE, NAV_TAKEOFF, NAV_RETURN_TO_LAUNCH,
NAV_LAND, NAV_LOITER_UNLIM (LOITER), MISSION_START, DO_REPOSITION (COMMAND_INT or _LONG; param1 speed m/s,
param2 bit 1 = switch to GUIDED, param4 yaw deg or NaN for WP_YAW_BEHAVIOR), DO_CHANGE_SPEED (param1 type,
param2 m/s), DO_SET_HOME, DO_SET_MISSION_CURRENT, CONDITION_YAW (GUIDED), DO_FENCE_ENABLE,
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION.
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot.connection import mavlink
from sim.autopilot.modes import ARMING_FORCE_MAGIC, CopterMode, Severity
from sim.autopilot.targets import global_position_world_m

ACCEPTED, FAILED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
DENIED, UNSUPPORTED = mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED
REPOSITION_CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
# Commands ArduCopter runs on real hardware that a simulated vehicle cannot honour.
NOT_IN_SIMULATION = {
    mavlink.MAV_CMD_PREFLIGHT_CALIBRATION: "calibration",
    mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: "reboot",
    mavlink.MAV_CMD_DO_MOTOR_TEST: "motor test",
    mavlink.MAV_CMD_DO_SET_SERVO: "servo outputs",
}
MODE_COMMANDS = {
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: CopterMode.RTL,
    mavlink.MAV_CMD_NAV_LAND: CopterMode.LAND,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM: CopterMode.LOITER,
    mavlink.MAV_CMD_MISSION_START: CopterMode.AUTO,
}


def handle_command(ap, command: int, p: list[float], frame: int | None = None) -> None:
    """Runs one command and acknowledges it.

    Args:
        ap: the simulated autopilot (its logic, mission, telemetry senders and ``_ack``).
        command: MAV_CMD.
        p: param1..param7 (COMMAND_INT: x, y as received, lat/lon * 1e7).
        frame: COMMAND_INT's frame; None for COMMAND_LONG (x, y then in degrees).
    """
    result, reason = _run(ap, command, p, frame)
    ap._flush_events()  # the reasons (STATUSTEXT) before the ACK, as ArduPilot sends them
    ap._ack(command, result, reason)


def _ok(accepted: bool) -> int:
    return ACCEPTED if accepted else FAILED


def _run(ap, command: int, p: list[float], frame: int | None) -> tuple[int, str]:
    logic = ap.logic
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        force = round(p[1]) == ARMING_FORCE_MAGIC
        if round(p[0]) == 1:
            ok, _ = logic.arm(force=force)  # the reasons went out as STATUSTEXT
            return _ok(ok), ""
        ok, reason = logic.disarm(force=force)
        return _ok(ok), reason
    if command == mavlink.MAV_CMD_DO_SET_MODE:
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED, "Only custom (ArduCopter) modes are supported"
        try:
            CopterMode(round(p[1]))
        except ValueError:
            return UNSUPPORTED, f"Flight mode {round(p[1])} not supported"
        ok, reason = logic.set_mode(round(p[1]))
        return _ok(ok), reason
    if command == mavlink.MAV_CMD_NAV_TAKEOFF:
        ok, reason = logic.takeoff(float(p[6]))
        return _ok(ok), reason
    if command in MODE_COMMANDS:
        ok, reason = logic.set_mode(MODE_COMMANDS[command])
        return _ok(ok), reason
    if command == mavlink.MAV_CMD_DO_REPOSITION:
        return _reposition(ap, p, frame)
    if command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
        if logic.mode not in (CopterMode.GUIDED, CopterMode.AUTO, CopterMode.RTL):
            return FAILED, "Change speed: GUIDED, AUTO or RTL only"
        ok, reason = logic.change_speed(round(p[0]), float(p[1]))
        return _ok(ok), reason
    if command == mavlink.MAV_CMD_DO_SET_HOME:
        return _set_home(ap, p, frame)
    if command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
        ok, reason = ap.mission.set_current(round(p[0]))
        ap.mission.send_current(logic)
        return _ok(ok), reason
    if command == mavlink.MAV_CMD_CONDITION_YAW:
        if logic.mode is not CopterMode.GUIDED or not math.isfinite(p[0]):
            return FAILED, "Condition yaw: GUIDED only"
        heading_deg = (
            p[0] if not p[3] else math.degrees(math.pi / 2 - logic.sim.state.yaw_rad) + (p[2] or 1) * p[0]
        )
        target = logic.guided_target_world_m()
        logic.guided_position(target, math.radians(90.0 - heading_deg))  # compass (CW from north) -> ENU
        return ACCEPTED, ""
    if command == mavlink.MAV_CMD_DO_FENCE_ENABLE:
        if round(p[0]) not in (0, 1):
            return FAILED, f"Fence enable {p[0]:g} unsupported"
        logic.config.fence_enabled = bool(round(p[0]))
        return ACCEPTED, ""
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        return ACCEPTED, ""  # rates are fixed by AutopilotConfig.telemetry_rates_hz
    if command in (
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mavlink.MAV_CMD_GET_HOME_POSITION,
    ):
        wanted = {
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION,
        }.get(command, round(p[0]))
        return _ok(ap.send_message_by_id(wanted)), ""
    if command in NOT_IN_SIMULATION:
        return UNSUPPORTED, f"Simulation: no {NOT_IN_SIMULATION[command]}"
    logic.say(Severity.WARNING, f"Command {command} unsupported")
    return UNSUPPORTED, ""


def _location(ap, p: list[float], frame: int | None) -> np.ndarray | None:
    """World ENU of a command's x, y, z (lat/lon; 0, 0 = the present target's); None when invalid."""
    lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if frame is not None else (p[4], p[5])
    frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if frame is None else frame
    if not all(math.isfinite(v) for v in (lat, lon)) or abs(lat) > 90.0 or abs(lon) > 180.0:
        return None
    here = ap.logic.guided_target_world_m()
    if lat == 0.0 and lon == 0.0:
        target = here.copy()
    else:
        target = global_position_world_m(ap, frame, lat, lon, 0.0)
    if math.isfinite(p[6]):
        target[2] = global_position_world_m(ap, frame, 0.0, 0.0, p[6])[2]
    else:
        target[2] = here[2]
    return target


def _reposition(ap, p: list[float], frame: int | None) -> tuple[int, str]:
    logic = ap.logic
    target = _location(ap, p, frame)
    if target is None:
        return DENIED, "Reposition: bad latitude/longitude"
    if logic.mode is not CopterMode.GUIDED:
        if not round(p[1]) & REPOSITION_CHANGE_MODE:
            return FAILED, "Reposition: GUIDED mode needed"
        ok, reason = logic.set_mode(CopterMode.GUIDED)
        if not ok:
            return FAILED, reason
    yaw = None if not math.isfinite(p[3]) else math.radians(90.0 - p[3])
    if not logic.guided_position(target, yaw, auto_yaw=yaw is None):
        return FAILED, "Reposition: take off first"
    if p[0] > 0.0 and math.isfinite(p[0]):
        logic.change_speed(1, float(p[0]))
    return ACCEPTED, ""


def _set_home(ap, p: list[float], frame: int | None) -> tuple[int, str]:
    logic = ap.logic
    if round(p[0]) == 1:
        logic.home_world_m = logic.sim.state.position_world_m.copy()
        return ACCEPTED, ""
    lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if frame is not None else (p[4], p[5])
    if not all(math.isfinite(v) for v in (lat, lon, p[6])) or abs(lat) > 90.0 or abs(lon) > 180.0:
        return FAILED, "Set home: bad location"
    absolute = mavlink.MAV_FRAME_GLOBAL if frame is None else frame
    logic.home_world_m = global_position_world_m(ap, absolute, lat, lon, p[6])
    return ACCEPTED, ""

"""ArduCopter's failsafes for the simulated vehicle: GCS heartbeat loss, geofence breach, low battery.

:func:`check_failsafes` runs every IMU period from :meth:`sim.autopilot.modes.CopterLogic.update` and
changes the mode as ArduCopter would (parameter names in brackets):

* GCS [FS_GCS_ENABLE, FS_GCS_TIMEOUT]: armed, a ground station was heard, and no GCS heartbeat for the
  timeout (wall time) -> RTL (or LAND); on the ground it disarms instead.
* Geofence [FENCE_ENABLE, FENCE_TYPE, FENCE_RADIUS, FENCE_ALT_MAX, FENCE_ACTION]: a cylinder around home
  (FENCE_TYPE bit 2) and a ceiling above home (bit 1); a breach in flight -> the FENCE_ACTION mode
  (0 report only, 1 and 3 RTL, 2 and 5 LAND, 4 BRAKE), announced once per breach.
* Battery [BATT_LOW_VOLT, BATT_CRT_VOLT, BATT_LOW_MAH, BATT_CRT_MAH, BATT_FS_LOW_ACT, BATT_FS_CRT_ACT]: when
  the battery reaches a worse level, its action (0 warn only, 1 and 4 LAND, 2 and 3 RTL, 5 disarm).
"""

from __future__ import annotations

import numpy as np

from sim.autopilot.battery import BatteryLevel
from sim.autopilot.copter_enums import CopterMode, Severity

FENCE_TYPE_ALT_MAX, FENCE_TYPE_CIRCLE = 1, 2
# Action codes -> mode name (None: report only). FENCE_ACTION and BATT_FS_*_ACT share most of them.
FENCE_ACTIONS = {0: None, 1: "RTL", 2: "LAND", 3: "RTL", 4: "BRAKE", 5: "LAND"}
BATTERY_ACTIONS = {0: None, 1: "LAND", 2: "RTL", 3: "RTL", 4: "LAND", 5: "DISARM"}


def fence_breach(logic) -> str | None:
    """Which fence the vehicle is outside now ("radius", "altitude") or None (also when disabled)."""
    config = logic.config
    if not config.fence_enabled:
        return None
    offset = logic.sim.state.position_world_m - logic.home_world_m
    if config.fence_type & FENCE_TYPE_CIRCLE and np.hypot(offset[0], offset[1]) > config.fence_radius_m:
        return "radius"
    if config.fence_type & FENCE_TYPE_ALT_MAX and offset[2] > config.fence_alt_max_m:
        return "altitude"
    return None


def check_failsafes(logic) -> None:
    """Runs the three failsafes once (see the module docstring)."""
    if logic.sim.crashed and logic.armed:
        logic.armed = False
        logic.say(Severity.CRITICAL, "Crash: Disarming")
        return
    if not logic.armed:
        return
    config = logic.config
    heard = logic.last_gcs_heartbeat_wall_s
    if (
        config.gcs_failsafe_action != "none"
        and heard is not None
        and not logic.failsafe_active
        and logic.clock() - heard > config.gcs_failsafe_timeout_s
    ):
        logic.failsafe_active = True
        logic.say(Severity.CRITICAL, "GCS Failsafe")
        if logic.landed:
            logic.disarm("GCS Failsafe: Disarming")
            return
        if config.gcs_failsafe_action == "land":
            logic._enter(CopterMode.LAND)
        elif logic.mode not in (CopterMode.RTL, CopterMode.LAND):
            logic._enter(CopterMode.RTL)
    breach = fence_breach(logic)
    if breach is None:
        logic.fence_breached = None
    elif breach != logic.fence_breached and not logic.landed:
        logic.fence_breached = breach
        logic.say(Severity.CRITICAL, f"Fence Breached: {breach}")
        action = FENCE_ACTIONS[config.fence_action]
        if action is not None and logic.mode not in (CopterMode.RTL, CopterMode.LAND):
            logic._enter(CopterMode[action])
    level = logic.battery.check(config, logic.sim.t_ns * 1e-9)
    if level > logic.battery_level_acted:
        logic.battery_level_acted = level
        code = config.battery_critical_action if level is BatteryLevel.CRITICAL else config.battery_low_action
        logic.say(Severity.CRITICAL, f"Battery {level.name.lower()} {logic.battery.voltage_v:.2f}V")
        action = BATTERY_ACTIONS[code]
        if action == "DISARM":
            logic.disarm("Battery failsafe: Disarming", force=True)
        elif action is not None and logic.landed:
            logic.disarm("Battery failsafe: Disarming")
        elif action == "LAND" and logic.mode is not CopterMode.LAND:
            logic._enter(CopterMode.LAND)
        elif action == "RTL" and logic.mode not in (CopterMode.RTL, CopterMode.LAND):
            logic._enter(CopterMode.RTL)

"""ArduCopter's parameters that the simulated autopilot honours: names, units, defaults and ranges.

Each :class:`ParamSpec` ties one ArduCopter parameter to a field of
:class:`sim.autopilot.config.AutopilotConfig` (the config keeps SI units; the parameter keeps ArduPilot's,
e.g. WPNAV_SPEED in cm/s for ``wp_speed_mps``). Ranges are ArduCopter 4.x's documented ranges (where the
simulation's own limits are tighter, the tighter one is given and its reason noted). Defaults are the
config's, which are ArduCopter's except where noted in :mod:`sim.autopilot.config`.
"""

from __future__ import annotations

from dataclasses import dataclass

# MAV_PARAM_TYPE: what ArduPilot declares each parameter as (values travel as floats, C-cast encoding).
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9


@dataclass(frozen=True)
class ParamSpec:
    """One ArduCopter parameter backed by a config field.

    Attributes:
        name: ArduPilot's name (at most 16 characters).
        field: the AutopilotConfig field.
        scale: parameter value = field value * scale (e.g. 100 from m/s to cm/s).
        minimum, maximum: accepted range in the parameter's unit (inclusive).
        units: the parameter's unit as ArduPilot documents it ("" for enums and bitmasks).
        param_type: MAV_PARAM_TYPE declared in PARAM_VALUE.
    """

    name: str
    field: str
    scale: float
    minimum: float
    maximum: float
    units: str
    param_type: int = REAL32

    def to_param(self, field_value) -> float:
        """The parameter's value for a config field value."""
        if self.field == "gcs_failsafe_action":
            return float(FS_GCS_CODES[field_value])
        return float(field_value) * self.scale

    def to_field(self, param_value: float, current):
        """The config field value for a parameter value (the range is checked by the caller)."""
        if self.field == "gcs_failsafe_action":
            return FS_GCS_ACTIONS[round(param_value)]
        if isinstance(current, bool):
            return bool(round(param_value))
        if isinstance(current, int):
            return round(param_value / self.scale)
        return param_value / self.scale


# FS_GCS_ENABLE codes the simulation implements (ArduCopter: 1 RTL, 5 LAND; 2-4 are RTL variants).
FS_GCS_ACTIONS = {0: "none", 1: "rtl", 2: "rtl", 3: "rtl", 4: "rtl", 5: "land"}
FS_GCS_CODES = {"none": 0, "rtl": 1, "land": 5}

SPECS = (
    ParamSpec("SYSID_THISMAV", "system_id", 1.0, 1, 255, "", INT16),
    ParamSpec("WPNAV_SPEED", "wp_speed_mps", 100.0, 20, 2000, "cm/s"),
    ParamSpec("WPNAV_SPEED_UP", "wp_speed_up_mps", 100.0, 10, 1000, "cm/s"),
    ParamSpec("WPNAV_SPEED_DN", "wp_speed_down_mps", 100.0, 10, 500, "cm/s"),
    ParamSpec("WPNAV_ACCEL", "wp_accel_mps2", 100.0, 50, 500, "cm/s/s"),
    ParamSpec("WPNAV_RADIUS", "wp_radius_m", 100.0, 5, 1000, "cm"),
    ParamSpec("WP_YAW_BEHAVIOR", "wp_yaw_behavior", 1.0, 0, 3, "", INT8),
    ParamSpec("RTL_ALT", "rtl_alt_m", 100.0, 200, 300000, "cm"),
    ParamSpec("RTL_SPEED", "rtl_speed_mps", 100.0, 0, 2000, "cm/s"),
    ParamSpec("LAND_SPEED", "land_speed_mps", 100.0, 30, 100, "cm/s"),  # the config caps it at 1 m/s
    ParamSpec("LAND_SPEED_HIGH", "land_speed_high_mps", 100.0, 1, 2500, "cm/s"),  # 0 (= SPEED_DN) not kept
    ParamSpec("LAND_ALT_LOW", "land_alt_low_m", 100.0, 100, 10000, "cm"),
    ParamSpec("LOIT_SPEED", "loiter_speed_mps", 100.0, 20, 3500, "cm/s"),
    ParamSpec("DISARM_DELAY", "disarm_delay_s", 1.0, 0, 127, "s", INT8),
    ParamSpec("ARMING_CHECK", "arming_check", 1.0, 0, 2**31 - 1, "", INT32),
    ParamSpec("FS_GCS_ENABLE", "gcs_failsafe_action", 1.0, 0, 5, "", INT8),
    ParamSpec("FS_GCS_TIMEOUT", "gcs_failsafe_timeout_s", 1.0, 2, 120, "s"),
    ParamSpec("FS_THR_ENABLE", "throttle_failsafe", 1.0, 0, 7, "", INT8),
    ParamSpec("RC_OVERRIDE_TIME", "rc_override_timeout_s", 1.0, 0, 120, "s"),
    ParamSpec("THR_DZ", "throttle_deadzone_pwm", 1.0, 0, 300, "PWM", INT16),
    ParamSpec("FENCE_ENABLE", "fence_enabled", 1.0, 0, 1, "", INT8),
    ParamSpec("FENCE_TYPE", "fence_type", 1.0, 0, 15, "", INT8),
    ParamSpec("FENCE_ACTION", "fence_action", 1.0, 0, 5, "", INT8),
    ParamSpec("FENCE_RADIUS", "fence_radius_m", 1.0, 30, 10000, "m"),
    ParamSpec("FENCE_ALT_MAX", "fence_alt_max_m", 1.0, 10, 1000, "m"),
    ParamSpec("BATT_CAPACITY", "battery_capacity_mah", 1.0, 1, 1000000, "mAh", INT32),
    ParamSpec("BATT_LOW_VOLT", "battery_low_volt", 1.0, 0, 100, "V"),
    ParamSpec("BATT_CRT_VOLT", "battery_critical_volt", 1.0, 0, 100, "V"),
    ParamSpec("BATT_LOW_MAH", "battery_low_mah", 1.0, 0, 1000000, "mAh"),
    ParamSpec("BATT_CRT_MAH", "battery_critical_mah", 1.0, 0, 1000000, "mAh"),
    ParamSpec("BATT_FS_LOW_ACT", "battery_low_action", 1.0, 0, 5, "", INT8),
    ParamSpec("BATT_FS_CRT_ACT", "battery_critical_action", 1.0, 0, 5, "", INT8),
    ParamSpec("BATT_LOW_TIMER", "battery_low_timer_s", 1.0, 0, 120, "s", INT8),
)
BY_NAME = {spec.name: spec for spec in SPECS}

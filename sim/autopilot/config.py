"""The simulated ArduCopter's settings: identity, modes' speeds and heights, failsafes, fence, signing, rates.

The behaviour each setting steers is described in :mod:`sim.autopilot.modes`; ArduPilot's parameter is
named in brackets where there is one.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class AutopilotConfig(BaseModel):
    """Behaviour of the simulated ArduCopter (ArduPilot parameter in brackets where there is one).

    Attributes:
        system_id, component_id: MAVLink identity of the vehicle [SYSID_THISMAV].
        rtl_alt_m: RTL return height above home, m [RTL_ALT].
        land_speed_mps: final descent speed, m/s [LAND_SPEED].
        land_speed_high_mps: descent speed above ``land_alt_low_m``, m/s [LAND_SPEED_HIGH].
        land_alt_low_m: height above ground where the final descent begins, m [LAND_ALT_LOW].
        wp_radius_m: waypoint acceptance radius (AUTO, RTL), m [WPNAV_RADIUS].
        wp_speed_mps: horizontal speed to waypoints and GUIDED position targets, m/s [WPNAV_SPEED].
        wp_speed_up_mps, wp_speed_down_mps: climb and descent speed to waypoints, m/s [WPNAV_SPEED_UP/DN].
        wp_accel_mps2: horizontal acceleration and braking to waypoints, m/s^2 [WPNAV_ACCEL].
        wp_yaw_behavior: 0 keep the heading, 1 face the next waypoint, 2 as 1 but not in RTL, 3 face along
            the ground course [WP_YAW_BEHAVIOR].
        rtl_speed_mps: RTL return speed; 0 = ``wp_speed_mps``, m/s [RTL_SPEED].
        arming_check: pre-arm checks bitmask; 0 skips them all (ArduCopter's 1 = all) [ARMING_CHECK].
        throttle_failsafe: RC-loss failsafe action code; the simulated transmitter never loses its link, so
            only the value is kept [FS_THR_ENABLE].
        loiter_speed_mps: LOITER speed at full stick, m/s [LOIT_SPEED].
        guided_velocity_timeout_s: a GUIDED velocity target older than this (wall) brakes the vehicle, s.
        disarm_delay_s: landed and idle this long (sim time) -> disarm; 0 disables, s [DISARM_DELAY].
        require_gps: arming needs a 3D GPS fix.
        gcs_failsafe_timeout_s: GCS heartbeat silence (wall) that triggers the failsafe, s [FS_GCS_TIMEOUT].
        gcs_failsafe_action: "rtl", "land" or "none" [FS_GCS_ENABLE].
        rc_override_timeout_s: an RC override expires this long (wall) after its last message, s.
        rc_rest_throttle_pwm: throttle of the idle simulated transmitter in ALT_HOLD/LOITER, PWM.
        throttle_deadzone_pwm: ALT_HOLD/LOITER throttle deadzone around 1500, PWM [THR_DZ].
        fence_enabled: enable the cylinder geofence [FENCE_ENABLE].
        fence_radius_m, fence_alt_max_m: fence radius around home and ceiling above home, m.
        fence_type: bitmask of the fences enforced: 1 ceiling, 2 circle (4 polygon: none stored) [FENCE_TYPE].
        fence_action: 0 report only, 1 RTL (or LAND), 2 LAND, 3 RTL, 4 BRAKE, 5 LAND [FENCE_ACTION].
        battery_capacity_mah: capacity of the simulated battery, mAh [BATT_CAPACITY].
        battery_low_volt, battery_critical_volt: voltage failsafe thresholds (0 disables), V
            [BATT_LOW_VOLT, BATT_CRT_VOLT].
        battery_low_mah, battery_critical_mah: remaining-capacity thresholds (0 disables), mAh
            [BATT_LOW_MAH, BATT_CRT_MAH].
        battery_low_action, battery_critical_action: 0 warn only, 1 LAND, 2 RTL, 3 RTL, 4 LAND, 5 disarm
            [BATT_FS_LOW_ACT, BATT_FS_CRT_ACT].
        battery_low_timer_s: the voltage must stay below a threshold this long (sim time), s [BATT_LOW_TIMER].
        signing_key_hex: 32-byte MAVLink 2 signing key as 64 hex digits; unsigned messages are then refused.
        telemetry_rates_hz: stream name -> rate in simulated Hz.
        sensor_streams: send every IMU sample (HIGHRES_IMU) and every GPS fix (GPS_RAW_INT) as the simulator
            produces them, instead of the "imu" and "gps" rate timers (a companion computer's VIO needs
            them all).
    """

    model_config = ConfigDict(extra="forbid")

    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(1, ge=1, le=255)
    rtl_alt_m: float = Field(15.0, gt=0.0)
    land_speed_mps: float = Field(0.5, gt=0.0, le=1.0)
    land_speed_high_mps: float = Field(1.5, gt=0.0)
    land_alt_low_m: float = Field(10.0, ge=0.0)
    wp_radius_m: float = Field(2.0, gt=0.0)
    wp_speed_mps: float = Field(5.0, gt=0.0)
    wp_speed_up_mps: float = Field(2.5, gt=0.0)
    wp_speed_down_mps: float = Field(1.5, gt=0.0)
    wp_accel_mps2: float = Field(2.5, gt=0.0)
    wp_yaw_behavior: int = Field(2, ge=0, le=3)
    rtl_speed_mps: float = Field(0.0, ge=0.0)
    arming_check: int = Field(1, ge=0)
    throttle_failsafe: int = Field(1, ge=0, le=7)
    loiter_speed_mps: float = Field(5.0, gt=0.0)
    guided_velocity_timeout_s: float = Field(3.0, gt=0.0)
    disarm_delay_s: float = Field(10.0, ge=0.0)
    require_gps: bool = True
    gcs_failsafe_timeout_s: float = Field(5.0, gt=0.0)
    gcs_failsafe_action: str = Field("rtl", pattern="^(rtl|land|none)$")
    rc_override_timeout_s: float = Field(3.0, gt=0.0)
    rc_rest_throttle_pwm: float = Field(1500.0, ge=1000.0, le=2000.0)
    throttle_deadzone_pwm: float = Field(100.0, ge=0.0, lt=500.0)
    fence_enabled: bool = False
    fence_radius_m: float = Field(300.0, gt=0.0)
    fence_alt_max_m: float = Field(100.0, gt=0.0)
    fence_type: int = Field(7, ge=0, le=15)
    fence_action: int = Field(1, ge=0, le=5)
    battery_capacity_mah: float = Field(3300.0, gt=0.0)
    battery_low_volt: float = Field(10.5, ge=0.0)
    battery_critical_volt: float = Field(0.0, ge=0.0)
    battery_low_mah: float = Field(0.0, ge=0.0)
    battery_critical_mah: float = Field(0.0, ge=0.0)
    battery_low_action: int = Field(0, ge=0, le=5)
    battery_critical_action: int = Field(0, ge=0, le=5)
    battery_low_timer_s: float = Field(10.0, ge=0.0)
    signing_key_hex: str | None = Field(None, pattern="^[0-9a-fA-F]{64}$")
    telemetry_rates_hz: dict[str, float] = Field(
        default_factory=lambda: {
            "heartbeat": 1.0,
            "sys_status": 1.0,
            "attitude": 10.0,
            "position": 10.0,
            "gps": 5.0,
            "imu": 25.0,
            "rc": 2.0,
            "extended": 1.0,
        }
    )
    sensor_streams: bool = False

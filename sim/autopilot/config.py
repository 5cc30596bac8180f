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

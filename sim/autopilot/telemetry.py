"""Telemetry streams of the simulated autopilot (a mixin of :class:`sim.autopilot.server.SimAutopilot`).

Rates are in simulated time (``AutopilotConfig.telemetry_rates_hz``). Position and attitude are the
simulator's ground truth re-expressed in NED / FRD with :mod:`mapping.frames`; GPS_RAW_INT and HIGHRES_IMU
carry the simulated sensors.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mapping.frames import enu_to_ned, flu_to_frd, rotation_enu_flu_to_ned_frd, rpy_from_rotation
from sim.autopilot.connection import mavlink
from sim.autopilot.modes import CopterMode

GPS_FIX_MAX_AGE_NS = 1_000_000_000  # an older fix is no fix (GPS_RAW_INT fix_type 1, no GUIDED, no arming)


class TelemetryMixin:
    """HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD, GPS_RAW_INT,
    HIGHRES_IMU, RC_CHANNELS, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT, AUTOPILOT_VERSION."""

    def _telemetry(self, name: str) -> None:
        s = self.sim.state
        t_ms = self.sim.t_ns // 1_000_000 & 0xFFFFFFFF
        logic = self.logic
        if name == "heartbeat":
            self._send_heartbeat(self._heartbeat_fields())
        elif name == "sys_status":
            self._send_sys_status()
        elif name == "attitude":
            roll, pitch, yaw = rpy_from_rotation(rotation_enu_flu_to_ned_frd(s.R_world_body))
            rates = flu_to_frd(s.angular_velocity_body_radps)
            self._send(
                "ATTITUDE",
                time_boot_ms=t_ms,
                roll=roll,
                pitch=pitch,
                yaw=yaw,
                rollspeed=rates[0],
                pitchspeed=rates[1],
                yawspeed=rates[2],
            )
        elif name == "position":
            p_ned, v_ned = enu_to_ned(s.position_world_m), enu_to_ned(s.velocity_world_mps)
            self._send(
                "LOCAL_POSITION_NED",
                time_boot_ms=t_ms,
                x=p_ned[0],
                y=p_ned[1],
                z=p_ned[2],
                vx=v_ned[0],
                vy=v_ned[1],
                vz=v_ned[2],
            )
            lat, lon, alt = self.sim.tangent_plane.to_wgs84(s.position_world_m)
            heading_deg = (
                math.degrees(rpy_from_rotation(rotation_enu_flu_to_ned_frd(s.R_world_body))[2]) % 360.0
            )
            self._send(
                "GLOBAL_POSITION_INT",
                time_boot_ms=t_ms,
                lat=round(lat * 1e7),
                lon=round(lon * 1e7),
                alt=round(alt * 1e3),
                relative_alt=round(logic.height_above_home_m * 1e3),
                vx=round(v_ned[0] * 100),
                vy=round(v_ned[1] * 100),
                vz=round(v_ned[2] * 100),
                hdg=round(heading_deg * 100) % 36000,
            )
            thrust = 100.0 * s.thrust_n / self.sim.quadrotor.max_thrust_n
            self._send(
                "VFR_HUD",
                airspeed=float(np.hypot(*v_ned[:2])),
                groundspeed=float(np.hypot(*v_ned[:2])),
                heading=round(heading_deg) % 360,
                throttle=round(thrust),
                alt=float(alt),
                climb=float(-v_ned[2]),
            )
        elif name == "gps":
            self._send_gps(self.last_gps)
        elif name == "imu" and self.last_imu is not None:
            self._send_imu(self.last_imu)
        elif name == "rc":
            overrides = logic.active_overrides()
            values = [round(logic.rc_value(c, overrides)) for c in range(1, 19)]
            self._send(
                "RC_CHANNELS",
                time_boot_ms=t_ms,
                chancount=8,
                **{f"chan{i + 1}_raw": v for i, v in enumerate(values)},
                rssi=255,
            )
        elif name == "extended":
            if logic.landed:
                landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif logic.mode is CopterMode.LAND or (
                logic.mode is CopterMode.RTL and logic._rtl_phase == "land"
            ):
                landed_state = mavlink.MAV_LANDED_STATE_LANDING
            else:
                landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
            self._send("EXTENDED_SYS_STATE", vtol_state=0, landed_state=landed_state)
            self._send_home()
            self.mission.send_current(logic)

    def _heartbeat_fields(self) -> dict:
        """The HEARTBEAT of the vehicle's state now (mode, armed, failsafe)."""
        logic = self.logic
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if logic.mode in (
            CopterMode.GUIDED,
            CopterMode.AUTO,
            CopterMode.RTL,
            CopterMode.LAND,
            CopterMode.LOITER,
        ):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if logic.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if logic.armed else mavlink.MAV_STATE_STANDBY
        if logic.failsafe_active:
            status = mavlink.MAV_STATE_CRITICAL
        return {
            "type": mavlink.MAV_TYPE_QUADROTOR,
            "autopilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            "base_mode": base,
            "custom_mode": int(logic.mode),
            "system_status": status,
            "mavlink_version": 3,
        }

    def _send_heartbeat(self, fields: dict) -> None:
        self._heartbeat_wall_s = time.monotonic()
        self._last_heartbeat = fields
        self._send("HEARTBEAT", **fields)

    def _send_sys_status(self) -> None:
        """SYS_STATUS with ArduCopter's sensor flags (fence, pre-arm) and the battery; then BATTERY_STATUS.

        The geofence bit is present always, enabled with FENCE_ENABLE and healthy while not breached (a
        ground station reads "fence breach" from enabled and not healthy); the pre-arm bit is healthy when
        the vehicle would arm now.
        """
        logic, battery = self.logic, self.logic.battery
        sensors = 0b1111 | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        present = sensors | mavlink.MAV_SYS_STATUS_GEOFENCE | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        present |= mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        enabled = present if logic.config.fence_enabled else present & ~mavlink.MAV_SYS_STATUS_GEOFENCE
        health = present
        if not logic.gps_ok:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if logic.fence_breached is not None:
            health &= ~mavlink.MAV_SYS_STATUS_GEOFENCE
        if logic.prearm_failures():
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if battery.level:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        remaining = round(100 * battery.remaining_fraction)
        self._send(
            "SYS_STATUS",
            onboard_control_sensors_present=present,
            onboard_control_sensors_enabled=enabled,
            onboard_control_sensors_health=health,
            load=100,
            voltage_battery=round(battery.voltage_v * 1000),
            current_battery=round(battery.current_a * 100),
            battery_remaining=remaining,
            drop_rate_comm=0,
            errors_comm=self.counters["bad_data"] & 0xFFFF,
            errors_count1=0,
            errors_count2=0,
            errors_count3=0,
            errors_count4=0,
        )
        cell_mv = round(battery.voltage_v * 1000 / 3)
        self._send(
            "BATTERY_STATUS",
            id=0,
            battery_function=mavlink.MAV_BATTERY_FUNCTION_ALL,
            type=mavlink.MAV_BATTERY_TYPE_LIPO,
            temperature=32767,
            voltages=[cell_mv] * 3 + [65535] * 7,
            current_battery=round(battery.current_a * 100),
            current_consumed=round(battery.consumed_mah),
            energy_consumed=-1,
            battery_remaining=remaining,
            charge_state=mavlink.MAV_BATTERY_CHARGE_STATE_OK + int(battery.level),
        )

    def _send_imu(self, sample) -> None:
        """HIGHRES_IMU of one simulated IMU sample (body FRD, SI units, ``time_usec`` in simulated time)."""
        accel = flu_to_frd(sample.specific_force_body_mps2)
        gyro = flu_to_frd(sample.angular_velocity_body_radps)
        self._send(
            "HIGHRES_IMU",
            time_usec=sample.t_ns // 1000,
            xacc=accel[0],
            yacc=accel[1],
            zacc=accel[2],
            xgyro=gyro[0],
            ygyro=gyro[1],
            zgyro=gyro[2],
            xmag=0.0,
            ymag=0.0,
            zmag=0.0,
            abs_pressure=0.0,
            diff_pressure=0.0,
            pressure_alt=0.0,
            temperature=20.0,
            fields_updated=0b111111,
            id=0,
        )

    def _send_gps(self, fix) -> None:
        """GPS_RAW_INT of a simulated fix (None: no fix yet), with the MAVLink 2 accuracy extensions."""
        if fix is None:
            self._send(
                "GPS_RAW_INT",
                time_usec=self.sim.t_ns // 1000,
                fix_type=1,
                lat=0,
                lon=0,
                alt=0,
                eph=65535,
                epv=65535,
                vel=65535,
                cog=65535,
                satellites_visible=0,
            )
            return
        v = fix.velocity_enu_mps if fix.velocity_enu_mps is not None else np.zeros(3)
        cog = (math.degrees(math.atan2(v[0], v[1])) % 360.0) * 100
        self._send(
            "GPS_RAW_INT",
            time_usec=fix.t_ns // 1000,
            fix_type=3 if self.sim.t_ns - fix.t_ns < GPS_FIX_MAX_AGE_NS else 1,
            lat=round(fix.latitude_deg * 1e7),
            lon=round(fix.longitude_deg * 1e7),
            alt=round(fix.altitude_m * 1e3),
            eph=min(round(fix.horizontal_accuracy_m * 100), 65534),
            epv=min(round(fix.vertical_accuracy_m * 100), 65534),
            vel=round(float(np.hypot(v[0], v[1])) * 100),
            cog=round(cog) % 36000,
            satellites_visible=min(fix.num_satellites or 12, 255),
            # MAVLink 2 extensions: the receiver's 1-sigma accuracies (mm, mm/s); the sim's altitude is
            # above the WGS84 ellipsoid, so ``alt`` and ``alt_ellipsoid`` carry the same value.
            alt_ellipsoid=round(fix.altitude_m * 1e3),
            h_acc=round(fix.horizontal_accuracy_m * 1e3),
            v_acc=round(fix.vertical_accuracy_m * 1e3),
            vel_acc=round(self.sim.scenario.gps.velocity_sigma_mps * 1e3),
            hdg_acc=0,
        )

    def _send_home(self) -> None:
        home = self.logic.home_world_m
        lat, lon, alt = self.sim.tangent_plane.to_wgs84(home)
        ned = enu_to_ned(home)
        self._send(
            "HOME_POSITION",
            latitude=round(lat * 1e7),
            longitude=round(lon * 1e7),
            altitude=round(alt * 1e3),
            x=ned[0],
            y=ned[1],
            z=ned[2],
            q=[1.0, 0.0, 0.0, 0.0],
            approach_x=0.0,
            approach_y=0.0,
            approach_z=0.0,
        )

    # -------------------------------------------------------------------------------------- receive
    def _send_version(self) -> None:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        )
        self._send(
            "AUTOPILOT_VERSION",
            capabilities=caps,
            flight_sw_version=0x04050000,
            middleware_sw_version=0,
            os_sw_version=0,
            board_version=0,
            flight_custom_version=[0] * 8,
            middleware_custom_version=[0] * 8,
            os_custom_version=[0] * 8,
            vendor_id=0,
            product_id=0,
            uid=self.config.system_id,
        )

"""A pymavlink client for an ArduCopter vehicle (real, ArduPilot SITL, or :mod:`sim.autopilot.server`).

``Vehicle.connect("tcp:127.0.0.1:5760")`` waits for the vehicle's heartbeat and keeps the link alive: a
receiver thread keeps the latest telemetry of that vehicle (messages from other system ids are ignored), a
1 Hz GCS heartbeat goes out, and the vehicle's heartbeat is watched for loss. Commands are COMMAND_LONG with
retries until COMMAND_ACK; every wait has a deadline and raises :class:`VehicleTimeoutError` saying what
did not answer. Arming failures raise :class:`ArmingError` with the vehicle's ``PreArm:`` texts.

Frames: the API speaks Sylvan's world ENU / body FLU (``*_enu_*`` names); MAVLink's LOCAL_NED / FRD appear
only inside this module, converted with :mod:`mapping.frames`. The local NED origin is the vehicle's EKF
origin; altitudes called ``relative`` are above home (ArduPilot: where it armed).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from mapping.frames import (
    enu_to_ned,
    flu_to_frd,
    ned_to_enu,
    quat_wxyz_from_rotation,
    rotation_from_rpy,
    rotation_ned_frd_to_enu_flu,
    transform_enu_flu_to_ned_frd,
    yaw_enu_to_ned,
)
from mapping.messages import ImuSample, NavState
from mission.vehicle.connection import (
    ArmingError,
    CommandRejectedError,
    Link,
    VehicleError,
    VehicleLinkError,
    VehicleTimeoutError,
    command_name,
    mavlink,
    mavutil,
    open_link,
    result_name,
)
from mission.vehicle.mission_transfer import MissionItem, MissionTransfer
from mission.vehicle.sensors import imu_from_highres, imu_from_raw

__all__ = [
    "ArmingError",
    "CommandRejectedError",
    "MissionItem",
    "Telemetry",
    "Vehicle",
    "VehicleError",
    "VehicleLinkError",
    "VehicleTimeoutError",
    "COPTER_MODES",
]

log = logging.getLogger(__name__)

COPTER_MODES = {name: number for number, name in mavutil.mode_mapping_acm.items()}
UINT16_MAX = 65535
ARMING_FORCE_MAGIC = 21196
_IGNORE_POSITION = 0b111
_IGNORE_VELOCITY = 0b111_000
_IGNORE_ACCEL = 0b111_000_000
MASK_POSITION_ONLY = (  # use x y z and yaw; ignore velocity, acceleration, yaw rate
    _IGNORE_VELOCITY | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
MASK_VELOCITY_ONLY = (  # use vx vy vz and yaw rate; ignore position, acceleration, yaw
    _IGNORE_POSITION | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
MASK_VELOCITY_YAW = (  # use vx vy vz and yaw; ignore position, acceleration, yaw rate
    _IGNORE_POSITION | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


@dataclass(frozen=True)
class Telemetry:
    """A snapshot of the vehicle's latest telemetry (None where that message has not arrived).

    Attributes:
        mode: flight mode name (ArduCopter), armed: motors armed.
        position_enu_m, velocity_enu_mps: LOCAL_POSITION_NED re-expressed in world ENU.
        R_world_body: ATTITUDE as the rotation of the FLU body in ENU.
        roll_rad, pitch_rad, yaw_rad: ATTITUDE as sent (FRD body in NED).
        latitude_deg, longitude_deg, altitude_m: GLOBAL_POSITION_INT (altitude above mean sea level).
        relative_altitude_m: GLOBAL_POSITION_INT.relative_alt, above home.
        gps_fix_type, satellites: GPS_RAW_INT.
        battery_voltage_v: SYS_STATUS.
        landed_state: EXTENDED_SYS_STATE (MAV_LANDED_STATE value).
    """

    mode: str | None
    armed: bool
    position_enu_m: np.ndarray | None
    velocity_enu_mps: np.ndarray | None
    R_world_body: np.ndarray | None
    roll_rad: float | None
    pitch_rad: float | None
    yaw_rad: float | None
    latitude_deg: float | None
    longitude_deg: float | None
    altitude_m: float | None
    relative_altitude_m: float | None
    gps_fix_type: int | None
    satellites: int | None
    battery_voltage_v: float | None
    landed_state: int | None


class Vehicle:
    """A connected ArduCopter vehicle. Build with :meth:`connect`; ``with`` closes the link.

    Args:
        link: the running :class:`mission.vehicle.connection.Link`.
        target_system, target_component: the vehicle's MAVLink identity.
        heartbeat_timeout_s: vehicle heartbeat silence after which the link counts as lost.
    """

    def __init__(
        self, conn, target_system: int | None, target_component: int, heartbeat_timeout_s: float
    ) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._cond = threading.Condition()
        self._latest: dict[str, object] = {}
        self._received_wall_s: dict[str, float] = {}
        self._acks: dict[int, list] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=200)
        self._mission_queue: queue.Queue = queue.Queue()
        self._subscribers: list[tuple[frozenset[str], queue.Queue]] = []
        self.ignored_other_system = 0
        self._source_system = conn.mav.srcSystem
        self.link = Link(conn, self._on_message)
        self.mission = MissionTransfer(self)

    # ------------------------------------------------------------------------------------- connect
    @classmethod
    def connect(
        cls,
        url: str,
        timeout_s: float = 10.0,
        target_system: int | None = None,
        source_system: int = 255,
        source_component: int = 190,
        heartbeat_timeout_s: float = 3.0,
        signing_key: bytes | None = None,
        baud: int = 57600,
    ) -> Vehicle:
        """Opens ``url`` and waits for a vehicle heartbeat (of ``target_system`` when given).

        Raises:
            VehicleLinkError: the URL cannot be opened (port in use, refused, no such device).
            VehicleTimeoutError: no vehicle heartbeat within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:  # a TCP vehicle that is still starting refuses: retry until the deadline
            try:
                conn = open_link(url, source_system, source_component, baud)
                break
            except VehicleLinkError as error:
                if "refused" not in str(error).lower() or time.monotonic() + 0.5 > deadline:
                    raise
                time.sleep(0.5)
        if signing_key is not None:
            if len(signing_key) != 32:
                conn.close()
                raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
            conn.setup_signing(bytes(signing_key), sign_outgoing=True, allow_unsigned_callback=None)
        vehicle = cls(conn, target_system, 1, heartbeat_timeout_s)
        try:
            vehicle._wait(
                lambda: "HEARTBEAT" in vehicle._latest,
                max(deadline - time.monotonic(), 0.1),
                f"HEARTBEAT from a vehicle on {url}",
            )
        except VehicleError:
            vehicle.close()
            raise
        log.info("connected to system %d on %s (mode %s)", vehicle.target_system, url, vehicle.mode)
        return vehicle

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> Vehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------- receive
    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        source = msg.get_srcSystem()
        if self.target_system is None:
            if (
                kind != "HEARTBEAT"
                or msg.type == mavlink.MAV_TYPE_GCS
                or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
            ):
                return
            self.target_system, self.target_component = source, msg.get_srcComponent()
        if source != self.target_system:
            self.ignored_other_system += 1
            return
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            return  # another ground station borrowing the system id
        target = getattr(msg, "target_system", 0)
        if target not in (0, self._source_system):
            return  # addressed to another ground station
        now = time.monotonic()
        with self._cond:
            if kind == "COMMAND_ACK":
                entry = self._acks.setdefault(msg.command, [None, 0])
                entry[0], entry[1] = msg.result, entry[1] + 1
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._statustexts.append((now, msg.severity, text.rstrip("\x00")))
                log.info("vehicle: %s", text)
            elif kind.startswith("MISSION_") and kind not in ("MISSION_CURRENT", "MISSION_ITEM_REACHED"):
                self._mission_queue.put(msg)
            for kinds, subscriber in self._subscribers:
                if kind in kinds:
                    try:
                        subscriber.put_nowait(msg)
                    except queue.Full:
                        self.link.counters["subscriber_overflow"] += 1
            self._latest[kind] = msg
            self._received_wall_s[kind] = now
            self._cond.notify_all()

    def _wait(self, predicate, timeout_s: float, what: str):
        """Waits until ``predicate()`` is truthy; raises naming ``what`` at the deadline or on link loss."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                now = time.monotonic()
                if now >= deadline:
                    who = f"system {self.target_system}" if self.target_system is not None else "the vehicle"
                    raise VehicleTimeoutError(f"no {what} from {who} within {timeout_s:.1f} s")
                age = self.heartbeat_age_s
                if age is not None and age > self.heartbeat_timeout_s:
                    raise VehicleLinkError(
                        f"heartbeat of system {self.target_system} lost ({age:.1f} s silent) "
                        f"while waiting for {what}"
                    )
                self._cond.wait(min(0.1, deadline - now))

    def subscribe(self, *kinds: str, maxsize: int = 100_000) -> queue.Queue:
        """A queue that receives every message of these types from the vehicle, in arrival order.

        Unlike :meth:`message`, which keeps only the latest, nothing is skipped (a VIO needs every
        HIGHRES_IMU). A full queue drops new messages and counts them in ``link.counters``.
        """
        subscriber: queue.Queue = queue.Queue(maxsize)
        with self._cond:
            self._subscribers.append((frozenset(kinds), subscriber))
        return subscriber

    def message(self, name: str):
        """The latest message of that type from the vehicle, or None."""
        with self._cond:
            return self._latest.get(name)

    def wait_message(self, name: str, timeout_s: float = 3.0, newer_than_s: float | None = None):
        """Waits for a message of type ``name`` received after wall time ``newer_than_s`` (default: now)."""
        since = time.monotonic() if newer_than_s is None else newer_than_s
        self._wait(lambda: self._received_wall_s.get(name, -1.0) > since, timeout_s, name)
        return self.message(name)

    # ------------------------------------------------------------------------------------ state
    @property
    def heartbeat_age_s(self) -> float | None:
        """Wall seconds since the vehicle's last heartbeat (None before the first)."""
        t = self._received_wall_s.get("HEARTBEAT")
        return None if t is None else time.monotonic() - t

    @property
    def link_ok(self) -> bool:
        age = self.heartbeat_age_s
        return age is not None and age <= self.heartbeat_timeout_s

    @property
    def mode(self) -> str | None:
        hb = self.message("HEARTBEAT")
        return None if hb is None else mavutil.mode_mapping_acm.get(hb.custom_mode, f"MODE{hb.custom_mode}")

    @property
    def armed(self) -> bool:
        hb = self.message("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def statustexts(self, since_s: float = 0.0) -> list[str]:
        """STATUSTEXT lines received after wall time ``since_s`` (time.monotonic)."""
        with self._cond:
            return [text for t, _, text in self._statustexts if t >= since_s]

    def set_gcs_heartbeat(self, enabled: bool) -> None:
        """Starts or stops our GCS heartbeat (stopping it exercises the vehicle's GCS failsafe)."""
        self.link.heartbeat_enabled = enabled

    def telemetry(self) -> Telemetry:
        """A snapshot of the latest telemetry, converted to Sylvan's frames and SI units."""
        m = self.message
        local, att, glob, gps, sys, ext = (
            m("LOCAL_POSITION_NED"),
            m("ATTITUDE"),
            m("GLOBAL_POSITION_INT"),
            m("GPS_RAW_INT"),
            m("SYS_STATUS"),
            m("EXTENDED_SYS_STATE"),
        )
        R = (
            None
            if att is None
            else rotation_ned_frd_to_enu_flu(rotation_from_rpy(att.roll, att.pitch, att.yaw))
        )
        return Telemetry(
            mode=self.mode,
            armed=self.armed,
            position_enu_m=None if local is None else ned_to_enu([local.x, local.y, local.z]),
            velocity_enu_mps=None if local is None else ned_to_enu([local.vx, local.vy, local.vz]),
            R_world_body=R,
            roll_rad=None if att is None else att.roll,
            pitch_rad=None if att is None else att.pitch,
            yaw_rad=None if att is None else att.yaw,
            latitude_deg=None if glob is None else glob.lat * 1e-7,
            longitude_deg=None if glob is None else glob.lon * 1e-7,
            altitude_m=None if glob is None else glob.alt * 1e-3,
            relative_altitude_m=None if glob is None else glob.relative_alt * 1e-3,
            gps_fix_type=None if gps is None else gps.fix_type,
            satellites=None if gps is None else gps.satellites_visible,
            battery_voltage_v=None if sys is None else sys.voltage_battery * 1e-3,
            landed_state=None if ext is None else ext.landed_state,
        )

    def imu_sample(self) -> ImuSample | None:
        """The latest HIGHRES_IMU (or RAW_IMU, scaled) as an :class:`ImuSample` in body FLU, SI units."""
        hi = self.message("HIGHRES_IMU")
        if hi is not None:
            return imu_from_highres(hi)
        raw = self.message("RAW_IMU")
        return None if raw is None else imu_from_raw(raw)

    # ------------------------------------------------------------------------------------ commands
    def command_long(
        self, command: int, params: list[float] | tuple = (), timeout_s: float = 1.0, retries: int = 3
    ) -> int:
        """Sends COMMAND_LONG until its COMMAND_ACK arrives (``retries`` tries, ``confirmation`` counting up).

        Returns:
            the MAV_RESULT value of the ack.

        Raises:
            VehicleTimeoutError: no ack after all tries.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        with self._cond:
            seen = self._acks.get(command, [None, 0])[1]
        for attempt in range(max(1, retries)):
            self.link.send(
                "COMMAND_LONG",
                target_system=self.target_system,
                target_component=self.target_component,
                command=command,
                confirmation=attempt,
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                param5=p[4],
                param6=p[5],
                param7=p[6],
            )

            def answered():
                entry = self._acks.get(command)
                return entry is not None and entry[1] > seen and entry[0] != mavlink.MAV_RESULT_IN_PROGRESS

            try:
                self._wait(answered, timeout_s, f"COMMAND_ACK for {command_name(command)}")
                with self._cond:
                    return self._acks[command][0]
            except VehicleTimeoutError:
                log.debug("%s: no ack (try %d of %d)", command_name(command), attempt + 1, retries)
        raise VehicleTimeoutError(
            f"no COMMAND_ACK for {command_name(command)} from system {self.target_system} "
            f"after {retries} tries of {timeout_s:.1f} s"
        )

    def _command_ok(self, command: int, params=(), timeout_s: float = 1.0, retries: int = 3) -> None:
        since = time.monotonic()
        result = self.command_long(command, params, timeout_s, retries)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            time.sleep(0.1)  # STATUSTEXT explaining a refusal may trail the ack
            raise CommandRejectedError(command_name(command), result_name(result), self.statustexts(since))

    def set_mode(self, mode: str, timeout_s: float = 3.0) -> None:
        """Changes the flight mode (ArduCopter name, e.g. ``"GUIDED"``); waits until the heartbeat shows it.

        Raises:
            ValueError: not an ArduCopter mode name.
            CommandRejectedError: the vehicle refused (unsupported mode, no GPS, ...).
        """
        if mode not in COPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {mode!r}; known: {', '.join(sorted(COPTER_MODES))}")
        number = COPTER_MODES[mode]
        self._command_ok(mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number])
        self._wait(lambda: self.mode == mode, timeout_s, f"HEARTBEAT in mode {mode}")

    def arm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        """Arms the motors and waits until the heartbeat says armed.

        Raises:
            ArmingError: refused; ``reasons`` holds the vehicle's PreArm/Arm texts.
        """
        since = time.monotonic()
        result = self.command_long(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1, ARMING_FORCE_MAGIC if force else 0]
        )
        if result != mavlink.MAV_RESULT_ACCEPTED:
            time.sleep(0.2)
            reasons = [t for t in self.statustexts(since) if t.startswith(("PreArm", "Arm"))]
            raise ArmingError("MAV_CMD_COMPONENT_ARM_DISARM", result_name(result), reasons)
        self._wait(lambda: self.armed, timeout_s, "armed HEARTBEAT")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        """Disarms (in flight only with ``force``: the motors stop) and waits for the disarmed heartbeat."""
        self._command_ok(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, ARMING_FORCE_MAGIC if force else 0])
        self._wait(lambda: not self.armed, timeout_s, "disarmed HEARTBEAT")

    def takeoff(self, altitude_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (GUIDED, armed); returns on the ack."""
        self._command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, 0, 0, float(altitude_m)])

    def goto_enu(self, position_enu_m, yaw_enu_rad: float | None = None) -> None:
        """GUIDED position target in world ENU (m) relative to the EKF origin; yaw CCW from east (rad)."""
        p = enu_to_ned(np.asarray(position_enu_m, dtype=float))
        mask = MASK_POSITION_ONLY | (
            mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE if yaw_enu_rad is None else 0
        )
        yaw = 0.0 if yaw_enu_rad is None else yaw_enu_to_ned(yaw_enu_rad)
        self._position_target(mask, p, np.zeros(3), yaw, 0.0)

    def set_velocity_enu(
        self, velocity_enu_mps, yaw_rate_enu_radps: float = 0.0, yaw_enu_rad: float | None = None
    ) -> None:
        """GUIDED velocity target in world ENU (m/s); re-send at >= 1 Hz (ArduCopter stops after 3 s).

        Args:
            velocity_enu_mps: world ENU velocity, m/s.
            yaw_rate_enu_radps: heading rate, CCW positive, rad/s (used when ``yaw_enu_rad`` is None).
            yaw_enu_rad: heading target, CCW from east, rad.
        """
        v = enu_to_ned(np.asarray(velocity_enu_mps, dtype=float))
        if yaw_enu_rad is None:
            self._position_target(MASK_VELOCITY_ONLY, np.zeros(3), v, 0.0, -float(yaw_rate_enu_radps))
        else:
            self._position_target(MASK_VELOCITY_YAW, np.zeros(3), v, yaw_enu_to_ned(yaw_enu_rad), 0.0)

    def _position_target(self, mask: int, p_ned, v_ned, yaw: float, yaw_rate: float) -> None:
        hb = self.message("HEARTBEAT")
        t_ms = 0 if hb is None else int(time.monotonic() * 1000) & 0xFFFFFFFF
        self.link.send(
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=t_ms,
            target_system=self.target_system,
            target_component=self.target_component,
            coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED,
            type_mask=mask,
            x=p_ned[0],
            y=p_ned[1],
            z=p_ned[2],
            vx=v_ned[0],
            vy=v_ned[1],
            vz=v_ned[2],
            afx=0,
            afy=0,
            afz=0,
            yaw=yaw,
            yaw_rate=yaw_rate,
        )

    def rc_override(self, channels: dict[int, int | None]) -> None:
        """RC_CHANNELS_OVERRIDE: ``{channel: pwm}`` sets, ``{channel: None}`` releases; others are left alone.

        MAVLink conventions: ch1-8 0 = release, UINT16_MAX = ignore; ch9-18 UINT16_MAX-1 = release.
        """
        values = {}
        for channel in range(1, 19):
            value = UINT16_MAX if channel <= 8 else 0
            if channel in channels:
                pwm = channels[channel]
                if pwm is None:
                    value = 0 if channel <= 8 else UINT16_MAX - 1
                else:
                    if not 800 <= int(pwm) <= 2200:
                        raise ValueError(f"RC channel {channel}: PWM {pwm} outside 800-2200 us")
                    value = int(pwm)
            values[f"chan{channel}_raw"] = value
        bad = set(channels) - set(range(1, 19))
        if bad:
            raise ValueError(f"RC channels must be 1-18, got {sorted(bad)}")
        self.link.send(
            "RC_CHANNELS_OVERRIDE",
            target_system=self.target_system,
            target_component=self.target_component,
            **values,
        )

    def release_rc(self) -> None:
        """Releases every overridden RC channel (1-18)."""
        self.rc_override({channel: None for channel in range(1, 19)})

    def send_odometry(self, nav_state: NavState, quality_percent: int = 100) -> None:
        """Sends a pose estimate (e.g. VIO) as ODOMETRY for GPS-denied flight (EKF3 external navigation).

        The pose goes out as the FRD body in LOCAL_FRD/NED, the velocity in the body FRD frame.
        """
        T_ned_frd = transform_enu_flu_to_ned_frd(nav_state.T_world_body)
        R = T_ned_frd[:3, :3]
        v_body = R.T @ enu_to_ned(nav_state.velocity_world_mps)
        rates = flu_to_frd(nav_state.angular_velocity_body_radps)
        pose_cov = [math.nan] + [0.0] * 20
        if nav_state.covariance is not None:
            c = nav_state.covariance
            pose_cov = [0.0] * 21
            pose_cov[0], pose_cov[6], pose_cov[11] = c[1, 1], c[0, 0], c[2, 2]  # ENU x/y swap to NED
            pose_cov[15], pose_cov[18], pose_cov[20] = c[3, 3], c[4, 4], c[5, 5]
        self.link.send(
            "ODOMETRY",
            time_usec=nav_state.t_ns // 1000,
            frame_id=mavlink.MAV_FRAME_LOCAL_FRD,
            child_frame_id=mavlink.MAV_FRAME_BODY_FRD,
            x=T_ned_frd[0, 3],
            y=T_ned_frd[1, 3],
            z=T_ned_frd[2, 3],
            q=quat_wxyz_from_rotation(R).tolist(),
            vx=v_body[0],
            vy=v_body[1],
            vz=v_body[2],
            rollspeed=rates[0],
            pitchspeed=rates[1],
            yawspeed=rates[2],
            pose_covariance=pose_cov,
            velocity_covariance=[math.nan] + [0.0] * 20,
            reset_counter=0,
            estimator_type=mavlink.MAV_ESTIMATOR_TYPE_VIO,
            quality=int(quality_percent),
        )

    # ---------------------------------------------------------------------------------- waiting
    def wait_relative_altitude(self, altitude_m: float, tolerance_m: float, timeout_s: float) -> float:
        """Waits until the height above home is within ``tolerance_m`` of ``altitude_m``; returns it."""

        def close():
            glob = self._latest.get("GLOBAL_POSITION_INT")
            return glob is not None and abs(glob.relative_alt * 1e-3 - altitude_m) <= tolerance_m

        self._wait(
            close, timeout_s, f"GLOBAL_POSITION_INT within {tolerance_m} m of {altitude_m} m above home"
        )
        return self.message("GLOBAL_POSITION_INT").relative_alt * 1e-3

    def wait_position_enu(self, position_enu_m, tolerance_m: float, timeout_s: float) -> np.ndarray:
        """Waits until LOCAL_POSITION_NED is within ``tolerance_m`` of the ENU target; returns it."""
        target = np.asarray(position_enu_m, dtype=float)

        def close():
            local = self._latest.get("LOCAL_POSITION_NED")
            return (
                local is not None
                and np.linalg.norm(ned_to_enu([local.x, local.y, local.z]) - target) <= tolerance_m
            )

        self._wait(
            close,
            timeout_s,
            f"LOCAL_POSITION_NED within {tolerance_m} m of ENU {np.round(target, 2).tolist()}",
        )
        return self.telemetry().position_enu_m

    def wait_disarmed(self, timeout_s: float) -> None:
        """Waits until the vehicle reports disarmed (after a landing, ArduCopter disarms by itself)."""
        self._wait(lambda: not self.armed, timeout_s, "disarmed HEARTBEAT")

    def wait_mode(self, mode: str, timeout_s: float) -> None:
        self._wait(lambda: self.mode == mode, timeout_s, f"HEARTBEAT in mode {mode}")

    # ---------------------------------------------------------------------------------- missions
    def upload_mission(self, items: list[MissionItem], timeout_s: float = 2.0) -> None:
        """Uploads ``items`` (home is added as item 0, ArduPilot's convention) with MISSION_ITEM_INT."""
        self.mission.upload(items, timeout_s)

    def download_mission(self, timeout_s: float = 2.0) -> list[MissionItem]:
        """Downloads the mission (without ArduPilot's home item 0)."""
        return self.mission.download(timeout_s)

    def clear_mission(self, timeout_s: float = 2.0) -> None:
        self.mission.clear(timeout_s)

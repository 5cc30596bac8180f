"""The simulated quadrotor exposed as an ArduCopter-like MAVLink vehicle on UDP or TCP.

``SimAutopilot(scenario, "tcp:127.0.0.1:5760")`` listens where ArduPilot SITL's SERIAL0 would and runs the
:class:`sim.simulator.Simulator` in real time (``speedup=1``) or faster (``speedup=10``, ``math.inf`` = as
fast as the CPU allows). Every byte goes through pymavlink (MAVLink 2, ArduPilot dialect, optional signing).
The flight behaviour is :class:`sim.autopilot.modes.CopterLogic`, the mission :mod:`sim.autopilot.mission`;
this module only speaks MAVLink and converts between the world ENU / body FLU of the simulator and the NED /
FRD of MAVLink, with :mod:`mapping.frames`, here and nowhere else.

Listen URLs: ``tcp:HOST:PORT`` (listen for one ground station, as SITL), ``udp:HOST:PORT`` / ``udpin:``
(listen, answer whoever sent last), ``udpout:HOST:PORT`` (send to a ground station, as SITL ``--out``).

Telemetry (rates in simulated time, ``AutopilotConfig.telemetry_rates_hz``): HEARTBEAT, SYS_STATUS,
ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD, GPS_RAW_INT, HIGHRES_IMU, RC_CHANNELS,
EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT, STATUSTEXT on events, COMMAND_ACK for every command.
Position and attitude are the simulator's ground truth (the sim has no EKF); GPS_RAW_INT and HIGHRES_IMU
are the simulated sensors, stamped in simulated time (``time_usec`` = the sample's ``t_ns`` / 1000, one
clock with the camera stream). With ``AutopilotConfig.sensor_streams`` every IMU sample and every GPS fix is
sent as it is produced (what a companion computer's VIO needs) instead of on the rate timers.

Camera: with ``camera=CameraStreamConfig(listen="tcp:127.0.0.1:5770")`` the stereo camera is rendered and
served to one companion client by :mod:`sim.camera_server` (calibration in its HELLO, lockstep on its
acknowledgements, the simulator's truth attached to each frame for the flight report only). While lockstep
holds the simulation the link is still polled and a HEARTBEAT goes out every wall second, so commands are
answered and the ground station does not think the link lost.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter

import numpy as np

from mapping.camera_wire import CameraStreamError, truth_record
from mapping.frames import (
    frd_to_flu,
    make_transform,
    ned_to_enu,
    rotation_from_quat_wxyz,
    transform_ned_frd_to_enu_flu,
    yaw_ned_to_enu,
)
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.connection import AutopilotError, mavlink, open_vehicle_link
from sim.autopilot.mission import MissionStore
from sim.autopilot.modes import ARMING_FORCE_MAGIC, CopterLogic, CopterMode, Severity
from sim.autopilot.params import ParameterTable
from sim.autopilot.telemetry import GPS_FIX_MAX_AGE_NS, TelemetryMixin
from sim.camera_server import CameraStreamConfig, CameraStreamServer
from sim.scenario import Scenario
from sim.simulator import Simulator

log = logging.getLogger(__name__)

MAX_STEPS_PER_POLL = 20
MAX_LAG_S = 0.5
HEARTBEAT_WALL_PERIOD_S = 1.0  # while lockstep holds the simulation
UINT16_MAX = 65535


class SimAutopilot(TelemetryMixin):
    """A simulated ArduCopter on a MAVLink link. Use ``with`` or call :meth:`close`.

    Args:
        scenario: the world, vehicle and sensors.
        listen: where to listen (see the module docstring).
        config: autopilot behaviour (modes, failsafes, rates, signing).
        speedup: simulated seconds per wall second (``math.inf``: free-running).
        render_stereo: render the stereo camera (slow; not needed for MAVLink).
        camera: serve the rendered stereo camera to a companion (implies ``render_stereo``).

    Raises:
        AutopilotError: bad URL, port in use (MAVLink or camera), or ``speedup`` not positive.
    """

    def __init__(
        self,
        scenario: Scenario,
        listen: str,
        config: AutopilotConfig | None = None,
        speedup: float = 1.0,
        render_stereo: bool = False,
        camera: CameraStreamConfig | None = None,
    ) -> None:
        if not speedup > 0.0:
            raise AutopilotError(f"speedup must be positive, got {speedup}")
        self.config = config or AutopilotConfig()
        self.listen = listen
        self.speedup = float(speedup)
        self.conn = open_vehicle_link(listen, self.config)
        self.sim = Simulator(scenario, render_stereo=render_stereo or camera is not None)
        self.camera: CameraStreamServer | None = None
        if camera is not None:
            try:
                self.camera = CameraStreamServer(
                    camera, self.sim.camera.rig, scenario.model_dump(mode="json")
                )
            except CameraStreamError as error:
                self.conn.close()
                self.sim.close()
                raise AutopilotError(str(error)) from None
        self.logic = CopterLogic(self.sim, self.config)
        self.mission = MissionStore(self.sim.tangent_plane, self._send)
        self.logic.mission = self.mission
        self.params = ParameterTable(self.config)
        self.counters: Counter[str] = Counter()
        self.odometry: NavState | None = None
        self.last_imu: ImuSample | None = None
        self.last_gps: GpsFix | None = None
        self.error: BaseException | None = None
        self._gcs = (255, 0)
        self._next_ns = {name: 0 for name in self.config.telemetry_rates_hz}
        self._heartbeat_wall_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------------ lifecycle
    def start(self) -> SimAutopilot:
        """Runs the vehicle in a background thread until :meth:`stop`."""
        self._thread = threading.Thread(target=self.serve, name="sim-autopilot", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("autopilot thread did not stop within %.1f s", timeout_s)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if self.camera is not None:
            self.camera.close()
        self.conn.close()
        self.sim.close()

    def __enter__(self) -> SimAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------- loop
    def serve(self, duration_s: float | None = None) -> None:
        """Runs the vehicle in this thread until :meth:`stop` or ``duration_s`` of wall time."""
        wall0 = time.monotonic()
        sim0_ns = self.sim.t_ns
        end = None if duration_s is None else wall0 + duration_s
        try:
            while not self._stop.is_set() and (end is None or time.monotonic() < end):
                self._poll_link()
                now = time.monotonic()
                if math.isinf(self.speedup):
                    target_ns = self.sim.t_ns + MAX_STEPS_PER_POLL * self.sim.dt_ns
                else:
                    target_ns = sim0_ns + (now - wall0) * self.speedup * 1e9
                    lag_s = (target_ns - self.sim.t_ns) * 1e-9 / self.speedup
                    if lag_s > MAX_LAG_S:  # cannot keep up: run slower rather than burst
                        self.counters["lag_resets"] += 1
                        wall0, sim0_ns = now, self.sim.t_ns
                        target_ns = self.sim.t_ns
                steps = 0
                if self.camera is not None:
                    self.camera.poll()
                while self.sim.t_ns < target_ns and steps < MAX_STEPS_PER_POLL and not self._hold():
                    self._step()
                    steps += 1
                self._flush_events()
                if steps == 0:
                    self.conn.select(min(0.002, self.sim.dt_s / self.speedup))
        except Exception as error:  # the thread must not die silently
            log.exception("simulated autopilot stopped on an error")
            self.error = error
            raise

    def _hold(self) -> bool:
        """Lockstep: waits (polling the link) while the camera client is behind; True if still held."""
        camera = self.camera
        if camera is None or not camera.must_wait():
            return False
        while camera.must_wait() and not self._stop.is_set():
            self._poll_link()
            self._flush_events()
            if time.monotonic() - self._heartbeat_wall_s >= HEARTBEAT_WALL_PERIOD_S:
                self._telemetry("heartbeat")
            camera.read_acks(0.002)
        self._poll_link()  # the setpoint the client sent just before its acknowledgement
        return self._stop.is_set()

    def _step(self) -> None:
        self.logic.update()
        self._flush_events()  # before the telemetry: a ground station reads why before it sees the effect
        truth = self.sim.ground_truth() if self.camera is not None else None  # at the frame's time
        streams = self.config.sensor_streams
        for message in self.sim.step():
            if isinstance(message, ImuSample):
                self.last_imu = message
                if streams:
                    self._send_imu(message)
            elif isinstance(message, GpsFix):
                self.last_gps = message
                if streams:
                    self._send_gps(message)
            elif isinstance(message, StereoFrame) and self.camera is not None:
                record = truth_record(truth, self.sim.collisions, self.sim.crashed)
                self.camera.send_frame(message, record)
        self.logic.gps_ok = (
            self.last_gps is not None and self.sim.t_ns - self.last_gps.t_ns < GPS_FIX_MAX_AGE_NS
        )
        self.mission.poll()
        for name, rate in self.config.telemetry_rates_hz.items():
            if streams and name in ("imu", "gps"):
                continue
            if rate > 0.0 and self.sim.t_ns >= self._next_ns[name]:
                self._next_ns[name] = self.sim.t_ns + round(1e9 / rate)
                self._telemetry(name)

    # ----------------------------------------------------------------------------------------- send
    def _send(self, name: str, **fields) -> None:
        getattr(self.conn.mav, name.lower() + "_send")(**fields)
        self.counters["sent"] += 1

    def _flush_events(self) -> None:
        while self.logic.events:
            severity, text = self.logic.events.pop(0)
            self._send("STATUSTEXT", severity=int(severity), text=text.encode()[:50])

    def _ack(self, command: int, result: int, text: str = "") -> None:
        if text:
            self.logic.say(Severity.WARNING, text)
        self._send(
            "COMMAND_ACK",
            command=command,
            result=result,
            progress=0,
            result_param2=0,
            target_system=self._gcs[0],
            target_component=self._gcs[1],
        )

    def _poll_link(self) -> None:
        for _ in range(200):
            try:
                msg = self.conn.recv_msg()
            except (mavlink.MAVError, OSError, ValueError, IndexError, TypeError) as error:
                self.counters["bad_data"] += 1
                log.debug("bad input on the link: %s", error)
                continue
            if msg is None:
                return
            try:
                self._handle(msg)
            except Exception:  # one message we cannot handle must not stop the vehicle
                self.counters["handler_errors"] += 1
                log.exception("error handling %s", msg.get_type())

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind in ("BAD_DATA", "UNKNOWN"):
            self.counters["bad_data"] += 1
            return
        self.counters["received"] += 1
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.config.system_id):
            self.counters["other_system"] += 1
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                self._gcs = source
                self.logic.gcs_heartbeat()
            return
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            self._gcs = source
            handler(msg)
        elif kind.startswith("MISSION_"):
            self._gcs = source
            self.mission.handle(msg, self.logic, source)
        elif kind.startswith("PARAM_"):
            self.params.handle(msg, self._send)

    def _on_command_long(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg.command, params)

    def _on_command_int(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self._command(msg.command, params)

    def _on_set_mode(self, msg) -> None:
        ok, reason = self.logic.set_mode(msg.custom_mode)
        self._ack(
            mavlink.MAVLINK_MSG_ID_SET_MODE,
            mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED,
            reason,
        )

    def _command(self, command: int, p: list[float]) -> None:
        logic = self.logic
        accepted, failed = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = round(p[1]) == ARMING_FORCE_MAGIC
            if round(p[0]) == 1:
                ok, _ = logic.arm(force=force)  # the reasons go out as STATUSTEXT
                self._flush_events()
                self._ack(command, accepted if ok else failed)
            else:
                ok, reason = logic.disarm(force=force)
                self._ack(command, accepted if ok else failed, reason)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._ack(
                    command, mavlink.MAV_RESULT_UNSUPPORTED, "Only custom (ArduCopter) modes are supported"
                )
                return
            try:
                CopterMode(round(p[1]))
            except ValueError:
                self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED, f"Flight mode {round(p[1])} not supported")
                return
            ok, reason = logic.set_mode(round(p[1]))
            self._ack(command, accepted if ok else failed, reason)
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            ok, reason = logic.takeoff(float(p[6]))
            self._ack(command, accepted if ok else failed, reason)
        elif command in (
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
            mavlink.MAV_CMD_NAV_LAND,
            mavlink.MAV_CMD_MISSION_START,
        ):
            mode = {
                mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: CopterMode.RTL,
                mavlink.MAV_CMD_NAV_LAND: CopterMode.LAND,
                mavlink.MAV_CMD_MISSION_START: CopterMode.AUTO,
            }[command]
            ok, reason = logic.set_mode(mode)
            self._ack(command, accepted if ok else failed, reason)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(command, accepted)  # rates are fixed by AutopilotConfig.telemetry_rates_hz
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = (
                round(p[0])
                if command == mavlink.MAV_CMD_REQUEST_MESSAGE
                else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            if wanted == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
                self._ack(command, accepted)
                self._send_home()
            elif wanted == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(command, accepted)
                self._send_version()
            else:
                self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED)
        else:
            self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED)

    def _on_set_position_target_local_ned(self, msg) -> None:
        self.counters["position_targets"] += 1
        mask, frame = msg.type_mask, msg.coordinate_frame
        s = self.sim.state
        use_position = mask & 0b111 != 0b111
        use_velocity = mask & 0b111000 != 0b111000
        yaw = None if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else yaw_ned_to_enu(msg.yaw)
        yaw_rate = 0.0 if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else -msg.yaw_rate
        position, velocity = ned_to_enu([msg.x, msg.y, msg.z]), ned_to_enu([msg.vx, msg.vy, msg.vz])
        if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            # Body-heading frames: x forward, y right (in NED terms), rotated by the current heading.
            heading = s.yaw_rad
            c, sn = math.cos(heading), math.sin(heading)
            R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            position = R @ frd_to_flu([msg.x, msg.y, msg.z])
            velocity = R @ frd_to_flu([msg.vx, msg.vy, msg.vz])
        elif frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            self.counters["unsupported_frame"] += 1
            return
        if frame in (
            mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
            mavlink.MAV_FRAME_BODY_NED,
            mavlink.MAV_FRAME_BODY_OFFSET_NED,
        ):
            position = position + s.position_world_m
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
            self.counters["non_finite_target"] += 1
            return
        if use_position:
            self.logic.guided_position(position, yaw)
        elif use_velocity:
            self.logic.guided_velocity(velocity, yaw, yaw_rate)

    def _on_set_position_target_global_int(self, msg) -> None:
        if msg.type_mask & 0b111 == 0b111:
            return
        plane = self.sim.tangent_plane
        xy = plane.to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, plane.alt_m)[:2]
        if msg.coordinate_frame in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        ):
            z = self.logic.home_world_m[2] + msg.alt
        else:
            z = float(plane.to_enu(plane.lat_deg, plane.lon_deg, msg.alt)[2])
        yaw = None if msg.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else yaw_ned_to_enu(msg.yaw)
        self.logic.guided_position(np.array([xy[0], xy[1], z]), yaw)

    def _on_rc_channels_override(self, msg) -> None:
        # MAVLink semantics: ch1-8: 0 = release, UINT16_MAX = ignore; ch9-18: 0 or UINT16_MAX = ignore,
        # UINT16_MAX - 1 = release.
        for channel in range(1, 19):
            value = getattr(msg, f"chan{channel}_raw", UINT16_MAX)
            if channel <= 8:
                if value == UINT16_MAX:
                    continue
                self.logic.set_rc_override(channel, None if value == 0 else value)
            elif value == UINT16_MAX - 1:
                self.logic.set_rc_override(channel, None)
            elif value not in (0, UINT16_MAX):
                self.logic.set_rc_override(channel, value)

    def _on_odometry(self, msg) -> None:
        if msg.frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            self.counters["unsupported_frame"] += 1
            return
        q_wxyz = np.asarray(msg.q, dtype=float)
        if not np.all(np.isfinite(q_wxyz)) or np.linalg.norm(q_wxyz) < 0.5:
            self.counters["non_finite_target"] += 1
            return
        R_ned_frd = rotation_from_quat_wxyz(q_wxyz)
        T_world_body = transform_ned_frd_to_enu_flu(make_transform(R_ned_frd, [msg.x, msg.y, msg.z]))
        v_child = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
            v_world = ned_to_enu(R_ned_frd @ v_child)
        else:
            v_world = ned_to_enu(v_child)
        self.odometry = NavState(self.sim.t_ns, T_world_body, v_world)
        self.counters["odometry"] += 1

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._send("TIMESYNC", tc1=time.monotonic_ns(), ts1=msg.ts1)

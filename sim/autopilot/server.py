"""The simulated quadrotor exposed as an ArduCopter-like MAVLink vehicle on UDP or TCP.

``SimAutopilot(scenario, "tcp:127.0.0.1:5760")`` listens where ArduPilot SITL's SERIAL0 would and runs the
:class:`sim.simulator.Simulator` in real time (``speedup=1``) or faster (``speedup=10``, ``math.inf`` = as
fast as the CPU allows). Every byte goes through pymavlink (MAVLink 2, ArduPilot dialect, optional signing).
The flight behaviour is :class:`sim.autopilot.modes.CopterLogic`, the mission :mod:`sim.autopilot.mission`;
this module only speaks MAVLink and converts between the world ENU / body FLU of the simulator and the NED /
FRD of MAVLink, with :mod:`mapping.frames`, here and nowhere else.

Listen URLs: ``tcp:HOST:PORT`` (listen for one ground station, as SITL), ``udp:HOST:PORT`` / ``udpin:``
(listen, answer whoever sent last), ``udpout:HOST:PORT`` (send to a ground station, as SITL ``--out``).

Commands: :mod:`sim.autopilot.commands` (a COMMAND_ACK for every one); position targets:
:mod:`sim.autopilot.targets`; mission protocol: :mod:`sim.autopilot.mission`; parameters (ArduCopter's
names, persisted with ``params_path``): :mod:`sim.autopilot.params`; MAVFTP is refused at once
(:mod:`sim.autopilot.ftp`) so that ground stations read the parameters with PARAM_* without waiting; every
request and answer is kept in ``transcript`` (:mod:`sim.autopilot.transcript`).

Telemetry (rates in simulated time, ``AutopilotConfig.telemetry_rates_hz``): HEARTBEAT, SYS_STATUS and
BATTERY_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD, GPS_RAW_INT, HIGHRES_IMU,
RC_CHANNELS, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT, STATUSTEXT on events, COMMAND_ACK for
every command.
Position and attitude are the simulator's ground truth (the sim has no EKF); GPS_RAW_INT and HIGHRES_IMU
are the simulated sensors, stamped in simulated time (``time_usec`` = the sample's ``t_ns`` / 1000, one
clock with the camera stream). With ``AutopilotConfig.sensor_streams`` every IMU sample and every GPS fix is
sent as it is produced (what a companion computer's VIO needs) instead of on the rate timers.

Camera: with ``camera=CameraStreamConfig(listen="tcp:127.0.0.1:5770")`` the stereo camera is rendered and
served to one companion client by :mod:`sim.camera_server` (calibration in its HELLO, lockstep on its
acknowledgements, the simulator's truth attached to each frame for the flight report only).

Lockstep (:mod:`sim.autopilot.lockstep`, the contract of :mod:`mapping.camera_wire`): a served flight is
repeatable bit for bit, with the simulation waiting at every frame or running ``frames_ahead`` frames ahead.

The wall-clock link timeouts of :mod:`sim.autopilot.modes` (velocity targets, GCS heartbeat, RC override)
still run on the wall clock: a companion that stalls past one of them changes the flight.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np

from mapping.camera_wire import CameraStreamError, truth_record
from mapping.frames import (
    make_transform,
    ned_to_enu,
    rotation_from_quat_wxyz,
    transform_ned_frd_to_enu_flu,
)
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame
from sim.autopilot import targets
from sim.autopilot.commands import handle_command
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.connection import AutopilotError, mavlink, open_vehicle_link
from sim.autopilot.ftp import ftp_refusal
from sim.autopilot.lockstep import LockstepMixin
from sim.autopilot.mission import MissionStore
from sim.autopilot.modes import CopterLogic, Severity
from sim.autopilot.params import ParameterTable
from sim.autopilot.telemetry import GPS_FIX_MAX_AGE_NS, TelemetryMixin
from sim.autopilot.transcript import Transcript
from sim.camera_server import CameraStreamConfig, CameraStreamServer
from sim.scenario import Scenario
from sim.simulator import Simulator

log = logging.getLogger(__name__)

MAX_STEPS_PER_POLL = 20
MAX_LAG_S = 0.5
UINT16_MAX = 65535
# REQUEST_MESSAGE ids answered from the telemetry streams (the stream that sends each).
REQUESTABLE = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: "heartbeat",
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "sys_status",
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: "sys_status",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "attitude",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "position",
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "position",
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: "gps",
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS: "rc",
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "extended",
}


class SimAutopilot(LockstepMixin, TelemetryMixin):
    """A simulated ArduCopter on a MAVLink link. Use ``with`` or call :meth:`close`.

    Args:
        scenario: the world, vehicle and sensors.
        listen: where to listen (see the module docstring).
        config: autopilot behaviour (modes, failsafes, rates, signing).
        speedup: simulated seconds per wall second (``math.inf``: free-running).
        render_stereo: render the stereo camera (slow; not needed for MAVLink).
        camera: serve the rendered stereo camera to a companion (implies ``render_stereo``).
        params_path: JSON file that keeps this vehicle's parameters across sessions (None: not kept).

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
        params_path: str | Path | None = None,
    ) -> None:
        if not speedup > 0.0:
            raise AutopilotError(f"speedup must be positive, got {speedup}")
        self.config = (config or AutopilotConfig()).model_copy()  # PARAM_SET changes it in place
        self.params = ParameterTable(self.config, params_path)  # before the link: a bad file fails first
        self.listen = listen
        self.speedup = float(speedup)
        self.conn = open_vehicle_link(listen, self.config)
        # The camera stream carries the images alone: no truth depth or segmentation to render for it.
        self.sim = Simulator(
            scenario, render_stereo=render_stereo or camera is not None, truth_images=camera is None
        )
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
        self.mission = MissionStore(self.sim.tangent_plane, self._send, flush_events=self._flush_events)
        self.logic.mission = self.mission
        self.params.say = self.logic.say
        self.counters: Counter[str] = Counter()
        self.transcript = Transcript()
        self.odometry: NavState | None = None
        self.last_imu: ImuSample | None = None
        self.last_gps: GpsFix | None = None
        self.error: BaseException | None = None
        self._gcs = (255, 0)
        self._next_ns = {name: 0 for name in self.config.telemetry_rates_hz}
        self._heartbeat_wall_s = 0.0
        self._last_heartbeat: dict | None = None
        self._received_from: Counter[tuple[int, int]] = Counter()  # (system, component) -> messages
        # frames_ahead >= 1: received, not yet handled: (message, its source, its number from that source)
        self._inbox: deque[tuple[object, tuple[int, int], int]] = deque()
        self._after_frame = False  # a frame was sent since the last hold
        self._acks_released = 0  # the camera's consumed acknowledgements whose messages were handled
        self._stop = threading.Event()
        self._end_wall_s = math.inf  # serve's duration_s, which a lockstep hold keeps too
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
        self._end_wall_s = math.inf if end is None else end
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

    def _step(self) -> None:
        self.logic.update()
        self._flush_events()  # before the telemetry: a ground station reads why before it sees the effect
        truth = self.sim.ground_truth() if self.camera is not None else None  # at the frame's time
        streams = self.config.sensor_streams
        fixes, samples, frame = [], [], None
        for message in self.sim.step():
            if isinstance(message, ImuSample):
                self.last_imu = message
                samples.append(message)
            elif isinstance(message, GpsFix):
                self.last_gps = message
                fixes.append(message)
            elif isinstance(message, StereoFrame):
                frame = message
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
        # Lockstep order (module docstring): telemetry, fixes, IMU samples, then the frame.
        if streams:
            for fix in fixes:
                self._send_gps(fix)
            for sample in samples:
                self._send_imu(sample)
        if frame is not None and self.camera is not None:
            record = truth_record(truth, self.sim.collisions, self.sim.crashed)
            self.camera.send_frame(frame, record)
            self._after_frame = True

    # ----------------------------------------------------------------------------------------- send
    def _send(self, name: str, **fields) -> None:
        getattr(self.conn.mav, name.lower() + "_send")(**fields)
        self.counters["sent"] += 1
        self.transcript.sent(name, fields)

    def _flush_events(self) -> None:
        while self.logic.events:
            severity, text = self.logic.events.pop(0)
            self._send("STATUSTEXT", severity=int(severity), text=text.encode()[:50])

    def _ack(self, command: int, result: int, text: str = "") -> None:
        if text:
            self.logic.say(Severity.WARNING, text)
        self._flush_events()  # the reason before the ACK: a ground station prints it with the result
        self._send(
            "COMMAND_ACK",
            command=command,
            result=result,
            progress=0,
            result_param2=0,
            target_system=self._gcs[0],
            target_component=self._gcs[1],
        )
        heartbeat = self._heartbeat_fields()
        if heartbeat != self._last_heartbeat:  # a new mode or arming state: said now, not at the next beat
            self._send_heartbeat(heartbeat)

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
            self._receive(msg)

    def _handle(self, msg, source: tuple[int, int]) -> None:
        try:
            self._dispatch(msg, source)
        except Exception:  # one message we cannot handle must not stop the vehicle
            self.counters["handler_errors"] += 1
            log.exception("error handling %s", msg.get_type())

    def _dispatch(self, msg, source: tuple[int, int]) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.config.system_id):
            self.counters["other_system"] += 1
            return
        self.transcript.received(msg, source)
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
        handle_command(self, msg.command, params)

    def _on_command_int(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        handle_command(self, msg.command, params, frame=msg.frame)

    def _on_set_mode(self, msg) -> None:
        ok, reason = self.logic.set_mode(msg.custom_mode)
        self._ack(
            mavlink.MAVLINK_MSG_ID_SET_MODE,
            mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED,
            reason,
        )

    def _on_set_position_target_local_ned(self, msg) -> None:
        targets.on_local_ned(self, msg)

    def _on_set_position_target_global_int(self, msg) -> None:
        targets.on_global_int(self, msg)

    def _on_file_transfer_protocol(self, msg) -> None:
        reply = ftp_refusal(msg.payload)
        if reply is not None:
            self._send(
                "FILE_TRANSFER_PROTOCOL",
                target_network=0,
                target_system=self._gcs[0],
                target_component=self._gcs[1],
                payload=reply,
            )

    def send_message_by_id(self, message_id: int) -> bool:
        """Sends one message on request (REQUEST_MESSAGE); False when this vehicle has no such message."""
        if message_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
        elif message_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_version()
        elif message_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            self.mission.send_current(self.logic)
        elif message_id in REQUESTABLE:
            self._telemetry(REQUESTABLE[message_id])
        else:
            return False
        return True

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

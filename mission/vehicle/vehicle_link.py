"""A :class:`mapping.contracts.VehicleLink` over MAVLink and a camera stream: the companion computer's view
of an ArduCopter (real, ArduPilot SITL, or ``sylvan sim serve --camera``).

* Sensors: every HIGHRES_IMU becomes an :class:`ImuSample` and every 3D GPS_RAW_INT a :class:`GpsFix`
  (:mod:`mission.vehicle.sensors`), taken from a :meth:`mission.vehicle.vehicle.Vehicle.subscribe` queue so
  that none is skipped; frames come from :class:`mission.vehicle.camera_client.CameraStreamClient`.
  :meth:`poll` returns the IMU and GPS messages up to the next frame's time, then the frame, in the order
  the in-process simulator gives them (at equal times: frame, fix, IMU sample), after waiting (deadline)
  until the IMU has reached the frame.
  The camera and the autopilot must stamp on one clock (the simulated autopilot: simulated time).
* Commands: :meth:`send` is SET_POSITION_TARGET_LOCAL_NED velocity + yaw (ArduCopter GUIDED), sent between
  take-off and landing only. Take-off and landing follow ArduCopter: :meth:`begin_takeoff` is GUIDED, arm,
  MAV_CMD_NAV_TAKEOFF (ArduCopter ignores velocity targets on the ground); :meth:`begin_landing` switches to
  LAND, after which the autopilot lands and disarms by itself.
* State: :meth:`landed` from EXTENDED_SYS_STATE (on ground) or a disarmed HEARTBEAT, :meth:`link_ok` from the
  vehicle's heartbeats, :meth:`crashed` from the autopilot's "Crash" STATUSTEXT. With a lockstep server
  :meth:`landed` and :meth:`crashed` say what the vehicle had sent up to the latest frame's time (the
  messages before its HIGHRES_IMU at that time), not what has arrived since: a server that simulates ahead
  of the companion (``frames_ahead`` >= 1) must not let timing decide which frame sees the landing.
* Truth (report only, never for navigation): the simulated camera's frames carry the simulator's ground
  truth (:class:`mapping.messages.TruthRecord`, in :attr:`truth`); :meth:`truth_state`, :attr:`collisions`,
  :attr:`crashed_truth` and :attr:`t_s` read it for the flight report.

Lockstep: the frame returned by :meth:`poll` is acknowledged on the next :meth:`poll`, after the runner has
sent the command it computed from it; a lockstep server holds the simulation until then, and the
acknowledgement carries how many MAVLink messages the link has sent so far, so the server also waits until
the command has arrived (:mod:`mapping.camera_wire`). The sensor subscription starts before the camera
stream connects, so a server that starts its simulation on that connection loses no sample to us; with a
lockstep server (its HELLO says so) :meth:`poll` waits for the frame's IMU sample up to ``imu_timeout_s``
and never skips a frame. :meth:`end_flight` releases the stream when the mission is done.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter

from mapping.messages import (
    Collision,
    GpsFix,
    ImuSample,
    Message,
    NavState,
    StereoFrame,
    TruthRecord,
    VelocitySetpoint,
)
from mission.vehicle.camera_client import CameraStreamClient
from mission.vehicle.connection import VehicleTimeoutError
from mission.vehicle.mavlink_io import mavlink
from mission.vehicle.sensors import gps_fix_from_raw, imu_from_highres
from mission.vehicle.vehicle import Vehicle

log = logging.getLogger(__name__)

_ORDER = {StereoFrame: 0, GpsFix: 1, ImuSample: 2}  # the simulator's order within one IMU period
PRE_STREAM_WAIT_S = 0.5  # without any IMU sample this long, the frame predates our subscription
_SENSOR_KINDS = ("HIGHRES_IMU", "GPS_RAW_INT")
_STATE_KINDS = ("HEARTBEAT", "EXTENDED_SYS_STATE", "STATUSTEXT")  # landed() and crashed() at a frame's time


class MavlinkVehicleLink:
    """A :class:`mapping.contracts.VehicleLink` over a connected vehicle and camera stream; ``with`` closes
    both.

    Args:
        vehicle: the connected :class:`mission.vehicle.vehicle.Vehicle`.
        camera: the connected camera stream.
        frame_timeout_s: wall seconds :meth:`poll` waits for a frame.
        imu_timeout_s: wall seconds :meth:`poll` waits for the IMU to reach the frame's time.
        sensors: the vehicle's HIGHRES_IMU and GPS_RAW_INT subscription (None: subscribed now).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        camera: CameraStreamClient,
        frame_timeout_s: float = 30.0,
        imu_timeout_s: float = 5.0,
        sensors: queue.Queue | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.camera = camera
        self.frame_timeout_s = frame_timeout_s
        self.imu_timeout_s = imu_timeout_s
        self.counters: Counter[str] = Counter()
        self.max_imu_gap_ns = 0
        self.truth: TruthRecord | None = None
        self._sensors = sensors if sensors is not None else _subscribe_sensors(vehicle)
        self._pending: list[Message] = []
        # State messages not yet applied, each with the time of the IMU sample received before it.
        self._state_pending: list[tuple[int | None, object]] = []
        self._state_at_frame: dict[str, object] = {}  # kind -> the latest applied (lockstep)
        self._crash_at_frame = False
        self._last_imu_ns: int | None = None
        self._last_gps_ns: int | None = None
        self._first_frame_ns: int | None = None
        self._frame_ns: int | None = None
        self._unacked_ns: int | None = None
        self._guided = False
        self._since_wall_s = time.monotonic()

    @classmethod
    def connect(
        cls, vehicle_url: str, camera_url: str, timeout_s: float = 10.0, **kwargs
    ) -> MavlinkVehicleLink:
        """Connects to the vehicle (MAVLink) and its camera stream, each within ``timeout_s``.

        Raises:
            VehicleLinkError, VehicleTimeoutError: the vehicle did not answer.
            CameraStreamError: the camera stream did not answer.
        """
        vehicle = Vehicle.connect(vehicle_url, timeout_s=timeout_s)
        sensors = _subscribe_sensors(vehicle)  # before the camera: a lockstep server starts on its connection
        try:
            camera = CameraStreamClient.connect(camera_url, timeout_s=timeout_s)
        except Exception:
            vehicle.close()
            raise
        return cls(vehicle, camera, sensors=sensors, **kwargs)

    def close(self) -> None:
        self.camera.close()
        self.vehicle.close()

    def __enter__(self) -> MavlinkVehicleLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------- sensors
    def _take(self, msg) -> None:
        kind = msg.get_type()
        if kind in _STATE_KINDS:
            self._state_pending.append((self._last_imu_ns, msg))
            return
        if kind == "HIGHRES_IMU":
            sample = imu_from_highres(msg)
            if self._last_imu_ns is not None:
                if sample.t_ns <= self._last_imu_ns:
                    self.counters["imu_out_of_order"] += 1
                    return
                self.max_imu_gap_ns = max(self.max_imu_gap_ns, sample.t_ns - self._last_imu_ns)
            self._last_imu_ns = sample.t_ns
            self.counters["imu"] += 1
            self._pending.append(sample)
            return
        fix = gps_fix_from_raw(msg)
        if fix is None or (self._last_gps_ns is not None and fix.t_ns <= self._last_gps_ns):
            self.counters["gps_skipped"] += 1  # no 3D fix, or the same fix sent again
            return
        self._last_gps_ns = fix.t_ns
        self.counters["gps"] += 1
        self._pending.append(fix)

    def poll(self) -> list[Message]:
        """The IMU samples and GPS fixes up to the next frame, then the frame (see the module docstring).

        Raises:
            CameraStreamError: no frame within ``frame_timeout_s`` or a malformed stream.
            VehicleTimeoutError: the IMU did not reach the frame's time within ``imu_timeout_s``.
        """
        if self._unacked_ns is not None:
            self._ack(self._unacked_ns)
            self._unacked_ns = None
        streamed = self.camera.next_frame(self.frame_timeout_s)
        frame = streamed.frame
        deadline = time.monotonic() + self.imu_timeout_s
        while self._last_imu_ns is None or self._last_imu_ns < frame.t_ns:
            remaining = deadline - time.monotonic()
            if (
                self._last_imu_ns is None
                and not self.camera.lockstep
                and remaining < self.imu_timeout_s - PRE_STREAM_WAIT_S
            ):
                # No sample yet: this frame's IMU went out before we subscribed, and a server that holds
                # until the frame is acknowledged would wait for us. Skip it; the next frame's IMU reaches us.
                self._ack(frame.t_ns)
                self.counters["frames_before_sensors"] += 1
                streamed = self.camera.next_frame(self.frame_timeout_s)
                frame = streamed.frame
            if remaining <= 0.0:
                reached = "none" if self._last_imu_ns is None else f"t_ns={self._last_imu_ns}"
                raise VehicleTimeoutError(
                    f"HIGHRES_IMU did not reach the frame at t_ns={frame.t_ns} within "
                    f"{self.imu_timeout_s:.1f} s (last sample: {reached})"
                )
            try:
                self._take(self._sensors.get(timeout=min(remaining, 0.1)))
            except queue.Empty:
                continue
        while True:
            try:
                self._take(self._sensors.get_nowait())
            except queue.Empty:
                break
        self._apply_state(frame.t_ns)
        ready = [m for m in self._pending if m.t_ns <= frame.t_ns]
        self._pending = [m for m in self._pending if m.t_ns > frame.t_ns]
        ready.append(frame)
        ready.sort(key=lambda m: (m.t_ns, _ORDER[type(m)]))
        self.truth = streamed.truth
        self._first_frame_ns = frame.t_ns if self._first_frame_ns is None else self._first_frame_ns
        self._frame_ns = self._unacked_ns = frame.t_ns
        self.counters["frames"] += 1
        return ready

    def _apply_state(self, frame_ns: int) -> None:
        """Applies the state messages the vehicle sent before the frame's IMU sample (module docstring)."""
        kept = []
        for imu_ns, msg in self._state_pending:
            if imu_ns is not None and imu_ns >= frame_ns:
                kept.append((imu_ns, msg))
                continue
            kind = msg.get_type()
            self._state_at_frame[kind] = msg
            if kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._crash_at_frame = self._crash_at_frame or text.startswith("Crash")
        self._state_pending = kept

    # ------------------------------------------------------------------------------------ commands
    def send(self, setpoint: VelocitySetpoint) -> None:
        """GUIDED velocity (world ENU) + yaw target; nothing before take-off or after landing began."""
        if not self._guided:
            return
        self.vehicle.offboard.set_velocity_enu(
            setpoint.velocity_world_mps, setpoint.yaw_rate_radps, setpoint.yaw_rad
        )
        self.counters["setpoints"] += 1

    def begin_takeoff(self, altitude_m: float) -> None:
        """ArduCopter take-off: GUIDED, arm, MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home.

        Raises:
            CommandRejectedError, ArmingError, VehicleTimeoutError: the vehicle refused or did not answer.
        """
        self.vehicle.action.set_mode("GUIDED")
        self.vehicle.action.arm()
        self.vehicle.action.takeoff(altitude_m)
        self._guided = True
        log.info("take-off to %.1f m above home", altitude_m)

    def begin_landing(self) -> None:
        """LAND mode: the autopilot descends, lands and disarms."""
        self._guided = False
        self.vehicle.action.land()
        log.info("landing (LAND mode)")

    def end_flight(self) -> None:
        """The mission is over: acknowledges the last frame and closes the camera stream (a lockstep server
        then runs on by itself); :meth:`poll` must not be called afterwards. MAVLink stays open."""
        if self._unacked_ns is not None:
            self._ack(self._unacked_ns)
            self._unacked_ns = None
        self.camera.close()

    def _ack(self, t_ns: int) -> None:
        """Acknowledges the frame at ``t_ns`` with the count of MAVLink messages sent so far (lockstep)."""
        connection = self.vehicle.connection
        self.camera.ack(t_ns, connection.messages_sent, connection.source)

    # --------------------------------------------------------------------------------------- state
    def time_ns(self) -> int:
        """The latest frame's time (before the first frame: the latest IMU sample's, else 0)."""
        if self._frame_ns is not None:
            return self._frame_ns
        imu = self.vehicle.telemetry.imu_sample()
        return 0 if imu is None else imu.t_ns

    def link_ok(self) -> bool:
        return self.vehicle.connection.link_ok

    def _at_frame(self) -> bool:
        """Whether state is read as of the latest frame (a lockstep server, after the first frame)."""
        return self.camera.lockstep and self._frame_ns is not None

    def landed(self) -> bool:
        if self._at_frame():
            ext, hb = self._state_at_frame.get("EXTENDED_SYS_STATE"), self._state_at_frame.get("HEARTBEAT")
            armed = bool(hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        else:
            ext, armed = self.vehicle.connection.message("EXTENDED_SYS_STATE"), self.vehicle.telemetry.armed
        on_ground = ext is not None and ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        return on_ground or not armed

    def crashed(self) -> bool:
        if self._at_frame():
            return self._crash_at_frame
        return any(
            text.startswith("Crash") for text in self.vehicle.connection.statustexts(self._since_wall_s)
        )

    # --------------------------------------------------------------------------- truth (report only)
    def truth_state(self) -> NavState | None:
        """The simulator's true state at the latest frame (report only), or None without truth."""
        return None if self.truth is None else self.truth.state

    @property
    def collisions(self) -> list[Collision]:
        """The simulator's collisions so far (report only)."""
        return [] if self.truth is None else list(self.truth.collisions)

    @property
    def crashed_truth(self) -> bool:
        return self.truth is not None and self.truth.crashed

    @property
    def t_s(self) -> float:
        """Seconds of vehicle time from the first frame to the latest."""
        if self._frame_ns is None:
            return 0.0
        return (self._frame_ns - self._first_frame_ns) * 1e-9


def _subscribe_sensors(vehicle: Vehicle) -> queue.Queue:
    """Every HIGHRES_IMU and GPS_RAW_INT from the vehicle from now on, and the state messages among them in
    the order they came (:meth:`MavlinkVehicleLink.landed` at a frame's time)."""
    return vehicle.connection.subscribe(*_SENSOR_KINDS, *_STATE_KINDS)

"""ArduPilot SITL JSON physics backend: the Sylvan world and quadrotor flown by a real ArduPilot.

Run ArduPilot SITL with ``--model JSON:<this host>`` (e.g. ``sim_vehicle.py -v ArduCopter --model JSON``) and
this backend (``sylvan sim sitl-json``) on UDP port 9002. Protocol (ArduPilot ``libraries/SITL/SIM_JSON.cpp``,
``libraries/SITL/examples/JSON/readme.md``):

* ArduPilot sends binary servo packets, little-endian: ``uint16 magic`` (18458 for 16 channels, 29569 for
  32), ``uint16 frame_rate`` (Hz, the physics step it wants), ``uint32 frame_count``, ``uint16 pwm[16|32]``.
* The backend answers each new frame, to the sender's address, with one JSON object between newlines:
  ``timestamp`` (s, physics time), ``imu.gyro`` (rad/s, body FRD), ``imu.accel_body`` (specific force,
  m/s^2, body FRD: ``[0, 0, -9.81]`` at rest), ``position`` and ``velocity`` (NED, m and m/s, from the
  home origin), ``quaternion`` (w, x, y, z of the FRD body in NED) and ``attitude`` (roll, pitch, yaw, rad).
* A repeated frame_count is a re-send: answered without stepping. A frame_count that goes back means SITL
  restarted: the vehicle is put back on the ground at home.

Physics: ArduCopter's QUAD X motor order (1 front-right CCW, 2 back-left CCW, 3 front-left CW,
4 back-right CW). Motor thrust follows ArduPilot's default thrust curve (MOT_THST_EXPO 0.65) between
MOT_PWM_MIN and MOT_PWM_MAX, so ArduPilot's linearisation is exact. The torques drive the rigid body through
:class:`sim.quadrotor.Quadrotor` (its rate command is chosen so that the body rate follows Euler's equation);
the :class:`sim.simulator.Simulator` around it supplies terrain contact, the IMU model and collisions.
"""

from __future__ import annotations

import json
import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.cli_args import parse_address
from mapping.errors import ConfigError, SimulationError
from mapping.frames import (
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    quat_wxyz_from_rotation,
    rotation_enu_flu_to_ned_frd,
    rpy_from_rotation,
)
from mapping.messages import ImuSample
from sim.listen_warning import warn_if_exposed
from sim.scenario import Scenario, load_scenario
from sim.simulator import Simulator

log = logging.getLogger(__name__)

MAGIC_16, MAGIC_32 = 18458, 29569
PACKET_16 = struct.Struct("<HHI16H")
PACKET_32 = struct.Struct("<HHI32H")


class SitlJsonError(SimulationError):
    """A servo packet that is not ArduPilot's (size, magic, frame rate), or a port that cannot be used."""


@dataclass(frozen=True)
class ServoPacket:
    """One decoded ArduPilot servo-output packet.

    Attributes:
        frame_rate_hz: physics rate ArduPilot asks for, Hz.
        frame_count: frame counter (resets when SITL restarts).
        pwm_us: servo outputs, microseconds (16 or 32 values).
    """

    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]


def parse_servo_packet(data: bytes) -> ServoPacket:
    """Decodes a servo packet; raises :class:`SitlJsonError` saying what is wrong with it."""
    if len(data) < 4:
        raise SitlJsonError(f"servo packet of {len(data)} bytes is too short for a header")
    (magic,) = struct.unpack_from("<H", data)
    layout = {MAGIC_16: PACKET_16, MAGIC_32: PACKET_32}.get(magic)
    if layout is None:
        raise SitlJsonError(
            f"servo packet magic {magic} is neither {MAGIC_16} (16 ch) nor {MAGIC_32} (32 ch)"
        )
    if len(data) != layout.size:
        raise SitlJsonError(f"servo packet with magic {magic} must be {layout.size} bytes, got {len(data)}")
    _, frame_rate, frame_count, *pwm = layout.unpack(data)
    if frame_rate == 0:
        raise SitlJsonError("servo packet frame_rate is 0")
    return ServoPacket(frame_rate, frame_count, tuple(pwm))


def pack_servo_packet(frame_rate_hz: int, frame_count: int, pwm_us, channels: int = 16) -> bytes:
    """Encodes a servo packet as ArduPilot does (for tests and replay tools)."""
    layout, magic = (PACKET_16, MAGIC_16) if channels == 16 else (PACKET_32, MAGIC_32)
    values = list(pwm_us) + [0] * (channels - len(pwm_us))
    return layout.pack(magic, frame_rate_hz, frame_count, *values[:channels])


class MotorConfig(BaseModel):
    """The quad-X motor model (ArduPilot parameter in brackets).

    Attributes:
        arm_length_m: distance from the centre to each motor, m.
        inertia_kgm2: body inertia about x, y, z (diagonal), kg m^2.
        yaw_torque_per_thrust_m: reaction torque per newton of thrust, N m / N.
        pwm_min_us, pwm_max_us: [MOT_PWM_MIN], [MOT_PWM_MAX].
        thrust_expo: thrust curve exponent [MOT_THST_EXPO].
    """

    model_config = ConfigDict(extra="forbid")

    arm_length_m: float = Field(0.18, gt=0.0)
    inertia_kgm2: tuple[float, float, float] = (0.015, 0.015, 0.025)
    yaw_torque_per_thrust_m: float = Field(0.016, ge=0.0)
    pwm_min_us: float = 1000.0
    pwm_max_us: float = 2000.0
    thrust_expo: float = Field(0.65, ge=0.0, le=1.0)


# QUAD X: (angle from forward clockwise seen from above, deg; yaw factor +1 = CCW propeller), ArduPilot order.
QUAD_X = ((45.0, 1.0), (-135.0, 1.0), (-45.0, -1.0), (135.0, -1.0))


class MotorMixer:
    """Stands in for the Simulator's controller: turns the latest PWMs into (thrust, body-rate command).

    The body rate command makes the Quadrotor's first-order rate lag produce exactly the angular acceleration
    of Euler's equations, ``I dw/dt = M - w x I w``, over one step.
    """

    def __init__(self, config: MotorConfig, vehicle) -> None:
        self.config = config
        self.vehicle = vehicle
        self.pwm_us = np.full(4, config.pwm_min_us)
        self.inertia = np.asarray(config.inertia_kgm2, dtype=float)
        angles = np.radians([a for a, _ in QUAD_X])
        # FRD body: x forward, y right. Motor at angle a (clockwise from forward): (cos a, sin a) * L.
        self._xy_frd = config.arm_length_m * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self._yaw_factor = np.array([f for _, f in QUAD_X])

    def motor_thrusts_n(self) -> np.ndarray:
        c = self.config
        u = np.clip((self.pwm_us - c.pwm_min_us) / (c.pwm_max_us - c.pwm_min_us), 0.0, 1.0)
        curve = (1.0 - c.thrust_expo) * u + c.thrust_expo * u**2
        return curve * self.vehicle.max_thrust_n / 4.0

    def torque_body_frd_nm(self, thrusts: np.ndarray) -> np.ndarray:
        # Thrust along -z (FRD): r x F = (-y f, x f, 0); CCW propellers twist the body clockwise (+yaw, FRD).
        x, y = self._xy_frd[:, 0], self._xy_frd[:, 1]
        return np.array(
            [
                np.sum(-y * thrusts),
                np.sum(x * thrusts),
                np.sum(self._yaw_factor * thrusts) * self.config.yaw_torque_per_thrust_m,
            ]
        )

    def reset(self) -> None:
        self.pwm_us = np.full(4, self.config.pwm_min_us)

    def update(self, state, setpoint, dt_s: float) -> tuple[float, np.ndarray]:
        thrusts = self.motor_thrusts_n()
        torque_flu = frd_to_flu(self.torque_body_frd_nm(thrusts))
        w = state.angular_velocity_body_radps
        alpha = (torque_flu - np.cross(w, self.inertia * w)) / self.inertia
        lag = 1.0 - np.exp(-dt_s / self.vehicle.rate_time_constant_s)
        return float(np.sum(thrusts)), w + alpha * dt_s / lag


class JsonBackend:
    """Answers servo packets with the vehicle state: :meth:`handle` is the protocol, :meth:`serve` the loop.

    Args:
        scenario: the world and vehicle; the IMU rate is replaced by ArduPilot's frame rate.
        motors: the motor model.
    """

    def __init__(self, scenario: Scenario, motors: MotorConfig | None = None) -> None:
        self.scenario = scenario
        self.motors = motors or MotorConfig()
        self.sim: Simulator | None = None
        self.mixer: MotorMixer | None = None
        self.frame_rate_hz = 0
        self.last_frame_count: int | None = None
        self.last_imu: ImuSample | None = None
        self.counters = {"frames": 0, "duplicates": 0, "resets": 0, "bad_packets": 0}
        self.listening = threading.Event()  # set by serve() once the port is bound

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def _build(self, frame_rate_hz: int) -> None:
        self.close()
        imu = self.scenario.imu.model_copy(update={"rate_hz": float(frame_rate_hz)})
        self.sim = Simulator(self.scenario.model_copy(update={"imu": imu}), render_stereo=False)
        self.mixer = MotorMixer(self.motors, self.scenario.vehicle)
        self.sim.controller = self.mixer  # the motors, not the guided controller, fly this vehicle
        self.frame_rate_hz = frame_rate_hz
        self.last_imu = None

    def handle(self, data: bytes) -> bytes | None:
        """One servo packet in, the JSON state out (None for a packet that is not ArduPilot's)."""
        try:
            packet = parse_servo_packet(data)
        except SitlJsonError as error:
            self.counters["bad_packets"] += 1
            log.warning("ignored packet: %s", error)
            return None
        if self.sim is None or packet.frame_rate_hz != self.frame_rate_hz:
            self._build(packet.frame_rate_hz)
        elif self.last_frame_count is not None and packet.frame_count < self.last_frame_count:
            log.info(
                "frame count went back (%d -> %d): SITL restarted, vehicle reset",
                self.last_frame_count,
                packet.frame_count,
            )
            self.counters["resets"] += 1
            self._build(packet.frame_rate_hz)
        duplicate = packet.frame_count == self.last_frame_count
        self.last_frame_count = packet.frame_count
        if duplicate:
            self.counters["duplicates"] += 1
        else:
            self.mixer.pwm_us = np.asarray(packet.pwm_us[:4], dtype=float)
            for message in self.sim.step():
                if isinstance(message, ImuSample):
                    self.last_imu = message
            self.counters["frames"] += 1
        return ("\n" + json.dumps(self.state()) + "\n").encode()

    def state(self) -> dict:
        """The JSON fields ArduPilot reads (NED / FRD), from the simulator now."""
        s = self.sim.state
        R_ned_frd = rotation_enu_flu_to_ned_frd(s.R_world_body)
        if self.last_imu is not None:
            gyro, accel = (
                flu_to_frd(self.last_imu.angular_velocity_body_radps),
                flu_to_frd(self.last_imu.specific_force_body_mps2),
            )
        else:
            gyro, accel = np.zeros(3), np.array([0.0, 0.0, -9.80665])
        return {
            "timestamp": self.sim.t_s,
            "imu": {"gyro": gyro.tolist(), "accel_body": accel.tolist()},
            "position": enu_to_ned(s.position_world_m).tolist(),
            "velocity": enu_to_ned(s.velocity_world_mps).tolist(),
            "quaternion": quat_wxyz_from_rotation(R_ned_frd).tolist(),
            "attitude": list(rpy_from_rotation(R_ned_frd)),
        }

    def serve(self, listen: str = "127.0.0.1:9002", duration_s: float | None = None, stop_event=None) -> None:
        """Receives servo packets on UDP ``listen`` and answers each sender until stopped.

        Raises:
            SitlJsonError: the address is malformed or the port is in use.
        """
        try:
            _, host, port = parse_address(listen, ("udp",), "127.0.0.1:9002", default_scheme="udp")
        except ConfigError as error:
            raise SitlJsonError(str(error)) from None
        warn_if_exposed(host, "the ArduPilot JSON backend")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((host, port))
        except OSError as error:
            sock.close()
            raise SitlJsonError(f"cannot listen on udp {listen}: {error.strerror or error}") from None
        sock.settimeout(0.2)
        self.listening.set()
        end = None if duration_s is None else time.monotonic() + duration_s
        log.info("ArduPilot JSON backend on udp %s", listen)
        try:
            while (end is None or time.monotonic() < end) and not (
                stop_event is not None and stop_event.is_set()
            ):
                try:
                    data, address = sock.recvfrom(4096)
                except TimeoutError:
                    continue
                reply = self.handle(data)
                if reply is not None:
                    sock.sendto(reply, address)
        finally:
            sock.close()


def run(
    listen: str = "127.0.0.1:9002",
    world: str | Path | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
) -> dict:
    """Serves the world as ArduPilot's JSON physics backend until interrupted; returns the frame counters."""
    backend = JsonBackend(load_scenario(world, seed=seed))
    try:
        backend.serve(listen, duration_s)
    except KeyboardInterrupt:
        log.info("stopped")
    finally:
        backend.close()
    return dict(backend.counters)

"""ArduPilot JSON SITL backend: constructed servo packets replayed against it, over UDP and directly."""

from __future__ import annotations

import json
import socket
import struct
import threading

import numpy as np
import pytest

from sim.sitl_json import JsonBackend, SitlJsonError, pack_servo_packet, parse_servo_packet
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim
RATE_HZ = 400


@pytest.fixture
def backend():
    b = JsonBackend(light_scenario())
    yield b
    b.close()


def _state(reply: bytes) -> dict:
    assert reply.startswith(b"\n") and reply.endswith(b"\n")
    return json.loads(reply)


def _fly(backend, pwm, frames: int, start: int) -> dict:
    for i in range(frames):
        state = _state(backend.handle(pack_servo_packet(RATE_HZ, start + i, pwm)))
    return state


def test_packet_format_is_ardupilots():
    raw = struct.pack("<HHI16H", 18458, 400, 7, *range(1000, 1016))
    packet = parse_servo_packet(raw)
    assert packet.frame_rate_hz == 400 and packet.frame_count == 7 and packet.pwm_us[:2] == (1000, 1001)
    assert pack_servo_packet(400, 7, range(1000, 1016)) == raw
    wide = parse_servo_packet(struct.pack("<HHI32H", 29569, 1200, 1, *([1500] * 32)))
    assert len(wide.pwm_us) == 32
    for bad, why in [(raw[:-2], "must be 40 bytes"), (b"\x00\x01" + raw[2:], "magic"), (b"\x1a", "too short"),
                     (struct.pack("<HHI16H", 18458, 0, 1, *([1000] * 16)), "frame_rate is 0")]:  # fmt: skip
        with pytest.raises(SitlJsonError, match=why):
            parse_servo_packet(bad)


def test_at_rest_the_state_is_in_ardupilot_conventions(backend):
    state = _fly(backend, [1000] * 4, 10, 0)
    assert set(state) >= {"timestamp", "imu", "position", "velocity", "quaternion", "attitude"}
    assert state["timestamp"] == pytest.approx(10 / RATE_HZ)
    assert state["imu"]["accel_body"][2] == pytest.approx(-9.81, abs=0.3)  # FRD specific force at rest
    assert state["position"][2] == pytest.approx(-0.12, abs=0.01)  # NED: down is negative above home
    assert np.allclose(state["velocity"], 0.0)
    roll, pitch, _ = state["attitude"]
    assert abs(roll) < 1e-6 and abs(pitch) < 1e-6


def test_motor_physics_signs(backend):
    # Equal motors above hover: straight up, level.
    state = _fly(backend, [1700] * 4, 400, 0)
    assert state["position"][2] < -1.0 and state["velocity"][2] < -0.5
    assert abs(state["attitude"][0]) < 1e-6 and abs(state["attitude"][1]) < 1e-6
    start = 400
    # Right motors (1 front-right, 4 back-right) stronger: roll left (negative roll rate, FRD).
    state = _fly(backend, [1720, 1680, 1680, 1720], 20, start)
    assert state["imu"]["gyro"][0] < -0.1
    # Front motors (1, 3) stronger: nose up (positive pitch rate, FRD).
    state = _fly(backend, [1720, 1680, 1720, 1680], 40, start + 20)
    assert state["imu"]["gyro"][1] > 0.05
    # CCW propellers (1, 2) faster: the body yaws clockwise (positive yaw rate, FRD).
    state = _fly(backend, [1750, 1750, 1650, 1650], 40, start + 60)
    assert state["imu"]["gyro"][2] > 0.05


def test_a_throttle_step_on_the_ground_never_reads_free_fall(backend):
    """Issue 22: the first frame after a throttle step on the ground read ~0 g, then -9.8 again."""
    _fly(backend, [1000] * 4, 10, 0)
    accel_z = [_fly(backend, [1800] * 4, 1, 10 + i)["imu"]["accel_body"][2] for i in range(200)]
    assert max(accel_z) <= -9.5, max(accel_z)  # resting (-g) until lift-off, then climbing (below -g)
    assert min(accel_z) < -10.5  # it did lift off within the half second


def test_the_backend_warns_when_it_listens_wider_than_loopback(caplog):
    from sim.listen_warning import is_loopback, warn_if_exposed

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("") and not is_loopback("192.168.1.5")
    with caplog.at_level("WARNING"):
        assert not warn_if_exposed("127.0.0.1", "the test service")
        assert warn_if_exposed("0.0.0.0", "the test service")
    assert "the test service listens on 0.0.0.0, reachable from other machines" in caplog.text


def test_duplicates_restarts_and_garbage(backend):
    first = _fly(backend, [1000] * 4, 5, 0)
    again = _state(backend.handle(pack_servo_packet(RATE_HZ, 4, [1000] * 4)))
    assert again["timestamp"] == first["timestamp"] and backend.counters["duplicates"] == 1
    _fly(backend, [1800] * 4, 200, 5)
    assert backend.sim.state.position_world_m[2] > 0.5
    restarted = _state(backend.handle(pack_servo_packet(RATE_HZ, 0, [1000] * 4)))  # SITL restarted
    assert backend.counters["resets"] == 1 and restarted["position"][2] == pytest.approx(-0.12, abs=0.01)
    assert backend.handle(b"garbage") is None and backend.handle(b"") is None
    assert backend.counters["bad_packets"] == 2


def test_serves_over_udp_and_answers_the_sender():
    backend = JsonBackend(light_scenario())
    port = free_port(socket.SOCK_DGRAM)
    stop = threading.Event()
    thread = threading.Thread(target=backend.serve, args=(f"127.0.0.1:{port}",), kwargs={"stop_event": stop})
    thread.start()
    assert backend.listening.wait(5)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sitl:
            sitl.settimeout(2.0)
            sitl.sendto(b"not a servo packet", ("127.0.0.1", port))
            for frame in range(3):
                sitl.sendto(pack_servo_packet(RATE_HZ, frame, [1000] * 4), ("127.0.0.1", port))
                state = _state(sitl.recv(4096))
            assert state["timestamp"] == pytest.approx(3 / RATE_HZ)
        with pytest.raises(SitlJsonError, match="cannot listen"):
            JsonBackend(light_scenario()).serve(f"127.0.0.1:{port}", duration_s=0.1)
    finally:
        stop.set()
        thread.join(3)
        backend.close()

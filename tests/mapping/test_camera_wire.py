"""The camera stream's wire format: framing round trips, the truth record and the calibration survive it, bad
input is a clear error without a hang."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest

from mapping.camera_wire import (
    ACK,
    FRAME,
    MAGIC,
    Ack,
    CameraStreamError,
    PacketReader,
    ack_payload,
    frame_payload,
    hello_payload,
    pack,
    parse_ack,
    parse_frame,
    parse_hello,
    parse_tcp_url,
    parse_truth_record,
    rig_from_yaml,
    rig_to_yaml,
    truth_record,
)
from mapping.errors import VehicleError
from mapping.messages import Collision, NavState, StereoFrame
from sim.camera import rig_from_config
from tests.sim.autopilot.testing import light_scenario


def _frame(t_ns=123_000_000, shape=(6, 8, 3), seed=0) -> StereoFrame:
    rng = np.random.default_rng(seed)
    return StereoFrame(t_ns, rng.integers(0, 256, shape, np.uint8), rng.integers(0, 256, shape, np.uint8))


def _pair():
    a, b = socket.socketpair()
    return a, b, PacketReader(b, "test stream")


@pytest.mark.parametrize("shape", [(6, 8), (6, 8, 3)])
def test_frame_round_trip_keeps_images_time_and_truth(shape):
    frame = _frame(shape=shape)
    truth = {"T_world_body": np.eye(4).reshape(-1).tolist(), "crashed": False}
    back, truth_back = parse_frame(frame_payload(frame, truth))
    assert back.t_ns == frame.t_ns and truth_back == truth
    np.testing.assert_array_equal(back.image_left, frame.image_left)
    np.testing.assert_array_equal(back.image_right, frame.image_right)


def test_calibration_round_trips_through_the_hello_yaml():
    rig = rig_from_config(light_scenario().camera)
    back = rig_from_yaml(rig_to_yaml(rig))
    assert back.rate_hz == rig.rate_hz and back.cam0.width_px == rig.cam0.width_px
    np.testing.assert_allclose(back.cam0.K, rig.cam0.K, atol=1e-9)
    np.testing.assert_allclose(back.cam1.T_body_cam, rig.cam1.T_body_cam, atol=1e-12)
    assert back.baseline_m == pytest.approx(rig.baseline_m, abs=1e-12)


def test_ack_and_hello_round_trip_the_lockstep_fields():
    assert parse_ack(ack_payload(-5)) == Ack(-5)  # a client that sends no MAVLink
    assert parse_ack(ack_payload(2**40, 70_000, (255, 190))) == Ack(2**40, 70_000, (255, 190))
    assert parse_ack(b"\x00" * 9) is None
    rig = rig_from_config(light_scenario().camera)
    hello = parse_hello(hello_payload(rig, {"seed": 3}, lockstep=True), "test")
    assert hello.lockstep and hello.scenario == {"seed": 3} and hello.rig.cam0.width_px == rig.cam0.width_px
    assert not parse_hello(hello_payload(rig, None), "test").lockstep


def test_reader_splits_packets_that_arrive_in_pieces():
    a, b, reader = _pair()
    data = pack(FRAME, frame_payload(_frame())) + pack(ACK, struct.pack("<q", 7))

    def trickle():
        for i in range(0, len(data), 37):
            a.sendall(data[i : i + 37])
            time.sleep(0.001)

    thread = threading.Thread(target=trickle)
    thread.start()
    kind, payload = reader.read(5.0)
    assert kind == FRAME and parse_frame(payload)[0].t_ns == 123_000_000
    assert reader.read(5.0) == (ACK, struct.pack("<q", 7))
    thread.join()
    a.close()
    b.close()


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"GARBAGE-BYTES-ON-THE-WIRE", "bad packet magic"),
        (struct.pack("<4sBI", MAGIC, FRAME, 2**31), "exceeds"),
    ],
)
def test_garbage_is_a_clear_error(data, words):
    a, b, reader = _pair()
    a.sendall(data)
    start = time.monotonic()
    with pytest.raises(CameraStreamError, match=words):
        reader.read(5.0)
    assert time.monotonic() - start < 1.0
    a.close()
    b.close()


def test_truncated_packet_is_an_error_at_the_deadline_not_a_hang():
    a, b, reader = _pair()
    packet = pack(FRAME, frame_payload(_frame()))
    a.sendall(packet[: len(packet) // 2])
    start = time.monotonic()
    with pytest.raises(CameraStreamError, match="truncated packet"):
        reader.read(0.3)
    assert time.monotonic() - start < 1.5
    a.close()  # a closed connection mid-packet says so at once
    with pytest.raises(CameraStreamError, match="closed mid-packet"):
        reader.read(5.0)
    b.close()


def test_frame_with_sizes_that_do_not_add_up_is_rejected():
    payload = frame_payload(_frame())
    with pytest.raises(CameraStreamError, match="need"):
        parse_frame(payload[:-5])
    with pytest.raises(CameraStreamError, match="shorter than its header"):
        parse_frame(payload[:4])


def test_truth_record_round_trips_into_the_report_types():
    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 3.5]
    state = NavState(5_000_000, T, np.array([0.5, 0.0, -0.1]))
    hit = Collision(4_000_000, 7, "tree", (1.0, -2.0, 3.5), 1.25)
    back = parse_truth_record(truth_record(state, [hit], True), state.t_ns)
    assert back.crashed and back.collisions == (hit,)
    assert back.state.t_ns == state.t_ns
    np.testing.assert_array_equal(back.state.T_world_body, T)
    np.testing.assert_array_equal(back.state.velocity_world_mps, state.velocity_world_mps)
    assert parse_truth_record({}, 0) is None  # a camera without truth
    with pytest.raises(CameraStreamError, match="malformed truth record"):
        parse_truth_record({"crashed": False}, 0)


def test_tcp_urls_parse_and_bad_ones_are_vehicle_errors():
    assert parse_tcp_url("tcp:127.0.0.1:5770") == ("127.0.0.1", 5770)
    for url in ("udp:127.0.0.1:5770", "tcp:127.0.0.1", "tcp::5770", "tcp:127.0.0.1:99999"):
        with pytest.raises(VehicleError, match="expected tcp:HOST:PORT"):
            parse_tcp_url(url)

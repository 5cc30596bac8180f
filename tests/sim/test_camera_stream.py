"""The simulated camera stream: framing round trips, bad input is a clear error without a hang, every wait
has a deadline, and lockstep holds the served simulation until the client acknowledges."""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest

from mapping.messages import StereoFrame
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import AutopilotError, SimAutopilot
from sim.camera import rig_from_config
from sim.camera_stream import (
    ACK,
    FRAME,
    HELLO,
    MAGIC,
    CameraStreamClient,
    CameraStreamConfig,
    CameraStreamError,
    CameraStreamServer,
    PacketReader,
    frame_payload,
    pack,
    parse_frame,
    rig_from_yaml,
    rig_to_yaml,
)
from tests.sim.autopilot.testing import free_port, light_scenario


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


def _listener():
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    return sock, f"tcp:127.0.0.1:{sock.getsockname()[1]}"


def test_client_deadlines_when_the_camera_never_answers():
    with pytest.raises(CameraStreamError, match="cannot connect"):
        CameraStreamClient.connect(f"tcp:127.0.0.1:{free_port()}", timeout_s=0.5)
    listener, url = _listener()
    start = time.monotonic()
    with pytest.raises(CameraStreamError, match="no HELLO within"):
        CameraStreamClient.connect(url, timeout_s=0.5)  # accepted by the kernel, never a byte
    assert time.monotonic() - start < 2.0
    listener.close()


def test_client_deadline_when_frames_stop_and_errors_on_bad_hello():
    rig = rig_from_config(light_scenario().camera)
    listener, url = _listener()

    def serve(payload: bytes):
        conn, _ = listener.accept()
        conn.sendall(payload)
        time.sleep(1.0)
        conn.close()

    hello = pack(HELLO, json.dumps({"version": 1, "calibration_yaml": rig_to_yaml(rig)}).encode())
    thread = threading.Thread(target=serve, args=(hello,))
    thread.start()
    with CameraStreamClient.connect(url, timeout_s=2.0) as client:
        assert client.rig.cam0.width_px == rig.cam0.width_px and client.scenario is None
        start = time.monotonic()
        with pytest.raises(CameraStreamError, match="no frame within"):
            client.next_frame(0.3)
        assert time.monotonic() - start < 1.0
    thread.join()
    thread = threading.Thread(target=serve, args=(pack(HELLO, b"{not json"),))
    thread.start()
    with pytest.raises(CameraStreamError, match="malformed HELLO"):
        CameraStreamClient.connect(url, timeout_s=2.0)
    thread.join()
    listener.close()


def test_bad_urls_and_port_in_use():
    rig = rig_from_config(light_scenario().camera)
    for url in ("udp:127.0.0.1:5770", "tcp:127.0.0.1", "tcp::5770", "tcp:127.0.0.1:99999"):
        with pytest.raises(CameraStreamError, match="expected tcp:HOST:PORT"):
            CameraStreamServer(CameraStreamConfig(listen=url), rig)
    listener, url = _listener()
    with pytest.raises(CameraStreamError, match="address already in use"):
        CameraStreamServer(CameraStreamConfig(listen=url), rig)
    listener.close()


@pytest.mark.sim
def test_lockstep_holds_the_simulation_until_acknowledged_then_gives_up_at_the_deadline():
    scenario = light_scenario(camera_px=(64, 48))
    config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}", ack_timeout_s=1.0)
    listen = f"tcp:127.0.0.1:{free_port()}"
    with pytest.raises(AutopilotError, match="already in use"):
        blocker, url = _listener()
        try:
            SimAutopilot(scenario, listen, camera=config.model_copy(update={"listen": url}))
        finally:
            blocker.close()
    with SimAutopilot(scenario, listen, AutopilotConfig(sensor_streams=True), math.inf, camera=config) as ap:
        ap.start()
        client = CameraStreamClient.connect(config.listen, timeout_s=10.0)
        first = client.next_frame(10.0).frame
        time.sleep(0.5)  # no acknowledgement: the simulation waits right after the frame
        assert ap.sim.t_ns == first.t_ns + ap.sim.dt_ns
        client.ack(first.t_ns)
        second = client.next_frame(10.0).frame
        assert second.t_ns - first.t_ns == round(1e9 / scenario.camera.rate_hz)
        assert client.scenario["seed"] == scenario.seed
        time.sleep(1.6)  # past ack_timeout_s: counted, and the simulation goes on
        assert ap.camera.counters["ack_timeouts"] >= 1
        assert ap.sim.t_ns > second.t_ns + ap.sim.dt_ns
        client.close()


@pytest.mark.sim
def test_lockstep_one_frame_ahead_runs_on_to_the_next_frame_and_holds_there():
    scenario = light_scenario(camera_px=(64, 48))
    config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}", frames_ahead=1)
    listen = f"tcp:127.0.0.1:{free_port()}"
    with SimAutopilot(scenario, listen, speedup=math.inf, camera=config) as ap:
        ap.start()
        with CameraStreamClient.connect(config.listen, timeout_s=10.0) as client:
            first = client.next_frame(10.0).frame
            second = client.next_frame(10.0).frame  # sent although the first is not acknowledged
            time.sleep(0.5)
            assert ap.sim.t_ns == second.t_ns + ap.sim.dt_ns
            client.ack(first.t_ns)
            assert client.next_frame(10.0).frame.t_ns > second.t_ns

"""The companion's camera client: every wait has a deadline, a malformed HELLO is a clear error."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from mapping.camera_wire import HELLO, VERSION, CameraStreamError, pack, rig_to_yaml
from mission.vehicle.camera_client import CameraStreamClient
from sim.camera import rig_from_config
from tests.sim.autopilot.testing import free_port, light_scenario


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

    hello = pack(HELLO, json.dumps({"version": VERSION, "calibration_yaml": rig_to_yaml(rig)}).encode())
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

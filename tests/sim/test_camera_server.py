"""The simulated camera's server: bad addresses are clear errors, and lockstep holds the served simulation
until the client has connected, until it acknowledges, and until the MAVLink messages its acknowledgement
counts have arrived, each wait with its deadline."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from mapping.camera_wire import CameraStreamError
from mapping.messages import StereoFrame
from mission.vehicle.camera_client import CameraStreamClient
from mission.vehicle.connection import Connection
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import AutopilotError, SimAutopilot
from sim.camera import rig_from_config
from sim.camera_server import CameraStreamConfig, CameraStreamServer
from tests.sim.autopilot.testing import free_port, light_scenario


def _listener():
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    return sock, f"tcp:127.0.0.1:{sock.getsockname()[1]}"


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


def _poll_until_connected(server: CameraStreamServer, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not server.connected and time.monotonic() < deadline:
        server.poll()
        time.sleep(0.01)


def test_frames_ahead_consumes_one_acknowledgement_per_frame_however_early_they_come():
    rig = rig_from_config(light_scenario(camera_px=(64, 48)).camera)
    config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}", frames_ahead=1, connect_timeout_s=0.0)
    server = CameraStreamServer(config, rig)
    image = np.zeros((48, 64), np.uint8)
    accepting = threading.Thread(target=_poll_until_connected, args=(server,), daemon=True)
    accepting.start()  # the server answers with HELLO, which connect() waits for
    try:
        with CameraStreamClient.connect(config.listen, timeout_s=10.0) as client:
            accepting.join(10.0)
            for t_ns in (0, 100):
                server.send_frame(StereoFrame(t_ns, image, image))
                client.next_frame(10.0)
            assert server.must_wait()  # two frames out, none acknowledged: held at the second
            client.ack(0, 5, (255, 190))
            client.ack(100, 9, (255, 190))  # a fast client: the next frame's acknowledgement already
            deadline = time.monotonic() + 10.0
            while server.counters["acks"] < 2 and time.monotonic() < deadline:
                server.read_acks(0.1)
            # The hold at the second frame is released by the first frame's acknowledgement only.
            assert not server.must_wait() and server.mavlink_expected == ((255, 190), 5)
            assert server.acks_consumed == 1
            server.send_frame(StereoFrame(200, image, image))
            assert not server.must_wait() and server.mavlink_expected == ((255, 190), 9)
            server.send_frame(StereoFrame(300, image, image))
            assert server.must_wait() and server.acks_consumed == 2
    finally:
        server.close()


@pytest.mark.sim
def test_lockstep_starts_with_the_client_and_waits_for_the_mavlink_its_ack_counts():
    scenario = light_scenario(camera_px=(64, 48))
    config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}", ack_timeout_s=1.0)
    listen = f"tcp:127.0.0.1:{free_port()}"
    with SimAutopilot(scenario, listen, AutopilotConfig(sensor_streams=True), math.inf, camera=config) as ap:
        ap.start()
        connection = Connection.open(listen, timeout_s=10.0, heartbeat_timeout_s=10.0)
        try:
            connection.set_gcs_heartbeat(False)  # only the messages this test sends
            time.sleep(0.3)
            assert ap.sim.t_ns == 0  # MAVLink alone does not start a lockstep simulation
            with CameraStreamClient.connect(config.listen, timeout_s=10.0) as client:
                assert client.lockstep
                first = client.next_frame(10.0).frame
                assert first.t_ns == 0  # the client's first frame is the simulation's first
                # The ack counts one message more than has been sent: the simulation waits for it.
                client.ack(first.t_ns, connection.messages_sent + 1, connection.source)
                time.sleep(0.3)
                assert ap.sim.t_ns == first.t_ns + ap.sim.dt_ns
                connection.io.send_gcs_heartbeat()
                second = client.next_frame(10.0).frame
                assert second.t_ns == round(1e9 / scenario.camera.rate_hz)
                # One never sent: given up on (counted) after ack_timeout_s, and the simulation goes on.
                client.ack(second.t_ns, connection.messages_sent + 1, connection.source)
                start = time.monotonic()
                third = client.next_frame(10.0).frame
                assert 0.9 < time.monotonic() - start < 3.0 and third.t_ns > second.t_ns
                assert ap.counters["mavlink_wait_timeouts"] == 1
                assert ap.camera.counters["ack_timeouts"] == 0
        finally:
            connection.close()


@pytest.mark.sim
def test_lockstep_start_gives_up_on_a_client_that_never_connects():
    scenario = light_scenario(camera_px=(64, 48))
    config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}", connect_timeout_s=0.5)
    with SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", speedup=math.inf, camera=config) as ap:
        ap.start()
        # Given up on after 0.5 s, then the simulation runs on: waited for with a deadline, not a fixed
        # sleep (on a loaded 2-core machine its first steps took longer than the 1 s once allowed).
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and not (
            ap.sim.t_ns > 0 and ap.camera.counters["frames_dropped"] > 0
        ):
            time.sleep(0.05)
        assert ap.camera.counters["connect_timeouts"] == 1 and ap.sim.t_ns > 0
        assert ap.camera.counters["frames_dropped"] > 0

"""Vehicle against the sim autopilot: connection errors, missions, other system ids, link loss."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from mission.vehicle.connection import VehicleLinkError, VehicleTimeoutError
from mission.vehicle.mavlink_io import mavlink, mavutil
from mission.vehicle.mission_transfer import MissionItem
from mission.vehicle.vehicle import Vehicle
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import SimAutopilot
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def scenario():
    return light_scenario()


def test_a_vehicle_that_never_answers_times_out_naming_the_heartbeat():
    url = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    start = time.monotonic()
    with pytest.raises(VehicleTimeoutError, match=f"no HEARTBEAT from a vehicle on {url}"):
        Vehicle.connect(url, timeout_s=0.5)
    assert time.monotonic() - start < 2.0


def test_unopenable_links_are_clear_errors():
    with pytest.raises(VehicleLinkError, match="cannot open vehicle link tcp:127.0.0.1"):
        Vehicle.connect(f"tcp:127.0.0.1:{free_port()}", timeout_s=0.5)  # nothing listens: refused
    with pytest.raises(VehicleLinkError, match="does not exist"):
        Vehicle.connect("/dev/no-such-radio", timeout_s=0.5)
    with pytest.raises(VehicleLinkError, match="SCHEME:HOST:PORT"):
        Vehicle.connect("udp:14550", timeout_s=0.5)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        url = f"udpin:127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises((VehicleLinkError, VehicleTimeoutError)):
            Vehicle.connect(url, timeout_s=0.5)


def test_commands_time_out_with_the_command_name_when_nobody_acks():
    """A fake vehicle that sends heartbeats (and junk, and another system's heartbeats) but never acks."""
    port = free_port(socket.SOCK_DGRAM)
    stop = threading.Event()

    def fake_vehicle():
        me = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=2, source_component=1)
        cycle = 0
        while not stop.is_set():
            cycle += 1
            try:
                me.mav.heartbeat_send(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3
                )
                other.mav.heartbeat_send(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 9, 4
                )
                # The truncated frame claims 32 payload bytes, so the parser swallows the next datagram
                # (this vehicle's next heartbeat) into it: sent every cycle, no heartbeat of system 1
                # would parse after the first. Every third cycle keeps garbage on the link.
                if cycle % 3 == 0:
                    me.write(b"\xfd\x20garbage-and-a-truncated-frame")
            except OSError:
                pass  # sent before the client's udpin socket was bound (ICMP refused): keep sending
            time.sleep(0.1)
        me.close()
        other.close()

    thread = threading.Thread(target=fake_vehicle, daemon=True)
    thread.start()
    try:
        with Vehicle.connect(f"udpin:127.0.0.1:{port}", timeout_s=3, target_system=1) as v:
            start = time.monotonic()
            with pytest.raises(
                VehicleTimeoutError, match="COMMAND_ACK for MAV_CMD_COMPONENT_ARM_DISARM.*3 tries"
            ) as timed_out:
                v.action.arm()
            assert timed_out.value.origin == "MAV_CMD_COMPONENT_ARM_DISARM"
            assert time.monotonic() - start < 3 * 1.0 + 3.0  # 3 tries of 1 s: no hang (slack: shared CPU)
            # system 2's LAND/armed heartbeats were ignored
            assert v.telemetry.mode == "GUIDED" and not v.telemetry.armed
            assert v.connection.ignored_other_system > 0 and v.connection.io.counters["bad_data"] > 0
    finally:
        stop.set()
        thread.join(2)


def test_link_loss_is_detected_and_ends_waits(scenario):
    listen = f"tcp:127.0.0.1:{free_port()}"
    ap = SimAutopilot(scenario, listen, speedup=10).start()
    try:
        v = Vehicle.connect(listen, heartbeat_timeout_s=0.5)
        assert v.connection.link_ok
        ap.stop()  # the vehicle goes silent
        with pytest.raises(VehicleLinkError, match="heartbeat of system 1 lost"):
            v.telemetry.wait_relative_altitude(50.0, 0.1, timeout_s=10)
        assert not v.connection.link_ok
        v.close()
    finally:
        ap.close()


def test_mission_upload_download_and_auto_flight(scenario):
    listen = f"tcp:127.0.0.1:{free_port()}"
    with (
        SimAutopilot(scenario, listen, AutopilotConfig(), speedup=10).start() as ap,
        Vehicle.connect(listen) as v,
    ):
        plane = ap.sim.tangent_plane
        corners = [(8.0, 0.0), (8.0, 8.0)]
        latlon = [plane.to_wgs84(np.array([e, n, 0.0]))[:2] for e, n in corners]
        items = [MissionItem.takeoff(6.0)]
        items += [MissionItem.waypoint(lat, lon, 6.0) for lat, lon in latlon]
        items += [MissionItem.return_to_launch()]
        v.mission.upload(items)
        back = v.mission.download()
        assert [i.command for i in back] == [i.command for i in items]
        for sent, got in zip(items, back, strict=True):
            assert got.latitude_deg == pytest.approx(sent.latitude_deg, abs=1e-7)
            assert got.longitude_deg == pytest.approx(sent.longitude_deg, abs=1e-7)
            assert got.altitude_m == pytest.approx(sent.altitude_m)
        v.action.set_mode("GUIDED")
        v.action.arm()
        v.action.set_mode("AUTO")
        reached = []
        deadline = time.monotonic() + 40
        while ap.logic.armed and time.monotonic() < deadline:
            position = ap.sim.state.position_world_m
            for i, (e, n) in enumerate(corners):
                if np.hypot(position[0] - e, position[1] - n) < ap.config.wp_radius_m and i not in reached:
                    reached.append(i)
            time.sleep(0.01)
        assert reached == [0, 1]
        assert not ap.logic.armed and ap.sim.landed and not ap.sim.collisions
        assert np.linalg.norm(ap.sim.state.position_world_m[:2] - ap.logic.home_world_m[:2]) < 1.0
        v.mission.clear()
        assert v.mission.download() == []


def test_mission_upload_to_a_silent_vehicle_names_the_missing_step():
    port = free_port(socket.SOCK_DGRAM)
    stop = threading.Event()

    def heartbeats_only():
        me = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        while not stop.is_set():
            me.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3)
            time.sleep(0.1)
        me.close()

    thread = threading.Thread(target=heartbeats_only, daemon=True)
    thread.start()
    try:
        with Vehicle.connect(f"udpin:127.0.0.1:{port}", timeout_s=3) as v:
            with pytest.raises(VehicleTimeoutError, match="MISSION_REQUEST_INT.*after MISSION_COUNT"):
                v.mission.upload([MissionItem.takeoff(5.0)], timeout_s=0.2)
            with pytest.raises(VehicleTimeoutError, match="MISSION_COUNT"):
                v.mission.download(timeout_s=0.2)
    finally:
        stop.set()
        thread.join(2)

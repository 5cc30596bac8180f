"""The simulated ArduCopter over real MAVLink on loopback: a pymavlink client against the sim autopilot."""

from __future__ import annotations

import argparse
import math
import socket
import threading
import time

import numpy as np
import pytest

from mapping.errors import VehicleError
from mapping.frames import make_transform, rotation_from_rpy
from mapping.messages import NavState
from mission.vehicle.connection import ArmingError, CommandRejectedError, VehicleTimeoutError
from mission.vehicle.vehicle import Vehicle
from sim.autopilot.cli import add_subcommand, run
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.connection import AutopilotError, mavlink, mavutil, mavutil_listen_url
from sim.autopilot.modes import CopterMode
from sim.autopilot.server import SimAutopilot
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim
SPEEDUP = 10.0


@pytest.fixture(scope="module")
def scenario():
    return light_scenario()


def _autopilot(scenario, listen=None, **config):
    listen = listen or f"tcp:127.0.0.1:{free_port()}"
    return SimAutopilot(scenario, listen, AutopilotConfig(**config), speedup=SPEEDUP).start()


def _client_url(listen: str) -> str:
    scheme, host, port = listen.split(":")
    return f"tcp:{host}:{port}" if scheme == "tcp" else f"udpout:{host}:{port}"


def _sample(vehicle: Vehicle, duration_s: float, period_s: float = 0.02) -> list:
    samples, end = [], time.monotonic() + duration_s
    while time.monotonic() < end:
        samples.append(vehicle.telemetry.snapshot())
        time.sleep(period_s)
    return samples


def test_guided_takeoff_square_rtl_land(scenario):
    """Figure: arm, take off to 10 m (settles within 0.3 m), square within 0.5 m of each corner, RTL, land."""
    with _autopilot(scenario) as ap, Vehicle.connect(_client_url(ap.listen), timeout_s=10) as v:
        assert v.telemetry.mode == "STABILIZE" and not v.telemetry.armed
        v.action.set_mode("GUIDED")
        v.action.arm()
        v.action.takeoff(10.0)
        v.telemetry.wait_relative_altitude(10.0, 0.3, timeout_s=20)
        time.sleep(0.3)  # 3 simulated seconds to settle, then every sample must be in the band
        heights = [t.relative_altitude_m for t in _sample(v, 0.4)]
        assert max(abs(h - 10.0) for h in heights) <= 0.3, heights
        z = ap.logic.home_world_m[2] + 10.0
        for east, north in [(10, 0), (10, 10), (0, 10), (0, 0)]:
            corner = np.array([east, north, z], dtype=float)
            v.offboard.set_position_enu(corner)
            v.telemetry.wait_position_enu(corner, 0.5, timeout_s=20)
            time.sleep(0.2)
            errors = [np.linalg.norm(t.position_enu_m - corner) for t in _sample(v, 0.2)]
            assert max(errors) <= 0.5, (corner, errors)
            assert np.linalg.norm(ap.sim.state.position_world_m - corner) <= 0.5  # ground truth agrees
        v.action.return_to_launch()
        v.telemetry.wait_disarmed(timeout_s=60)
        assert ap.sim.landed and not ap.sim.collisions
        assert np.linalg.norm(ap.sim.state.position_world_m[:2] - ap.logic.home_world_m[:2]) < 1.0
        assert "Land complete: Disarming" in v.connection.statustexts()
        assert ap.error is None


def test_pymavlink_mavutil_as_ground_station(scenario):
    """A plain mavutil client (pymavlink's own GCS helpers, over UDP) can change mode, arm and take off."""
    listen = f"udp:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    with _autopilot(scenario, listen) as ap:
        gcs = mavutil.mavlink_connection(_client_url(listen), source_system=255)
        try:
            gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert gcs.wait_heartbeat(timeout=5) is not None
            assert gcs.flightmode == "STABILIZE"
            gcs.set_mode(gcs.mode_mapping()["GUIDED"])
            gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            gcs.arducopter_arm()
            gcs.motors_armed_wait()
            gcs.mav.command_long_send(
                gcs.target_system, gcs.target_component, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5.0
            )
            deadline, height = time.monotonic() + 20, 0.0
            while time.monotonic() < deadline and height < 4.5:
                msg = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1)
                height = msg.relative_alt * 1e-3 if msg else height
            assert height >= 4.5 and gcs.flightmode == "GUIDED" and gcs.motors_armed()
        finally:
            gcs.close()
        assert ap.error is None


def test_gcs_heartbeat_loss_triggers_failsafe_within_timeout(scenario):
    timeout_s = 1.5
    with (
        _autopilot(scenario, gcs_failsafe_timeout_s=timeout_s) as ap,
        Vehicle.connect(_client_url(ap.listen)) as v,
    ):
        v.action.set_mode("GUIDED")
        v.action.arm()
        v.action.takeoff(5.0)
        v.telemetry.wait_relative_altitude(5.0, 0.5, timeout_s=20)
        time.sleep(timeout_s + 0.5)  # heartbeats flowing: no failsafe
        assert v.telemetry.mode == "GUIDED" and not ap.logic.failsafe_active
        v.connection.set_gcs_heartbeat(False)
        stopped = time.monotonic()
        v.telemetry.wait_mode("RTL", timeout_s=timeout_s + 3.0)
        engaged_after_s = time.monotonic() - stopped
        # The last heartbeat went out up to 1 s before we stopped them; the vehicle checks every step.
        assert timeout_s - 1.0 <= engaged_after_s <= timeout_s + 0.5, engaged_after_s
        assert "GCS Failsafe" in v.connection.statustexts() and ap.logic.failsafe_active
        v.telemetry.wait_disarmed(timeout_s=60)  # RTL brings it home and lands
        assert ap.sim.landed and not ap.sim.collisions


def test_prearm_failures_and_refused_modes_are_reported(scenario):
    with _autopilot(scenario) as ap, Vehicle.connect(_client_url(ap.listen)) as v:
        ap.logic.injected_prearm_failures.append("Compass not calibrated")
        with pytest.raises(ArmingError) as refused:
            v.action.arm()
        assert "PreArm: Compass not calibrated" in refused.value.reasons
        assert "Compass not calibrated" in str(refused.value)
        assert refused.value.origin == "MAV_CMD_COMPONENT_ARM_DISARM"  # what failed, as MAVSDK's ActionError
        assert refused.value.result_code == mavlink.MAV_RESULT_FAILED
        assert refused.value.result == "MAV_RESULT_FAILED" and isinstance(refused.value, VehicleError)
        ap.logic.injected_prearm_failures.clear()
        with pytest.raises(CommandRejectedError, match="UNSUPPORTED"):
            v.action.set_mode("ACRO")
        with pytest.raises(CommandRejectedError, match="mission"):
            v.action.set_mode("AUTO")  # no mission uploaded
        with pytest.raises(ValueError, match="unknown ArduCopter mode"):
            v.action.set_mode("HOVER")
        v.action.set_mode("RTL")
        with pytest.raises(ArmingError) as refused:
            v.action.arm()
        assert "Arm: Mode not armable" in refused.value.reasons
        v.action.set_mode("GUIDED")
        with pytest.raises(CommandRejectedError):
            v.action.takeoff(10.0)  # not armed
        assert not v.telemetry.armed and ap.sim.landed


def test_garbage_truncated_packets_and_other_system_ids(scenario):
    rng = np.random.default_rng(3)
    with _autopilot(scenario) as ap, Vehicle.connect(_client_url(ap.listen)) as v:
        link = v.connection.io
        link.write_raw(rng.integers(0, 256, 2000, dtype=np.uint8).tobytes())
        good = link.conn.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(link.conn.mav)
        link.write_raw(good[: len(good) // 2])  # a truncated packet, then garbage with MAVLink start bytes
        link.write_raw(bytes([0xFD, 0x09, 0x00, 0x00, 0xFE, 0x05]) * 50)
        assert not ap.logic.armed
        # A command for another system must be ignored: no ack, no action. (Sent a few times: the parser
        # may swallow the first message after garbage while it resynchronises, which is why commands retry.)
        for _ in range(3):
            link.send(
                "COMMAND_LONG",
                target_system=7,
                target_component=1,
                command=400,
                confirmation=0,
                param1=1,
                param2=0,
                param3=0,
                param4=0,
                param5=0,
                param6=0,
                param7=0,
            )
            time.sleep(0.1)
        time.sleep(0.2)
        assert not ap.logic.armed and ap.counters["other_system"] >= 1
        v.action.set_mode("GUIDED")  # still understood after all that
        v.action.arm()
        assert ap.logic.armed and ap.counters["bad_data"] > 0 and ap.error is None


@pytest.mark.parametrize("scheme", ["tcp", "udp"])
def test_port_already_in_use_is_a_clear_error(scenario, scheme):
    kind = socket.SOCK_STREAM if scheme == "tcp" else socket.SOCK_DGRAM
    listen = f"{scheme}:127.0.0.1:{free_port(kind)}"
    with _autopilot(scenario, listen):
        with pytest.raises(AutopilotError, match="already in use|in use"):
            SimAutopilot(scenario, listen)


def test_bad_listen_urls():
    for url in ["tcp:5760", "serial:/dev/null:1", "tcp:127.0.0.1:notaport", "udp:127.0.0.1:70000"]:
        with pytest.raises(AutopilotError, match="listen URL"):
            mavutil_listen_url(url)
    assert mavutil_listen_url("tcp:127.0.0.1:5760") == "tcpin:127.0.0.1:5760"


def test_signed_link_refuses_unsigned_commands(scenario):
    key = bytes(range(32))
    with _autopilot(scenario, signing_key_hex=key.hex()) as ap:
        with Vehicle.connect(_client_url(ap.listen), signing_key=key) as v:
            v.action.set_mode("GUIDED")
            assert ap.logic.mode is CopterMode.GUIDED
        with Vehicle.connect(_client_url(ap.listen)) as unsigned:
            with pytest.raises(VehicleTimeoutError, match="COMMAND_ACK for MAV_CMD_DO_SET_MODE"):
                unsigned.connection.command_long(
                    mavlink.MAV_CMD_DO_SET_MODE, [1, CopterMode.LOITER], timeout_s=0.3, retries=2
                )
        assert ap.logic.mode is CopterMode.GUIDED


def test_telemetry_matches_ground_truth_in_sylvan_frames(scenario):
    with _autopilot(scenario) as ap, Vehicle.connect(_client_url(ap.listen)) as v:
        v.connection.wait_message("HIGHRES_IMU")
        imu = v.telemetry.imu_sample()
        assert imu.specific_force_body_mps2[2] == pytest.approx(9.81, abs=0.3)  # FLU: +g up at rest
        v.action.set_mode("GUIDED")
        v.action.arm()
        v.action.takeoff(4.0)
        v.telemetry.wait_relative_altitude(4.0, 0.3, timeout_s=20)
        target = np.array([3.0, -2.0, ap.logic.home_world_m[2] + 4.0])
        v.offboard.set_position_enu(target, yaw_enu_rad=0.8)
        v.telemetry.wait_position_enu(target, 0.2, timeout_s=20)
        time.sleep(0.5)
        ap.stop()  # freeze the vehicle so telemetry and truth are from the same instant
        time.sleep(0.1)
        t = v.telemetry.snapshot()
        truth = ap.sim.state
        assert np.allclose(t.position_enu_m, truth.position_world_m, atol=0.05)
        assert np.allclose(t.R_world_body, truth.R_world_body, atol=0.01)
        assert math.atan2(t.R_world_body[1, 0], t.R_world_body[0, 0]) == pytest.approx(0.8, abs=0.03)
        assert t.gps_fix_type == 3 and t.relative_altitude_m == pytest.approx(4.0, abs=0.3)
        lat, lon, _ = ap.sim.tangent_plane.to_wgs84(truth.position_world_m)
        assert t.latitude_deg == pytest.approx(lat, abs=1e-6) and t.longitude_deg == pytest.approx(
            lon, abs=1e-6
        )


def test_odometry_round_trips_to_the_autopilot(scenario):
    with _autopilot(scenario) as ap, Vehicle.connect(_client_url(ap.listen)) as v:
        T = make_transform(rotation_from_rpy(0.1, -0.2, 2.0), [4.0, -3.0, 7.0])
        state = NavState(123_000_000, T, np.array([1.0, 2.0, -0.5]))
        v.external_nav.send_odometry(state)
        deadline = time.monotonic() + 3
        while ap.odometry is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ap.odometry is not None
        assert np.allclose(ap.odometry.T_world_body, T, atol=1e-5)
        assert np.allclose(ap.odometry.velocity_world_mps, [1.0, 2.0, -0.5], atol=1e-5)


def test_serve_run_and_cli_registration():
    listen = f"tcp:127.0.0.1:{free_port()}"
    result = {}
    thread = threading.Thread(target=lambda: result.update(run(listen, speedup=5.0, duration_s=4.0)))
    thread.start()
    try:
        with Vehicle.connect(listen, timeout_s=10) as v:  # the default world: texture build takes a moment
            v.action.set_mode("LOITER")
    finally:
        thread.join(15)
    assert result["mode"] == "LOITER" and result["received"] > 0 and not result["armed"]
    parser = argparse.ArgumentParser(prog="sylvan")
    add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sim", "serve", "--listen", "udp:127.0.0.1:14550", "--seed", "3"])
    assert args.listen == "udp:127.0.0.1:14550" and args.seed == 3 and args.func.__name__ == "_cmd_serve"
    args = parser.parse_args(["sim", "sitl-json", "--listen", "127.0.0.1:9002"])
    assert args.func.__name__ == "_cmd_json_backend"

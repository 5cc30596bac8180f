"""The simulated ArduCopter's answers on the wire (a pymavlink ground station over loopback TCP): parameters,
COMMAND_ACK results, mission transfer rules, MAVFTP refusal, SYS_STATUS flags, GUIDED items, mission end."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from mapping.errors import ConfigError
from sim.autopilot.connection import mavlink, mavutil
from sim.autopilot.ftp import ERR_FILE_NOT_FOUND, HEADER, OP_NAK, OP_OPEN_FILE_RO
from sim.autopilot.server import SimAutopilot
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim
SPEEDUP = math.inf  # free-running: the waits are on the vehicle's own messages
DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def scenario():
    return light_scenario()


class Gcs:
    """A pymavlink ground station on the vehicle's TCP port; every wait has a deadline."""

    def __init__(self, listen: str) -> None:
        self.link = mavutil.mavlink_connection(listen, source_system=255)  # tcp: connects
        self.link.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert self.link.wait_heartbeat(timeout=DEADLINE_S) is not None
        self.texts: list[str] = []

    def wait(self, kind: str, condition=lambda m: True, timeout_s: float = DEADLINE_S):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.link.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if msg.get_type() == kind and condition(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.link.mav.command_long_send(1, 1, command, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == command).result

    def command_int(self, command: int, frame: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0) -> int:
        self.link.mav.command_int_send(1, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z)
        return self.wait("COMMAND_ACK", lambda m: m.command == command).result

    def upload(self, items: list[tuple]) -> int:
        """Uploads (frame, command, p1, p2, x, y, z) items after a home placeholder; returns the ACK type."""
        rows = [(mavlink.MAV_FRAME_GLOBAL, 16, 0, 0, 0, 0, 0.0), *items]
        self.link.mav.mission_count_send(1, 1, len(rows), 0)
        while True:
            msg = self._next_request_or_ack()
            if msg.get_type() == "MISSION_ACK":
                return msg.type
            frame, command, p1, p2, x, y, z = rows[msg.seq]
            self.link.mav.mission_item_int_send(1, 1, msg.seq, frame, command, 0, 1, p1, p2, 0, 0, x, y, z, 0)

    def _next_request_or_ack(self):
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            msg = self.link.recv_match(
                type=["MISSION_REQUEST_INT", "MISSION_ACK", "STATUSTEXT"], blocking=True, timeout=0.1
            )
            if msg is not None and msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            elif msg is not None:
                return msg
        raise AssertionError("no MISSION_REQUEST_INT or MISSION_ACK")

    def download(self) -> list:
        self.link.mav.mission_request_list_send(1, 1, 0)
        count = self.wait("MISSION_COUNT").count
        items = []
        for seq in range(count):
            self.link.mav.mission_request_int_send(1, 1, seq, 0)
            items.append(self.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s))
        self.link.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, 0)
        return items

    def param(self, name: str) -> float:
        self.link.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name).param_value

    def close(self) -> None:
        self.link.close()


@pytest.fixture
def served(scenario):
    with SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", speedup=SPEEDUP).start() as ap:
        gcs = Gcs(ap.listen)
        try:
            yield ap, gcs
        finally:
            gcs.close()
        assert ap.error is None


def test_parameter_table_has_arducopter_names_units_and_defaults(served):
    ap, gcs = served
    gcs.link.mav.param_request_list_send(1, 1)
    first = gcs.wait("PARAM_VALUE")
    values = {first.param_id: first.param_value}
    while len(values) < first.param_count:
        msg = gcs.wait("PARAM_VALUE")
        assert msg.param_count == first.param_count
        values[msg.param_id] = msg.param_value
    expected = {  # ArduCopter 4.x defaults, in its units (cm/s, cm, m)
        "WPNAV_SPEED": 500,
        "WPNAV_SPEED_UP": 250,
        "WPNAV_SPEED_DN": 150,
        "WPNAV_ACCEL": 250,
        "WPNAV_RADIUS": 200,
        "WP_YAW_BEHAVIOR": 2,
        "RTL_ALT": 1500,
        "RTL_SPEED": 0,
        "LAND_SPEED": 50,
        "ARMING_CHECK": 1,
        "FS_THR_ENABLE": 1,
        "FENCE_ENABLE": 0,
        "FENCE_TYPE": 7,
        "FENCE_ACTION": 1,
        "FENCE_RADIUS": 300,
        "FENCE_ALT_MAX": 100,
        "BATT_CAPACITY": 3300,
        "BATT_LOW_VOLT": 10.5,
        "BATT_FS_LOW_ACT": 0,
    }
    assert {name: values[name] for name in expected} == pytest.approx(expected)


def test_param_set_is_honoured_and_out_of_range_refused_with_the_range(served):
    ap, gcs = served
    gcs.link.mav.param_set_send(1, 1, b"WPNAV_SPEED", 5000.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED").param_value == 500.0
    gcs.wait("STATUSTEXT", lambda m: "20 to 2000 cm/s" in m.text)
    gcs.link.mav.param_set_send(1, 1, b"WPNAV_SPEED", 750.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED").param_value == 750.0
    assert ap.config.wp_speed_mps == pytest.approx(7.5)  # the behaviour reads the new value
    gcs.link.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait("STATUSTEXT", lambda m: "NO_SUCH_PARAM: no such parameter" in m.text)
    gcs.link.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 5.0, mavlink.MAV_PARAM_TYPE_INT8)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "FS_GCS_ENABLE").param_value == 5.0
    assert ap.config.gcs_failsafe_action == "land"


def test_parameters_persist_per_vehicle(scenario, tmp_path):
    first, second = tmp_path / "vehicle1.json", tmp_path / "vehicle2.json"
    with SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", params_path=first) as ap:
        assert ap.params.set("WPNAV_SPEED", 320) == ""
        assert "out of range" in ap.params.set("RTL_ALT", 10)
    assert json.loads(first.read_text())["WPNAV_SPEED"] == 320
    with SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", params_path=first) as ap:
        assert ap.params.values()["WPNAV_SPEED"] == 320 and ap.config.wp_speed_mps == pytest.approx(3.2)
    with SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", params_path=second) as ap:
        assert ap.params.values()["WPNAV_SPEED"] == 500  # another vehicle keeps its own
    second.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="vehicle2.json"):
        SimAutopilot(scenario, f"tcp:127.0.0.1:{free_port()}", params_path=second)


def test_every_command_gets_the_ack_arducopter_sends(served):
    ap, gcs = served
    relative = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert gcs.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert gcs.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0) == mavlink.MAV_RESULT_FAILED  # STABILIZE
    lat, lon = round(46.5 * 1e7), round(7.9 * 1e7)
    reposition = mavlink.MAV_CMD_DO_REPOSITION
    assert (
        gcs.command_int(reposition, relative, -1, 0, 0, float("nan"), lat, lon, 10)
        == mavlink.MAV_RESULT_FAILED
    )
    assert (
        gcs.command_int(reposition, relative, -1, 1, 0, 0, round(95e7), lon, 10) == mavlink.MAV_RESULT_DENIED
    )
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_FAILED
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS) == 0
    gcs.wait("BATTERY_STATUS")
    assert gcs.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == mavlink.MAV_RESULT_UNSUPPORTED
    assert "Simulation: no reboot" in gcs.texts
    assert gcs.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 5) == mavlink.MAV_RESULT_FAILED  # no mission


def test_mission_rules_frames_and_malformed_items(served):
    ap, gcs = served
    rel, mission_frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_MISSION
    lat, lon = round(46.5001 * 1e7), round(7.9001 * 1e7)
    good = [
        (rel, 16, 0, 0, lat, lon, 10.0),
        (mission_frame, 178, 1, 3.0, 0, 0, 0.0),
        (rel, 16, 0, 0, lat, lon + 10, 10),
    ]
    assert gcs.upload(good) == mavlink.MAV_MISSION_ACCEPTED  # MAVSDK's DO_CHANGE_SPEED in MAV_FRAME_MISSION
    bad_latitude = [good[0], (rel, 16, 0, 0, round(95e7), lon, 10.0)]
    assert gcs.upload(bad_latitude) == mavlink.MAV_MISSION_INVALID_PARAM5_X
    assert any("item 2: latitude" in text for text in gcs.texts)
    assert gcs.upload([(rel, 31000, 0, 0, 0, 0, 0.0)]) == mavlink.MAV_MISSION_UNSUPPORTED
    assert (
        gcs.upload([(mavlink.MAV_FRAME_LOCAL_ENU, 16, 0, 0, 0, 0, 5.0)])
        == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    )
    items = gcs.download()  # the refused uploads left the good mission in place
    assert [m.command for m in items] == [16, 16, 178, 16]
    home = items[0]
    assert home.frame == mavlink.MAV_FRAME_GLOBAL  # absolute altitude, as ArduPilot reports home
    home_lat, home_lon, home_alt = ap.sim.tangent_plane.to_wgs84(ap.logic.home_world_m)
    assert (home.x, home.y) == (round(home_lat * 1e7), round(home_lon * 1e7))
    assert home.z == pytest.approx(home_alt, abs=0.01)
    assert items[1].frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT and (items[1].x, items[1].y) == (lat, lon)
    assert items[2].param2 == 3.0
    gcs.link.mav.mission_clear_all_send(1, 1, 0)
    assert gcs.wait("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    assert len(gcs.download()) == 1  # home stays


def test_mavftp_is_refused_at_once(served):
    ap, gcs = served
    request = HEADER.pack(7, 0, OP_OPEN_FILE_RO, 20, 0, 0, 0, 0) + b"@PARAM/param.pck"
    sent = time.monotonic()
    gcs.link.mav.file_transfer_protocol_send(0, 1, 1, list(request.ljust(251, b"\0")))
    reply = gcs.wait("FILE_TRANSFER_PROTOCOL", timeout_s=1.0)
    assert time.monotonic() - sent < 0.5
    seq, _, opcode, size, req_opcode, *_ = HEADER.unpack_from(bytes(reply.payload))
    assert (seq, opcode, size, req_opcode) == (8, OP_NAK, 1, OP_OPEN_FILE_RO)
    assert reply.payload[HEADER.size] == ERR_FILE_NOT_FOUND


def test_sys_status_fence_and_prearm_flags(served):
    ap, gcs = served
    fence, prearm = mavlink.MAV_SYS_STATUS_GEOFENCE, mavlink.MAV_SYS_STATUS_PREARM_CHECK
    status = gcs.wait("SYS_STATUS", timeout_s=3.0)
    assert (
        status.onboard_control_sensors_present & fence and not status.onboard_control_sensors_enabled & fence
    )
    assert status.onboard_control_sensors_health & prearm  # armable now
    assert 12.0 < status.voltage_battery * 1e-3 < 12.7 and status.battery_remaining == 100
    ap.params.set("FENCE_ENABLE", 1)
    status = gcs.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_enabled & fence, timeout_s=3.0)
    assert status.onboard_control_sensors_health & fence  # enabled and not breached: no "fence breach"
    ap.logic.injected_prearm_failures.append("Compass not calibrated")
    gcs.wait("SYS_STATUS", lambda m: not m.onboard_control_sensors_health & prearm, timeout_s=3.0)


def test_guided_item_takeoff_and_mission_end_semantics(served):
    """GUIDED mission items (current=2) move the vehicle and get MISSION_ACK; at a mission's end
    MISSION_ITEM_REACHED names the last item and MISSION_CURRENT stays on it with state COMPLETE."""
    ap, gcs = served
    guided = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    target_world = ap.logic.home_world_m + np.array([6.0, 0.0, 4.0])
    lat, lon, _ = ap.sim.tangent_plane.to_wgs84(target_world)
    x, y = round(lat * 1e7), round(lon * 1e7)
    gcs.link.mav.mission_item_int_send(1, 1, 0, guided, 16, 2, 1, 0, 0, 0, 0, x, y, 4.0, 0)
    assert gcs.wait("MISSION_ACK").type == mavlink.MAV_MISSION_ERROR  # not in GUIDED
    assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0) == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 3800, timeout_s=10)
    gcs.link.mav.mission_item_int_send(1, 1, 0, guided, 16, 2, 1, 0, 0, 0, 0, x, y, 4.0, 0)
    assert gcs.wait("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    deadline = time.monotonic() + 10
    while np.linalg.norm(ap.sim.state.position_world_m - target_world) > 0.5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert np.linalg.norm(ap.sim.state.position_world_m - target_world) <= 0.5
    back_lat, back_lon, _ = ap.sim.tangent_plane.to_wgs84(ap.logic.home_world_m + np.array([0.0, 4.0, 0.0]))
    assert gcs.upload([(guided, 16, 0, 0, round(back_lat * 1e7), round(back_lon * 1e7), 4.0)]) == 0
    assert gcs.command(mavlink.MAV_CMD_MISSION_START) == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 1, timeout_s=15)
    current = gcs.wait(
        "MISSION_CURRENT", lambda m: m.mission_state == mavlink.MISSION_STATE_COMPLETE, timeout_s=5
    )
    assert current.seq == 1 and current.total == 1  # never past the end


def test_position_targets_with_arducopters_type_masks(served):
    ap, gcs = served
    assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 2800, timeout_s=10)
    ignore = {name: getattr(mavlink, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE") for name in ("X", "Y", "Z")}
    position_bits = ignore["X"] | ignore["Y"] | ignore["Z"]
    accel_bits = 0b111 << 6
    yaw_bits = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    velocity_only = position_bits | accel_bits | yaw_bits
    frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and abs(ap.sim.state.velocity_world_mps[1] - 2.0) > 0.1:
        gcs.link.mav.set_position_target_global_int_send(
            0, 1, 1, frame, velocity_only, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
        )
        time.sleep(0.02)
    assert np.allclose(ap.sim.state.velocity_world_mps, [0.0, 2.0, 0.0], atol=0.1)  # NED vx north = ENU y
    nothing = velocity_only | (0b111 << 3)  # no position, velocity or acceleration: ArduCopter holds
    gcs.link.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, nothing, *[0] * 11)
    gcs.wait("STATUSTEXT", lambda m: "holds position" in m.text)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and np.linalg.norm(ap.sim.state.velocity_world_mps) > 0.1:
        time.sleep(0.02)
    assert np.linalg.norm(ap.sim.state.velocity_world_mps) <= 0.1
    gcs.link.mav.set_position_target_local_ned_send(
        0, 1, 1, mavlink.MAV_FRAME_BODY_FRD, velocity_only, *[0] * 11
    )
    gcs.wait("STATUSTEXT", lambda m: "frame 12 unsupported" in m.text)

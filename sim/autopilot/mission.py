"""The simulated autopilot's mission: storage, the MISSION_ITEM_INT transfer protocol, and AUTO execution.

Protocol (MAVLink mission microservice, as ArduPilot speaks it): upload is MISSION_COUNT from the ground
station, then the vehicle asks for each item with MISSION_REQUEST_INT and ends with MISSION_ACK; download is
MISSION_REQUEST_LIST, MISSION_COUNT from the vehicle, MISSION_REQUEST_INT per item answered with
MISSION_ITEM_INT, and the ground station's MISSION_ACK. Item 0 is home (ArduPilot convention): the vehicle
overwrites it with its home position on download and skips it in AUTO.

AUTO executes NAV_TAKEOFF, NAV_WAYPOINT, NAV_LAND and NAV_RETURN_TO_LAUNCH in the frames GLOBAL(_INT),
GLOBAL_RELATIVE_ALT(_INT) and LOCAL_NED; other items are skipped with a warning. At the end of the mission
the vehicle holds its last position.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from mapping.frames import ned_to_enu
from sim.autopilot.modes import CopterMode
from sim.controller import PositionSetpoint

log = logging.getLogger(__name__)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 5, 6
MAV_MISSION_ACCEPTED, MAV_MISSION_ERROR, MAV_MISSION_UNSUPPORTED_FRAME = 0, 1, 3
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_TYPE_MISSION = 0
TRANSFER_TIMEOUT_S = 5.0
MAX_ITEMS = 700


@dataclass
class StoredItem:
    """One mission item as MISSION_ITEM_INT carries it (x, y = lat, lon * 1e7 in global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @classmethod
    def from_message(cls, msg) -> StoredItem:
        if msg.get_type() == "MISSION_ITEM":  # float lat/lon or metres (deprecated message)
            scale = 1e4 if msg.frame == FRAME_LOCAL_NED else 1e7
            x, y = round(msg.x * scale), round(msg.y * scale)
        else:
            x, y = int(msg.x), int(msg.y)
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            x,
            y,
            float(msg.z),
        )


class MissionStore:
    """Mission items, the transfer protocol handler and the AUTO executor for one vehicle.

    Args:
        tangent_plane: converts global item positions to world ENU.
        send: callable(name, **fields) that sends a MAVLink message to the ground station.
        clock: wall clock, s.
    """

    def __init__(self, tangent_plane, send, clock=time.monotonic) -> None:
        self.tangent_plane = tangent_plane
        self.send = send
        self.clock = clock
        self.items: list[StoredItem] = []
        self.current_seq = 0
        self._upload: list[StoredItem | None] | None = None
        self._upload_deadline = 0.0
        self._phase_target: np.ndarray | None = None

    # ---------------------------------------------------------------------------------- protocol
    def has_items(self) -> bool:
        return len(self.items) > 1

    def handle(self, msg, logic, link_target: tuple[int, int]) -> None:
        """Handles one mission-protocol message addressed to this vehicle."""
        kind = msg.get_type()
        system, component = link_target
        if kind == "MISSION_COUNT":
            if getattr(msg, "mission_type", 0) != MAV_MISSION_TYPE_MISSION:
                self._ack(system, component, MAV_MISSION_ERROR)
                return
            if msg.count > MAX_ITEMS:
                self._ack(system, component, MAV_MISSION_ERROR)
                return
            if msg.count == 0:
                self.items = []
                self._ack(system, component, MAV_MISSION_ACCEPTED)
                return
            self._upload = [None] * msg.count
            self._upload_deadline = self.clock() + TRANSFER_TIMEOUT_S
            self.send(
                "MISSION_REQUEST_INT", target_system=system, target_component=component, seq=0, mission_type=0
            )
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._receive_item(msg, system, component, logic)
        elif kind == "MISSION_REQUEST_LIST":
            self.send(
                "MISSION_COUNT",
                target_system=system,
                target_component=component,
                count=len(self.items),
                mission_type=0,
                
            )
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(msg.seq, system, component, logic)
        elif kind == "MISSION_CLEAR_ALL":
            self.items = []
            self._ack(system, component, MAV_MISSION_ACCEPTED)
        elif kind == "MISSION_SET_CURRENT":
            if 0 <= msg.seq < len(self.items):
                self.current_seq = msg.seq
                self._phase_target = None
        elif kind == "MISSION_ACK":
            pass  # end of a download

    def _ack(self, system: int, component: int, result: int) -> None:
        self.send(
            "MISSION_ACK",
            target_system=system,
            target_component=component,
            type=result,
            mission_type=0,
        )

    def _receive_item(self, msg, system: int, component: int, logic) -> None:
        if self._upload is None:
            return  # not uploading: a stray item
        if not 0 <= msg.seq < len(self._upload):
            self._ack(system, component, MAV_MISSION_INVALID_SEQUENCE)
            return
        item = StoredItem.from_message(msg)
        if (
            item.frame
            not in (
                FRAME_GLOBAL,
                FRAME_LOCAL_NED,
                FRAME_GLOBAL_RELATIVE_ALT,
                FRAME_GLOBAL_INT,
                FRAME_GLOBAL_RELATIVE_ALT_INT,
            )
            and item.command != MAV_CMD_NAV_RETURN_TO_LAUNCH
        ):
            self._upload = None
            self._ack(system, component, MAV_MISSION_UNSUPPORTED_FRAME)
            return
        self._upload[msg.seq] = item
        self._upload_deadline = self.clock() + TRANSFER_TIMEOUT_S
        missing = [i for i, stored in enumerate(self._upload) if stored is None]
        if missing:
            self.send(
                "MISSION_REQUEST_INT",
                target_system=system,
                target_component=component,
                seq=missing[0],
                mission_type=0,
            )
            return
        self.items = list(self._upload)
        self._upload = None
        self.current_seq = 0
        logic.say(6, f"Mission: {len(self.items) - 1} items received")
        self._ack(system, component, MAV_MISSION_ACCEPTED)

    def _send_item(self, seq: int, system: int, component: int, logic) -> None:
        if not 0 <= seq < len(self.items):
            self._ack(system, component, MAV_MISSION_INVALID_SEQUENCE)
            return
        item = self.items[seq]
        if seq == 0:  # home, as ArduPilot reports it
            lat, lon, alt = self.tangent_plane.to_wgs84(logic.home_world_m)
            item = StoredItem(
                0,
                FRAME_GLOBAL_INT,
                MAV_CMD_NAV_WAYPOINT,
                0,
                1,
                0,
                0,
                0,
                0,
                round(lat * 1e7),
                round(lon * 1e7),
                alt,
            )
        self.send(
            "MISSION_ITEM_INT",
            target_system=system,
            target_component=component,
            seq=item.seq,
            frame=item.frame,
            command=item.command,
            current=int(seq == self.current_seq),
            autocontinue=item.autocontinue,
            param1=item.param1,
            param2=item.param2,
            param3=item.param3,
            param4=item.param4,
            x=item.x,
            y=item.y,
            z=item.z,
            mission_type=0,
        )

    def poll(self) -> None:
        """Abandons an upload whose ground station went quiet."""
        if self._upload is not None and self.clock() > self._upload_deadline:
            log.warning("mission upload timed out")
            self._upload = None

    # ---------------------------------------------------------------------------------- AUTO
    def start(self) -> None:
        self.current_seq = 1
        self._phase_target = None

    def item_position_world_m(self, item: StoredItem, logic) -> np.ndarray:
        """Target of a NAV item in world ENU (m); zero lat/lon means 'here'."""
        here = logic.sim.state.position_world_m
        if item.frame == FRAME_LOCAL_NED:
            return ned_to_enu(np.array([item.x * 1e-4, item.y * 1e-4, item.z], float))
        if item.frame in (
            FRAME_GLOBAL_INT,
            FRAME_GLOBAL_RELATIVE_ALT_INT,
            FRAME_GLOBAL,
            FRAME_GLOBAL_RELATIVE_ALT,
        ):
            if item.x == 0 and item.y == 0:
                xy = here[:2].copy()
            else:
                xy = self.tangent_plane.to_enu(item.x * 1e-7, item.y * 1e-7, self.tangent_plane.alt_m)[:2]
            if item.frame in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
                z = logic.home_world_m[2] + item.z
            else:
                z = float(
                    self.tangent_plane.to_enu(self.tangent_plane.lat_deg, self.tangent_plane.lon_deg, item.z)[
                        2
                    ]
                )
            return np.array([xy[0], xy[1], z])
        return here.copy()

    def update(self, logic):
        """The AUTO setpoint for this period (advances through the items)."""
        while self.current_seq < len(self.items):
            item = self.items[self.current_seq]
            if item.command == MAV_CMD_NAV_TAKEOFF:
                if self._phase_target is None:
                    target = logic.sim.state.position_world_m.copy()
                    target[2] = logic.home_world_m[2] + item.z
                    self._phase_target = target
                if logic.height_above_home_m >= 0.95 * item.z:
                    self._advance(logic)
                    continue
                return PositionSetpoint(self._phase_target.copy())
            if item.command == MAV_CMD_NAV_WAYPOINT:
                target = self.item_position_world_m(item, logic)
                if np.linalg.norm(logic.sim.state.position_world_m - target) < logic.config.wp_radius_m:
                    self._advance(logic)
                    continue
                return PositionSetpoint(target)
            if item.command == MAV_CMD_NAV_LAND:
                target = self.item_position_world_m(item, logic)
                return logic._land(target[:2])
            if item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
                logic._enter(CopterMode.RTL)
                return logic._rtl()
            logic.say(4, f"Mission: skipping unsupported command {item.command}")
            self._advance(logic)
        if self._phase_target is None:
            self._phase_target = logic.sim.state.position_world_m.copy()
        return PositionSetpoint(self._phase_target.copy())

    def _advance(self, logic) -> None:
        self.send("MISSION_ITEM_REACHED", seq=self.current_seq)
        self.current_seq += 1
        self._phase_target = None

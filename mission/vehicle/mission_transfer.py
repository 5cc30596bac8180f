"""Mission items and the MAVLink mission transfer (MISSION_ITEM_INT protocol), MAVSDK's mission plugin.

Upload: MISSION_COUNT -> the vehicle requests each item (MISSION_REQUEST_INT, or the older MISSION_REQUEST)
-> MISSION_ITEM_INT -> MISSION_ACK. Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT per
item -> MISSION_ITEM_INT -> our MISSION_ACK. Every step has a deadline and is retried before giving up with
an error that names the step. ArduPilot keeps home as item 0: upload adds a placeholder there and download
leaves it out.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass

from mission.vehicle.connection import CommandRejectedError, Connection, VehicleTimeoutError
from mission.vehicle.mavlink_io import mavlink

log = logging.getLogger(__name__)

RETRIES = 3
MISSION_MESSAGES = (  # what the vehicle sends in a transfer (MISSION_CURRENT etc. are telemetry)
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
)


@dataclass(frozen=True)
class MissionItem:
    """One mission item.

    Attributes:
        command: MAV_CMD (16 waypoint, 22 take-off, 21 land, 20 return to launch, ...).
        latitude_deg, longitude_deg: WGS84, degrees (0, 0 = "where the vehicle is", ArduPilot's convention).
            For MAV_FRAME_LOCAL_NED items: north and east, metres.
        altitude_m: metres in the item's frame (default: above home).
        frame: MAV_FRAME (default MAV_FRAME_GLOBAL_RELATIVE_ALT_INT).
        param1..param4: the command's parameters (e.g. waypoint hold time, s).
        autocontinue: go on to the next item when this one completes.
    """

    command: int
    latitude_deg: float = 0.0
    longitude_deg: float = 0.0
    altitude_m: float = 0.0
    frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    autocontinue: bool = True

    @classmethod
    def waypoint(
        cls, latitude_deg: float, longitude_deg: float, relative_altitude_m: float, hold_s: float = 0.0
    ) -> MissionItem:
        return cls(
            mavlink.MAV_CMD_NAV_WAYPOINT, latitude_deg, longitude_deg, relative_altitude_m, param1=hold_s
        )

    @classmethod
    def takeoff(cls, relative_altitude_m: float) -> MissionItem:
        return cls(mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, relative_altitude_m)

    @classmethod
    def land(cls, latitude_deg: float = 0.0, longitude_deg: float = 0.0) -> MissionItem:
        return cls(mavlink.MAV_CMD_NAV_LAND, latitude_deg, longitude_deg, 0.0)

    @classmethod
    def return_to_launch(cls) -> MissionItem:
        return cls(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def _scale(self) -> float:
        local = self.frame in (
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_LOCAL_ENU,
            mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
        )
        return 1e4 if local else 1e7

    def to_fields(self, seq: int, target_system: int, target_component: int) -> dict:
        """The MISSION_ITEM_INT fields of this item at position ``seq``."""
        scale = self._scale()
        return dict(
            target_system=target_system,
            target_component=target_component,
            seq=seq,
            frame=self.frame,
            command=self.command,
            current=0,
            autocontinue=int(self.autocontinue),
            param1=self.param1,
            param2=self.param2,
            param3=self.param3,
            param4=self.param4,
            x=round(self.latitude_deg * scale),
            y=round(self.longitude_deg * scale),
            z=float(self.altitude_m),
            mission_type=0,
        )

    @classmethod
    def from_message(cls, msg) -> MissionItem:
        probe = cls(msg.command, frame=msg.frame)
        scale = probe._scale() if msg.get_type() == "MISSION_ITEM_INT" else 1.0
        return cls(
            msg.command,
            msg.x / scale,
            msg.y / scale,
            float(msg.z),
            msg.frame,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            bool(msg.autocontinue),
        )


class MissionTransfer:
    """Runs mission transfers with the vehicle on ``connection`` (one at a time).

    The mission protocol's messages from the vehicle are queued from construction on, so none is missed
    between a request and the wait for its answer.
    """

    def __init__(self, connection: Connection) -> None:
        self.connection = connection
        self._queue = connection.subscribe(*MISSION_MESSAGES)

    def _drain(self) -> None:
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                return

    def _next(self, kinds: tuple[str, ...], timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = self._queue.get(timeout=remaining)
            except queue.Empty:
                return None
            if msg.get_type() in kinds and getattr(msg, "mission_type", 0) == 0:
                return msg

    def _send(self, name: str, **fields) -> None:
        self.connection.send_to_vehicle(name, **fields)

    def upload(self, items: list[MissionItem], timeout_s: float = 2.0) -> None:
        """Uploads ``items`` (home is added as item 0, ArduPilot's convention) with MISSION_ITEM_INT.

        Args:
            items: the mission, without home.
            timeout_s: wall seconds each step waits for the vehicle's answer (each step is tried 3 times).

        Raises:
            VehicleTimeoutError: the vehicle stopped answering; the message names the step.
            CommandRejectedError: the vehicle refused the mission (MAV_MISSION_RESULT) or asked for an
                item that does not exist.
        """
        v = self.connection
        all_items = [MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, frame=mavlink.MAV_FRAME_GLOBAL_INT)] + list(
            items
        )
        self._drain()
        last_sent = ("MISSION_COUNT", dict(count=len(all_items), mission_type=0))
        self._send(last_sent[0], **last_sent[1])
        misses = 0
        while True:
            msg = self._next(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), timeout_s)
            if msg is None:
                misses += 1
                if misses >= RETRIES:
                    raise VehicleTimeoutError(
                        f"no MISSION_REQUEST_INT/MISSION_ACK from system {v.target_system} "
                        f"after {last_sent[0]} "
                        f"({RETRIES} tries of {timeout_s:.1f} s)"
                    )
                self._send(last_sent[0], **last_sent[1])
                continue
            misses = 0
            if msg.get_type() == "MISSION_ACK":
                if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                    raise CommandRejectedError(
                        "mission upload",
                        mavlink.enums["MAV_MISSION_RESULT"][msg.type].name,
                        result_code=msg.type,
                    )
                log.info("uploaded %d mission items", len(items))
                return
            if not 0 <= msg.seq < len(all_items):
                raise CommandRejectedError(
                    "mission upload", f"vehicle asked for item {msg.seq} of {len(all_items)}"
                )
            fields = all_items[msg.seq].to_fields(msg.seq, v.target_system, v.target_component)
            fields.pop("target_system"), fields.pop("target_component")
            last_sent = ("MISSION_ITEM_INT", fields)
            self._send(*last_sent[:1], **fields)

    def download(self, timeout_s: float = 2.0) -> list[MissionItem]:
        """Downloads the mission (without ArduPilot's home item 0).

        Raises:
            VehicleTimeoutError: the vehicle stopped answering; the message names the step.
        """
        v = self.connection
        self._drain()
        count_msg = None
        for _ in range(RETRIES):
            self._send("MISSION_REQUEST_LIST", mission_type=0)
            count_msg = self._next(("MISSION_COUNT",), timeout_s)
            if count_msg is not None:
                break
        if count_msg is None:
            raise VehicleTimeoutError(
                f"no MISSION_COUNT from system {v.target_system} after {RETRIES} MISSION_REQUEST_LIST"
            )
        items: list[MissionItem] = []
        for seq in range(count_msg.count):
            for _ in range(RETRIES):
                self._send("MISSION_REQUEST_INT", seq=seq, mission_type=0)
                msg = self._next(("MISSION_ITEM_INT",), timeout_s)
                if msg is not None and msg.seq == seq:
                    break
            else:
                raise VehicleTimeoutError(
                    f"no MISSION_ITEM_INT {seq} from system {v.target_system} after {RETRIES} requests"
                )
            items.append(MissionItem.from_message(msg))
        self._send("MISSION_ACK", type=mavlink.MAV_MISSION_ACCEPTED, mission_type=0)
        return items[1:]

    def clear(self, timeout_s: float = 2.0) -> None:
        """Clears the vehicle's mission (MISSION_CLEAR_ALL).

        Raises:
            VehicleTimeoutError, CommandRejectedError: no MISSION_ACK after 3 tries, or a refusal.
        """
        v = self.connection
        self._drain()
        for _ in range(RETRIES):
            self._send("MISSION_CLEAR_ALL", mission_type=0)
            ack = self._next(("MISSION_ACK",), timeout_s)
            if ack is not None:
                if ack.type != mavlink.MAV_MISSION_ACCEPTED:
                    raise CommandRejectedError(
                        "MISSION_CLEAR_ALL",
                        mavlink.enums["MAV_MISSION_RESULT"][ack.type].name,
                        result_code=ack.type,
                    )
                return
        raise VehicleTimeoutError(f"no MISSION_ACK for MISSION_CLEAR_ALL from system {v.target_system}")

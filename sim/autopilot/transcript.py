"""A record of what a ground station asked the simulated vehicle and what it answered (for benches, tests).

Requests kept: COMMAND_LONG / COMMAND_INT, SET_MODE, MISSION_COUNT / MISSION_ITEM(_INT) / MISSION_CLEAR_ALL /
MISSION_SET_CURRENT, PARAM_SET, SET_POSITION_TARGET_* (the first of each type mask and frame only: clients
stream them). Answers kept: COMMAND_ACK, MISSION_ACK, PARAM_VALUE after a PARAM_SET. Each entry is a small
dict of names and numbers, so a transcript can be compared or written as JSON.
"""

from __future__ import annotations

from collections import deque

from sim.autopilot.connection import mavlink

MAX_ENTRIES = 5000
REQUESTS = {  # and the first of each streamed kind (position targets, data-stream requests)
    "COMMAND_LONG",
    "COMMAND_INT",
    "SET_MODE",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
    "PARAM_SET",
    "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT",
    "MISSION_REQUEST_LIST",
    "REQUEST_DATA_STREAM",
    "FILE_TRANSFER_PROTOCOL",
}
ANSWERS = {"COMMAND_ACK", "MISSION_ACK", "PARAM_VALUE", "MISSION_COUNT", "FILE_TRANSFER_PROTOCOL"}
FTP_OPCODES = {
    1: "TerminateSession",
    2: "ResetSessions",
    3: "ListDirectory",
    4: "OpenFileRO",
    128: "ACK",
    129: "NAK",
}


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


def describe(kind: str, fields: dict) -> dict:
    """A compact, readable summary of one message's fields (enum values named)."""
    if kind in ("COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK"):
        out = {"command": _enum_name("MAV_CMD", fields["command"])}
        if kind == "COMMAND_ACK":
            out["result"] = _enum_name("MAV_RESULT", fields["result"])
        else:
            out["params"] = [fields[f"param{i}"] for i in range(1, 5)]
            if kind == "COMMAND_INT":
                out["frame"] = _enum_name("MAV_FRAME", fields["frame"])
        return out
    if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
        return {
            "seq": fields["seq"],
            "command": _enum_name("MAV_CMD", fields["command"]),
            "frame": _enum_name("MAV_FRAME", fields["frame"]),
            "current": fields["current"],
        }
    if kind == "MISSION_ACK":
        return {
            "result": _enum_name("MAV_MISSION_RESULT", fields["type"]),
            "mission_type": fields["mission_type"],
        }
    if kind in ("PARAM_SET", "PARAM_VALUE"):
        name = fields["param_id"]
        name = name.decode(errors="replace") if isinstance(name, bytes) else name
        return {"name": name.rstrip("\0"), "value": fields["param_value"]}
    if kind.startswith("SET_POSITION_TARGET"):
        return {
            "type_mask": fields["type_mask"],
            "frame": _enum_name("MAV_FRAME", fields["coordinate_frame"]),
        }
    if kind == "SET_MODE":
        return {"custom_mode": fields["custom_mode"]}
    if kind == "FILE_TRANSFER_PROTOCOL":
        payload = bytes(fields["payload"])
        opcode, size = payload[3], payload[4]
        out = {"opcode": FTP_OPCODES.get(opcode, str(opcode))}
        if opcode == 129 and size:
            out["error"] = payload[12]
        elif opcode not in (128, 129) and size:
            out["path"] = payload[12 : 12 + size].decode(errors="replace")
        return out
    return {k: v for k, v in fields.items() if isinstance(v, (int, float))}


class Transcript:
    """The requests and answers of one session, in order (bounded to ``MAX_ENTRIES``)."""

    def __init__(self) -> None:
        self.entries: deque[dict] = deque(maxlen=MAX_ENTRIES)
        self._targets_seen: set[tuple] = set()
        self._param_set_pending: set[str] = set()

    def received(self, msg, source: tuple[int, int]) -> None:
        kind = msg.get_type()
        if kind not in REQUESTS:
            return
        fields = msg.to_dict()
        if kind.startswith("SET_POSITION_TARGET") or kind == "REQUEST_DATA_STREAM":
            key = (kind, fields.get("type_mask"), fields.get("coordinate_frame"), fields.get("req_stream_id"))
            if key in self._targets_seen:
                return
            self._targets_seen.add(key)
        if kind == "PARAM_SET":
            self._param_set_pending.add(str(fields["param_id"]).rstrip("\0"))
        self.entries.append({"dir": "in", "msg": kind, "from": list(source), **describe(kind, fields)})

    def sent(self, kind: str, fields: dict) -> None:
        if kind not in ANSWERS:
            return
        if kind == "PARAM_VALUE":
            name = (
                fields["param_id"].decode() if isinstance(fields["param_id"], bytes) else fields["param_id"]
            )
            if name not in self._param_set_pending:
                return  # a download, not the answer to a PARAM_SET
            self._param_set_pending.discard(name)
        self.entries.append({"dir": "out", "msg": kind, **describe(kind, fields)})

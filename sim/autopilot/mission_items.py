"""Mission items as the simulated ArduCopter stores and checks them (MISSION_ITEM_INT fields and frames).

ArduPilot's rules, held here: a NAV command with a location needs a global frame (GLOBAL, GLOBAL_RELATIVE_ALT,
GLOBAL_TERRAIN_ALT, or their ``_INT`` forms; Sylvan also keeps LOCAL_NED, metres from home); a command
without a location ignores its frame (MAVSDK sends DO_CHANGE_SPEED in MAV_FRAME_MISSION); latitude and
longitude must be on the globe; unknown commands are refused with MAV_MISSION_UNSUPPORTED. Downloads carry
the frames ArduPilot sends: GLOBAL for absolute altitudes (home, item 0), GLOBAL_RELATIVE_ALT and
GLOBAL_TERRAIN_ALT for the others (the ``_INT`` frame numbers are only accepted on upload).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.autopilot.connection import mavlink

NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME = 16, 17, 19
NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, NAV_DELAY = 20, 21, 22, 93
CONDITION_DELAY, CONDITION_YAW, DO_JUMP, DO_CHANGE_SPEED = 112, 115, 177, 178
# Commands the AUTO executor runs; the NAV ones with a location need a global frame.
LOCATION_COMMANDS = {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF}
SUPPORTED_COMMANDS = LOCATION_COMMANDS | {
    NAV_RETURN_TO_LAUNCH,
    NAV_DELAY,
    CONDITION_DELAY,
    CONDITION_YAW,
    DO_JUMP,
    DO_CHANGE_SPEED,
}
ABSOLUTE_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}
RELATIVE_FRAMES = {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
TERRAIN_FRAMES = {mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
LOCAL_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED}
GLOBAL_FRAMES = ABSOLUTE_FRAMES | RELATIVE_FRAMES | TERRAIN_FRAMES
# What a download reports for an item uploaded in each frame (ArduPilot stores the altitude kind only).
DOWNLOAD_FRAME = {
    **{frame: mavlink.MAV_FRAME_GLOBAL for frame in ABSOLUTE_FRAMES},
    **{frame: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT for frame in RELATIVE_FRAMES},
    **{frame: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT for frame in TERRAIN_FRAMES},
}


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
        """From MISSION_ITEM_INT, or MISSION_ITEM (float lat/lon, or metres in a local frame)."""
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e4 if msg.frame in LOCAL_FRAMES else 1e7
            x = round(msg.x * scale) if math.isfinite(msg.x) else 2**31 - 1
            y = round(msg.y * scale) if math.isfinite(msg.y) else 2**31 - 1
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

    def download_frame(self) -> int:
        """The frame a download reports for this item, as ArduPilot's."""
        return DOWNLOAD_FRAME.get(self.frame, self.frame)


def check_item(item: StoredItem) -> tuple[int, str]:
    """ArduPilot's checks of one uploaded item; returns (MAV_MISSION_RESULT, why), (ACCEPTED, "") if good."""
    if item.command not in SUPPORTED_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED, f"command {item.command} unsupported"
    if item.command in LOCATION_COMMANDS:
        if item.frame not in GLOBAL_FRAMES | LOCAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {item.frame} unsupported"
        if item.frame in GLOBAL_FRAMES and not (item.x == 0 and item.y == 0):
            if not -90e7 <= item.x <= 90e7:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X, f"latitude {item.x * 1e-7:g} invalid"
            if not -180e7 <= item.y <= 180e7:
                return mavlink.MAV_MISSION_INVALID_PARAM6_Y, f"longitude {item.y * 1e-7:g} invalid"
        if not math.isfinite(item.z):
            return mavlink.MAV_MISSION_INVALID_PARAM7, "altitude invalid"
    if item.command == DO_CHANGE_SPEED and not math.isfinite(item.param2):
        return mavlink.MAV_MISSION_INVALID_PARAM2, "speed invalid"
    return mavlink.MAV_MISSION_ACCEPTED, ""

"""ArduCopter's flight mode numbers and STATUSTEXT severities, shared by the simulated autopilot's modules."""

from __future__ import annotations

import enum


class CopterMode(enum.IntEnum):
    """ArduCopter flight modes (HEARTBEAT.custom_mode) the simulated autopilot supports."""

    STABILIZE = 0
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    BRAKE = 17


class Severity(enum.IntEnum):
    """MAV_SEVERITY values used in STATUSTEXT."""

    CRITICAL = 2
    WARNING = 4
    NOTICE = 5
    INFO = 6

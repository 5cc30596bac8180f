"""Commands that change what the vehicle does: modes, arming, take-off, landing, return to launch.

MAVSDK's action plugin over ArduCopter: each is COMMAND_LONG with retries until its COMMAND_ACK, then,
where the command promises a state, a wait (deadline) until the heartbeat shows it. A refusal raises
:class:`mission.vehicle.connection.CommandRejectedError` (arming: :class:`ArmingError` with the
vehicle's ``PreArm:`` texts); silence raises :class:`VehicleTimeoutError` naming the command.
"""

from __future__ import annotations

import math
import time

from mission.vehicle.connection import ArmingError, Connection, command_name, result_name
from mission.vehicle.mavlink_io import mavlink, mavutil
from mission.vehicle.telemetry import Telemetry

COPTER_MODES = {name: number for number, name in mavutil.mode_mapping_acm.items()}
ARMING_FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the checks


class Action:
    """Mode, arming and flight commands to the vehicle on ``connection``.

    Args:
        connection: the vehicle's connection.
        telemetry: its telemetry, for the mode and armed state the commands wait for.
    """

    def __init__(self, connection: Connection, telemetry: Telemetry) -> None:
        self.connection = connection
        self.telemetry = telemetry

    def set_mode(self, mode: str, timeout_s: float = 3.0) -> None:
        """Changes the flight mode (ArduCopter name, e.g. ``"GUIDED"``); waits until the heartbeat shows it.

        Raises:
            ValueError: not an ArduCopter mode name.
            CommandRejectedError: the vehicle refused (unsupported mode, no GPS, ...).
        """
        if mode not in COPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {mode!r}; known: {', '.join(sorted(COPTER_MODES))}")
        number = COPTER_MODES[mode]
        self.connection.command_ok(
            mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number]
        )
        self.telemetry.wait_mode(mode, timeout_s)

    def arm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        """Arms the motors and waits until the heartbeat says armed.

        Raises:
            ArmingError: refused; ``reasons`` holds the vehicle's PreArm/Arm texts.
        """
        command = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        since = time.monotonic()
        result = self.connection.command_long(command, [1, ARMING_FORCE_MAGIC if force else 0])
        if result != mavlink.MAV_RESULT_ACCEPTED:
            time.sleep(0.2)  # the PreArm texts may trail the ack
            reasons = [t for t in self.connection.statustexts(since) if t.startswith(("PreArm", "Arm"))]
            raise ArmingError(command_name(command), result_name(result), reasons, result_code=result)
        self.telemetry.wait_armed(timeout_s)

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        """Disarms (in flight only with ``force``: the motors stop) and waits for the disarmed heartbeat."""
        self.connection.command_ok(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, ARMING_FORCE_MAGIC if force else 0]
        )
        self.telemetry.wait_disarmed(timeout_s)

    def takeoff(self, altitude_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (GUIDED, armed); returns on the ack."""
        self.connection.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, 0, 0, float(altitude_m)])

    def land(self, timeout_s: float = 3.0) -> None:
        """LAND mode: the autopilot descends where it is, lands and disarms by itself."""
        self.set_mode("LAND", timeout_s)

    def return_to_launch(self, timeout_s: float = 3.0) -> None:
        """RTL mode: the autopilot flies home, lands and disarms by itself."""
        self.set_mode("RTL", timeout_s)

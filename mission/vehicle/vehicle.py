"""A pymavlink client for an ArduCopter vehicle (real, ArduPilot SITL, or :mod:`sim.autopilot.server`).

``Vehicle.connect("tcp:127.0.0.1:5760")`` waits for the vehicle's heartbeat and keeps the link alive (see
:mod:`mission.vehicle.connection`). As a MAVSDK ``System``, the vehicle is its capabilities, each one
object over the one connection:

* ``vehicle.connection``: identity, latest messages, subscriptions, waits, link loss, COMMAND_LONG;
* ``vehicle.telemetry``: the state in world ENU / body FLU and waits on it;
* ``vehicle.action``: modes, arming, take-off, landing, return to launch;
* ``vehicle.offboard``: GUIDED position and velocity targets;
* ``vehicle.mission``: mission upload, download and clear;
* ``vehicle.rc``: RC channel overrides;
* ``vehicle.external_nav``: pose estimates to the autopilot's EKF.

Every wait has a deadline and raises :class:`mission.vehicle.connection.VehicleTimeoutError` saying what
did not answer.
"""

from __future__ import annotations

import logging

from mission.vehicle.action import Action
from mission.vehicle.connection import Connection
from mission.vehicle.external_nav import ExternalNav
from mission.vehicle.mission_transfer import MissionTransfer
from mission.vehicle.offboard import Offboard
from mission.vehicle.rc_channels import RcChannels
from mission.vehicle.telemetry import Telemetry

log = logging.getLogger(__name__)


class Vehicle:
    """A connected ArduCopter vehicle. Build with :meth:`connect`; ``with`` closes the link.

    Args:
        connection: the vehicle's open connection.
    """

    def __init__(self, connection: Connection) -> None:
        self.connection = connection
        self.telemetry = Telemetry(connection)
        self.action = Action(connection, self.telemetry)
        self.offboard = Offboard(connection)
        self.mission = MissionTransfer(connection)
        self.rc = RcChannels(connection)
        self.external_nav = ExternalNav(connection)

    @classmethod
    def connect(cls, url: str, timeout_s: float = 10.0, **options) -> Vehicle:
        """Opens ``url`` and waits for a vehicle heartbeat within ``timeout_s``.

        Args:
            url: a mavutil URL.
            timeout_s: wall seconds for the link to open and the first heartbeat.
            **options: the other arguments of :meth:`Connection.open` (target and source ids, heartbeat
                timeout, signing key, baud).

        Raises:
            VehicleLinkError: the URL cannot be opened (port in use, refused, no such device).
            VehicleTimeoutError: no vehicle heartbeat within ``timeout_s``.
        """
        connection = Connection.open(url, timeout_s=timeout_s, **options)
        vehicle = cls(connection)
        log.info(
            "connected to system %d on %s (mode %s)", connection.target_system, url, vehicle.telemetry.mode
        )
        return vehicle

    def close(self) -> None:
        self.connection.close()

    def __enter__(self) -> Vehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The vehicle end of the simulated autopilot's MAVLink link (pymavlink mavutil, MAVLink 2, ArduPilot).

Listen URLs: ``tcp:HOST:PORT`` (listen for one ground station, as SITL), ``udp:HOST:PORT`` / ``udpin:``
(listen, answer whoever sent), ``udpout:HOST:PORT`` (send to a ground station, as SITL ``--out``).
"""

from __future__ import annotations

import errno
import os
import socket

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mapping.cli_args import parse_address  # noqa: E402
from mapping.errors import ConfigError, SimulationError  # noqa: E402
from sim.autopilot.config import AutopilotConfig  # noqa: E402
from sim.listen_warning import warn_if_exposed  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # someone imported pymavlink before us without MAVLINK20
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink


class AutopilotError(SimulationError):
    """The simulated autopilot cannot start (bad listen URL, port in use, bad configuration)."""


LISTEN_DEVICES = {"tcp": "tcpin", "tcpin": "tcpin", "udp": "udpin", "udpin": "udpin", "udpout": "udpout"}


def mavutil_listen_url(listen: str) -> str:
    """Maps a Sylvan/SITL listen URL to the mavutil device that listens there.

    Raises:
        AutopilotError: unknown scheme, malformed host:port, or port 0 (a vehicle's port is fixed).
    """
    scheme = listen.partition(":")[0]
    try:  # the shape first, whatever the scheme, so that the error says what is wrong
        _, host, port = parse_address(listen, (scheme,), "tcp:127.0.0.1:5760")
    except ConfigError:
        port = 0
    if port == 0:
        raise AutopilotError(f"listen URL {listen!r}: expected SCHEME:HOST:PORT, e.g. tcp:127.0.0.1:5760")
    if scheme not in LISTEN_DEVICES:
        raise AutopilotError(f"listen URL {listen!r}: scheme must be one of tcp, udp, udpin, udpout")
    return f"{LISTEN_DEVICES[scheme]}:{host}:{port}"


def _check_udp_port_free(host: str, port: int, listen: str) -> None:
    # mavutil binds UDP with SO_REUSEADDR, which would silently share a port: probe without it first.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as error:
        raise AutopilotError(f"cannot listen on {listen}: {error.strerror or error}") from None
    finally:
        probe.close()


def open_vehicle_link(listen: str, config: AutopilotConfig):
    """Opens the vehicle's end of the link with mavutil; errors name the URL."""
    device = mavutil_listen_url(listen)
    scheme, host, port = device.split(":")
    if scheme != "udpout":  # udpout sends to the ground station; it listens on nothing
        warn_if_exposed(host, f"the simulated vehicle ({listen})")
    if scheme == "udpin":
        _check_udp_port_free(host, int(port), listen)
    try:
        conn = mavutil.mavlink_connection(
            device,
            source_system=config.system_id,
            source_component=config.component_id,
            dialect="ardupilotmega",
        )
    except OSError as error:
        reason = (
            "address already in use" if error.errno == errno.EADDRINUSE else (error.strerror or str(error))
        )
        raise AutopilotError(f"cannot listen on {listen}: {reason}") from None
    conn.mav.robust_parsing = True
    if config.signing_key_hex:
        conn.setup_signing(
            bytes.fromhex(config.signing_key_hex), sign_outgoing=True, allow_unsigned_callback=None
        )
    return conn

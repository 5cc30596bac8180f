"""Carriers for link packets, and the real-time loops that drive the sans-IO sender and receiver.

- :class:`UdpTransport`: one datagram per packet (IP links; MTU 1200 by default).
- :class:`MavlinkTunnelTransport`: packets inside MAVLink 2 ``TUNNEL`` messages (128-byte payload) on the
  drone's telemetry connection, through pymavlink (any connection string: serial, ``udpin:``, ``udpout:``).

Every blocking wait has a deadline (``recv(timeout_s)``), and the loops stop on an event or a deadline.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender

log = logging.getLogger(__name__)

MAVLINK_TUNNEL_MTU = 128
LINK_ADDRESS = "udp:127.0.0.1:14600"  # the station's link port by default: loopback, as every listener here

# MAV_TUNNEL_PAYLOAD_TYPE: values from 32768 up are free for private use.
SYLVAN_TUNNEL_PAYLOAD_TYPE = 32801


class UdpTransport:
    """A UDP socket. ``bind`` is (host, port) to listen on; port 0 picks a free one."""

    mtu_bytes = 1200

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.address = self.sock.getsockname()

    def send(self, data: bytes, addr: Any) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError as error:  # e.g. no route while out of range: the protocol retransmits
            log.debug("udp send failed: %s", error)

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Datagrams that arrive within ``timeout_s`` (all that are queued once the first one is in)."""
        self.sock.settimeout(max(timeout_s, 1e-4))
        out = []
        try:
            out.append(self.sock.recvfrom(65535))
            self.sock.setblocking(False)
            while len(out) < 1024:
                out.append(self.sock.recvfrom(65535))
        except (TimeoutError, BlockingIOError):
            pass
        except OSError as error:
            log.debug("udp recv failed: %s", error)
        return out

    def close(self) -> None:
        self.sock.close()


def mavlink2_connection(
    url: str, source_system: int = 1, dialect: str = "ardupilotmega", **kwargs: Any
) -> Any:
    """A pymavlink connection speaking MAVLink 2 (TUNNEL is a MAVLink 2 message).

    pymavlink picks the protocol version from the ``MAVLINK20`` environment variable when a dialect is
    loaded, so this sets it for the process.
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # on use only: ~0.2 s of import the UDP-only station does not need

    return mavutil.mavlink_connection(url, source_system=source_system, dialect=dialect, **kwargs)


class MavlinkTunnelTransport:
    """Link packets in MAVLink 2 TUNNEL messages over a pymavlink connection.

    Args:
        connection: a ``pymavlink.mavutil`` connection (``mavutil.mavlink_connection(url)``).
        target_system, target_component: where the tunnel goes (0: broadcast).
        payload_type: TUNNEL ``payload_type`` marking Sylvan packets.
    """

    mtu_bytes = MAVLINK_TUNNEL_MTU

    def __init__(
        self, connection: Any, target_system: int = 0, target_component: int = 0,
        payload_type: int = SYLVAN_TUNNEL_PAYLOAD_TYPE,
    ) -> None:  # fmt: skip
        if not hasattr(connection.mav, "tunnel_send"):
            raise ValueError(
                "the MAVLink connection has no TUNNEL message: open it with mavlink2_connection()"
            )
        self.conn = connection
        self.target_system = target_system
        self.target_component = target_component
        self.payload_type = payload_type

    def send(self, data: bytes, addr: Any = None) -> None:
        if len(data) > MAVLINK_TUNNEL_MTU:
            raise ValueError(f"packet of {len(data)} bytes exceeds the TUNNEL payload ({MAVLINK_TUNNEL_MTU})")
        padded = data + bytes(MAVLINK_TUNNEL_MTU - len(data))
        self.conn.mav.tunnel_send(
            self.target_system, self.target_component, self.payload_type, len(data), padded
        )

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        out = []
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            msg = self.conn.recv_match(type="TUNNEL", blocking=not out, timeout=max(remaining, 0.0))
            if msg is None:
                return out
            if msg.payload_type == self.payload_type and 0 < msg.payload_length <= MAVLINK_TUNNEL_MTU:
                out.append((bytes(msg.payload[: msg.payload_length]), None))
            if remaining <= 0 or len(out) >= 256:
                return out

    def close(self) -> None:
        self.conn.close()


def run_drone_link(
    sender: DroneSender,
    transport: Any,
    station_addr: Any,
    stop: threading.Event | None = None,
    deadline_s: float | None = None,
    until_idle: bool = True,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Send the outbox over ``transport`` until it is empty (``until_idle``), ``stop`` is set or the deadline.

    Returns:
        True if everything in the outbox was delivered.
    """
    stop = stop or threading.Event()
    while not stop.is_set():
        now = clock()
        if deadline_s is not None and now > deadline_s:
            return False
        for data in sender.poll(now):
            transport.send(data, station_addr)
        if until_idle and sender.idle():
            return True
        wait = min(max(sender.next_wakeup_s(clock()) - clock(), 0.0), 0.05)
        for data, _ in transport.recv(wait):
            sender.receive(data, clock())
    return sender.idle()


def run_station_link(
    receiver: StationReceiver,
    transport: Any,
    stop: threading.Event,
    tick_s: float = 0.02,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Receive into the station until ``stop``; commits and acknowledges every ``tick_s`` (group commit)."""
    next_commit = clock()
    while not stop.is_set():
        for data, addr in transport.recv(max(next_commit - clock(), 0.001)):
            receiver.receive(data, addr, clock())
        if clock() >= next_commit:
            for data, addr in receiver.poll(clock()):
                transport.send(data, addr)
            next_commit = clock() + tick_s

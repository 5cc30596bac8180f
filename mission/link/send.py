"""Sending a drone's outbox to a base station over UDP or MAVLink TUNNEL, until it is empty or a deadline."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from mapping.cli_args import parse_address
from mission.link.outbox import Outbox
from mission.link.sender import DroneSender, SenderConfig
from mission.link.transports import (
    LINK_ADDRESS,
    MavlinkTunnelTransport,
    UdpTransport,
    mavlink2_connection,
    run_drone_link,
)

log = logging.getLogger(__name__)


def send_outbox(
    outbox_path: Path, key: bytes, to: str | None = None, mavlink: str | None = None,
    timeout_s: float = 3600.0, rate_bps: float | None = None,
) -> bool:  # fmt: skip
    """Send everything in the outbox; True when all of it was acknowledged before ``timeout_s``.

    Args:
        outbox_path: the drone's outbox (SQLite).
        key: the fleet's link key.
        to: the station's ``udp:HOST:PORT``; or
        mavlink: a pymavlink connection string to tunnel over (TUNNEL messages, radio pacing).
        timeout_s: wall-clock deadline of the whole transfer.
        rate_bps: pacing rate (bit/s); None: unpaced on UDP, 57600 on MAVLink.

    Raises:
        ValueError: neither ``to`` nor ``mavlink``, or a bad address.
    """
    outbox = Outbox(outbox_path)
    try:
        if mavlink:
            transport = MavlinkTunnelTransport(mavlink2_connection(mavlink))
            station_addr = None
            config = SenderConfig.radio(rate_bps or 57600.0, mtu_bytes=transport.mtu_bytes)
        elif to:
            # Parsed before the socket opens, so a bad address leaves none open.
            _, host, port = parse_address(to, ("udp",), LINK_ADDRESS, origin="--to")
            station_addr = (host, port)
            transport = UdpTransport()
            config = SenderConfig(rate_bps=rate_bps)
        else:
            raise ValueError("give --to udp:HOST:PORT or --mavlink CONNECTION")
        sender = DroneSender(outbox, key, config)
        try:
            done = run_drone_link(sender, transport, station_addr, deadline_s=time.monotonic() + timeout_s)
        finally:
            transport.close()
        log.info("link: %s; outbox states %s", dict(sender.stats), outbox.states())
        return done
    finally:
        outbox.close()

"""``sylvan link-send``: send a drone's outbox to a base station over UDP or MAVLink TUNNEL.

sylvan link-send --outbox OUTBOX.db --key-file link.key --to udp:127.0.0.1:14600
sylvan link-send --outbox OUTBOX.db --key-file link.key --mavlink udpout:127.0.0.1:14550
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from mapping.cli_args import parse_address
from mission.link.keys import read_key_file
from mission.link.outbox import Outbox
from mission.link.sender import DroneSender, SenderConfig
from mission.link.transports import MavlinkTunnelTransport, UdpTransport, mavlink2_connection, run_drone_link

log = logging.getLogger(__name__)


def run(
    outbox_path: Path, key: bytes, to: str | None = None, mavlink: str | None = None,
    timeout_s: float = 3600.0, rate_bps: float | None = None,
) -> bool:  # fmt: skip
    """Send everything in the outbox; True when all of it was acknowledged before ``timeout_s``."""
    outbox = Outbox(outbox_path)
    try:
        if mavlink:
            transport = MavlinkTunnelTransport(mavlink2_connection(mavlink))
            station_addr = None
            config = SenderConfig.radio(rate_bps or 57600.0, mtu_bytes=transport.mtu_bytes)
        elif to:
            transport = UdpTransport()
            _, host, port = parse_address(to, ("udp",), "udp:127.0.0.1:14600")
            station_addr = (host, port)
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


def _cmd(args: argparse.Namespace) -> int:
    done = run(args.outbox, read_key_file(args.key_file), args.to, args.mavlink, args.timeout, args.rate_bps)
    return 0 if done else 1


def add_subcommand(subparsers: argparse._SubParsersAction) -> None:
    """Register ``link-send`` on the ``sylvan`` CLI."""
    p = subparsers.add_parser("link-send", help="send the drone's sightings outbox to a base station")
    p.add_argument("--outbox", type=Path, required=True, help="outbox SQLite file")
    p.add_argument("--key-file", type=Path, required=True, help="link key (hex), from `sylvan station key`")
    p.add_argument("--to", help="station address udp:HOST:PORT")
    p.add_argument("--mavlink", help="pymavlink connection string to tunnel over (TUNNEL messages)")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up after this many seconds")
    p.add_argument("--rate-bps", type=float, default=None, help="pacing rate (bit/s)")
    p.set_defaults(func=_cmd)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="sylvan")
    add_subcommand(parser.add_subparsers(dest="command", required=True))
    parsed = parser.parse_args()
    sys.exit(parsed.func(parsed))

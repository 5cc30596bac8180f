"""``sylvan link-send``: send a drone's outbox to a base station over UDP or MAVLink TUNNEL.

sylvan link-send --outbox OUTBOX.db --key-file link.key --to udp:127.0.0.1:14600
sylvan link-send --outbox OUTBOX.db --key-file link.key --mavlink udpout:127.0.0.1:14550

This module only parses arguments: the work is :func:`mission.link.send.send_outbox`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mission.link.keys import read_key_file
from mission.link.send import send_outbox


def _cmd(args: argparse.Namespace) -> int:
    key = read_key_file(args.key_file)
    done = send_outbox(args.outbox, key, args.to, args.mavlink, args.timeout, args.rate_bps)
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

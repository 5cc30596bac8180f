"""One warning for every simulated service that listens wider than loopback.

Every listening socket of the simulator (the MAVLink vehicle, the camera stream, the ArduPilot JSON backend)
defaults to 127.0.0.1: a simulated vehicle takes arming and flight commands from anyone who can reach it, so
binding it to another interface must be a visible choice.
"""

from __future__ import annotations

import logging

from mapping.network import is_loopback

log = logging.getLogger(__name__)


def warn_if_exposed(host: str, service: str) -> bool:
    """Logs a warning when ``host`` is not loopback; returns True when it warned."""
    if is_loopback(host):
        return False
    shown = host or "0.0.0.0"
    log.warning(
        "%s listens on %s, reachable from other machines (no authentication): use 127.0.0.1 unless "
        "another machine must connect",
        service,
        shown,
    )
    return True

"""Network-address helpers shared by every layer that opens a listening socket (simulator and station)."""

from __future__ import annotations

import ipaddress


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only.

    Args:
        host: a host name or an IPv4/IPv6 address as given to a listening socket.

    Returns:
        True for ``localhost``, 127.0.0.0/8 and ::1; False for any other name or address (``0.0.0.0``,
        ``::`` and the empty string, which listen on every interface, included).
    """
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

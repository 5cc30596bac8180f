"""Command-line argument types shared by every Sylvan command: sizes, addresses, seed ranges.

Each parser takes the text a person typed and returns a value, or raises :class:`ConfigError` (a
``ValueError``, which argparse reports as a usage error when the function is a ``type=``) saying what
form was expected.
"""

from __future__ import annotations

from mapping.errors import ConfigError


def parse_wxh(text: str, what: str = "size") -> tuple[int, int]:
    """``"320x240"`` -> (320, 240): two positive integers.

    Args:
        text: the argument.
        what: what the pair is, for the error message ("camera size", "board").
    """
    try:
        first, second = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ConfigError(f"{what} must look like WxH, e.g. 320x240, got {text!r}") from None
    if first <= 0 or second <= 0:
        raise ConfigError(f"{what} must be positive, got {text!r}")
    return first, second


def parse_seed_range(text: str) -> list[int]:
    """``"A-B"`` (inclusive, A <= B) or ``"A,B,C"`` -> the seeds."""
    try:
        if "-" in text:
            first, last = (int(t) for t in text.split("-", 1))
            if last < first:
                raise ValueError
            return list(range(first, last + 1))
        seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"seeds {text!r}: expected 'A-B' or 'A,B,C' with A <= B") from None
    if not seeds:
        raise ConfigError(f"seeds {text!r}: no seed given")
    return seeds


def parse_address(text: str, schemes: tuple[str, ...], example: str) -> tuple[str, str, int]:
    """``SCHEME:HOST:PORT`` (or ``SCHEME://HOST:PORT``) -> (scheme, host, port).

    Args:
        text: the address.
        schemes: the schemes accepted; the first is assumed when ``text`` has none and ``"http"`` is
            among them (``127.0.0.1:8080``).
        example: a valid address, quoted in the error.

    Raises:
        ConfigError: unknown scheme, no host, or a port outside 1..65535 (0 is allowed: "pick one").
    """
    text = str(text)
    scheme, sep, rest = text.partition(":")
    if rest.startswith("//"):
        rest = rest[2:]
    if (not sep or scheme not in schemes) and "http" in schemes and rest.isdigit():
        scheme, rest = schemes[0], text  # HOST:PORT with the scheme left out
    host, _, port = rest.rpartition(":")
    if scheme not in schemes or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"address {text!r}: expected {'|'.join(schemes)}:HOST:PORT, e.g. {example}")
    return scheme, host, int(port)

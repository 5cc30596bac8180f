"""Command-line argument types shared by every Sylvan command: sizes, addresses, seed ranges.

Each parser takes the text a person typed and returns a value, or raises :class:`ArgumentError` saying what
form was expected: a :class:`ConfigError` (so a ``ValueError``) for callers, and an
``argparse.ArgumentTypeError``, so a parser given as ``type=`` shows that message in the usage error.
"""

from __future__ import annotations

import argparse

from mapping.errors import ConfigError


class ArgumentError(ConfigError, argparse.ArgumentTypeError):
    """A command-line value is malformed (the message says which form was expected)."""


def parse_wxh(text: str, what: str = "size", example: str = "320x240") -> tuple[int, int]:
    """``"320x240"`` -> (320, 240): two positive integers.

    Args:
        text: the argument.
        what: what the pair is, for the error message ("camera size", "board").
        example: a valid value, quoted in the error.
    """
    try:
        first, second = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ArgumentError(f"{what} must look like WxH, e.g. {example}, got {text!r}") from None
    if first <= 0 or second <= 0:
        raise ArgumentError(f"{what} must be positive, got {text!r}")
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
        raise ArgumentError(f"seeds {text!r}: expected 'A-B' or 'A,B,C' with A <= B") from None
    if not seeds:
        raise ArgumentError(f"seeds {text!r}: no seed given")
    return seeds


def parse_address(
    text: str,
    schemes: tuple[str, ...],
    example: str,
    default_scheme: str | None = None,
    origin: str | None = None,
) -> tuple[str, str, int]:
    """``SCHEME:HOST:PORT`` (or ``SCHEME://HOST:PORT``) -> (scheme, host, port).

    Args:
        text: the address.
        schemes: the schemes accepted.
        example: a valid address, quoted in the error.
        default_scheme: the scheme of a bare ``HOST:PORT`` (None: a scheme is required). ``http`` addresses
            may always be bare (``127.0.0.1:8080``).
        origin: what gave the address (an option such as ``"--http"``), carried by the error.

    Raises:
        ConfigError: unknown scheme, no host, or a port outside 0..65535 (0: "pick a free one").
    """
    text = str(text)
    if default_scheme is None and "http" in schemes:
        default_scheme = "http"
    scheme, sep, rest = text.partition(":")
    if rest.startswith("//"):
        rest = rest[2:]
    if default_scheme is not None and (not sep or scheme not in schemes) and rest.isdigit():
        scheme, rest = default_scheme, text  # HOST:PORT with the scheme left out
    host, _, port = rest.rpartition(":")
    if scheme not in schemes or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ArgumentError(
            f"address {text!r}: expected {'|'.join(schemes)}:HOST:PORT, e.g. {example}", origin=origin
        )
    return scheme, host, int(port)

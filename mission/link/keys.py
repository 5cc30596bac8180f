"""Link key files: the fleet's shared key as hex text, readable only by its owner.

A station writes the file (``sylvan station key``) and a drone reads it (``sylvan link-send --key-file``).
"""

from __future__ import annotations

import os
from pathlib import Path

from mission.link.packet import load_key


def read_key_file(path: str | Path) -> bytes:
    """The link key in a file of hex text.

    Raises:
        ValueError: the text is not a valid key (the message names the file).
        FileNotFoundError: there is no such file.
    """
    path = Path(path)
    try:
        return load_key(path.read_text())
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error


def write_key_file(key: bytes, path: str | Path) -> Path:
    """Write ``key`` as hex text to ``path`` (created with mode 0600, or truncated); returns the path."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(key.hex() + "\n")
    return path

"""The station's link key: the fleet's shared secret that drones encrypt their sightings with.

The key is a key file's if one is given, else the one the station's database keeps (created at the first
start, so every station process on one PostgreSQL database shares it). A composition that makes the key
itself hands it to the station, which keeps it in its database (:func:`keep_link_key`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from mission.link.keys import read_key_file
from mission.link.packet import load_key, new_key
from mission.station.store import StationStore

log = logging.getLogger(__name__)

SETTING = "link_key"


def station_key(store: StationStore, key_file: Path | None = None) -> bytes:
    """The link key: from ``key_file``, else the database's (created on first use)."""
    if key_file is not None:
        return read_key_file(key_file)
    stored = store.setting(SETTING)
    if stored is None:
        stored = store.setdefault_setting(SETTING, new_key().hex())
        log.info(
            "link key in the database; give it to the drones with `sylvan station key --db %s`", store.path
        )
    return bytes.fromhex(stored)


def keep_link_key(store: StationStore, key: bytes) -> bytes:
    """Make ``key`` the database's link key (replacing any earlier one); returns it.

    Raises:
        ValueError: ``key`` is shorter than a link key must be.
    """
    key = load_key(key)
    store.set_setting(SETTING, key.hex())
    return key

"""Onboard outbox: a persistent store-and-forward queue of sightings (SQLite, WAL journal).

Each sighting (or update of one) is stored as link *parts* (0 metadata JSON, 1 thumbnail, 2.. burst) in one
transaction, so a crash at any point leaves either the whole sighting or none of it. A part leaves the queue
only when the station has acknowledged it durably (``mark_delivered``); a crash before that means it is sent
again and the station deduplicates by sighting id. Order: every queued metadata, then every thumbnail,
then every update, then the images of bursts and updates, so a new individual's first record overtakes
the bursts and updates of those queued before it; within each tier novel sightings first, then oldest
first.

A full disk (or the configured size cap, ``PRAGMA max_page_count``) makes ``put`` raise
:class:`OutboxFullError`; what the queue already holds is kept. A database written by a newer schema makes
the constructor raise :class:`~mission.link.schema.SchemaVersionError` without touching it.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path

from detection.runtime.sighting import FlightRecord, Sighting, SightingUpdate
from mission.link.schema import LinkStoreError, LinkStoreFullError, check_schema, is_disk_full

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_MAX_IMAGE_BYTES = 4 * 1024 * 1024
# Tiers: a sighting's metadata (0), its thumbnail (1), an update (2), images of bursts and updates (3).
_TIER = {0: 0, 1: 1}
_UPDATE_TIERS = {0: 2, 1: 3}


class OutboxError(LinkStoreError):
    """Base class of outbox errors."""


class OutboxFullError(OutboxError, LinkStoreFullError):
    """The disk (or the configured size cap) is full; the sighting was not queued, nothing else was lost."""


class SightingTooLargeError(OutboxError, ValueError):
    """An image exceeds the configured maximum size."""


@dataclass(frozen=True)
class PartRef:
    """One queued part: which sighting, which part, its size (bytes) and whether the sighting is novel.

    ``priority`` sorts parts in the order they should go (lower first): tier (metadata, thumbnail or
    update, burst), novel first, oldest first.
    """

    sighting_id: str
    part_index: int
    size: int
    novel: bool
    priority: tuple[int, int, int, int] = (0, 0, 0, 0)


class Outbox:
    """The persistent queue. Thread-safe (one connection behind a lock).

    Args:
        path: SQLite file (created if missing).
        max_image_bytes: largest accepted image (bytes); bigger ones raise SightingTooLargeError.
        max_pages: optional cap on the database size in pages, e.g. to keep a share of the disk free:
            ``put`` refuses (OutboxFullError) when the database would grow past it. SQLite's hard limit
            (``PRAGMA max_page_count``) is set 10 % higher, so acknowledgements and purges, which need a
            few pages, still work when the queue is full.
    """

    def __init__(
        self, path: str | Path, max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES, max_pages: int | None = None
    ) -> None:
        self.path = Path(path)
        self.max_image_bytes = max_image_bytes
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=10.0)
        try:
            self._conn.execute("PRAGMA journal_mode=WAL")
            # FULL: a committed put survives power loss too, not only a process crash.
            self._conn.execute("PRAGMA synchronous=FULL")
            with self._conn:
                self._conn.execute("BEGIN IMMEDIATE")
                check_schema(self._conn, SCHEMA_VERSION, "outbox")
                self._conn.executescript(
                    """
                    CREATE TABLE IF NOT EXISTS sightings (
                        seq INTEGER PRIMARY KEY AUTOINCREMENT,
                        sighting_id TEXT NOT NULL UNIQUE,
                        novel INTEGER NOT NULL,
                        queued_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now'))
                    );
                    CREATE TABLE IF NOT EXISTS parts (
                        sighting_id TEXT NOT NULL,
                        part_index INTEGER NOT NULL,
                        tier INTEGER NOT NULL,
                        novel INTEGER NOT NULL,
                        seq INTEGER NOT NULL,
                        data BLOB NOT NULL,
                        state TEXT NOT NULL DEFAULT 'pending',
                        PRIMARY KEY (sighting_id, part_index)
                    );
                    DROP INDEX IF EXISTS parts_order;
                    CREATE INDEX IF NOT EXISTS parts_priority
                        ON parts (state, tier, novel DESC, seq, part_index);
                    """
                )
            self.max_pages = max_pages
            if max_pages is not None:
                self._conn.execute(f"PRAGMA max_page_count={int(max_pages * 1.1) + 16}")
            self._page_size = self._conn.execute("PRAGMA page_size").fetchone()[0]
        except BaseException:
            self._conn.close()
            raise

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def put(self, sighting: Sighting | SightingUpdate | FlightRecord) -> bool:
        """Queue a sighting, an update of one or a flight record (all its parts, atomically), under its
        ``link_id``.

        An update's JSON (and a flight record) goes after every queued sighting's metadata and thumbnail,
        and an update's photo with the bursts, so a new individual's first record overtakes the updates of
        older ones.

        Returns:
            True if queued, False if a record with this id was already queued (idempotent).

        Raises:
            SightingTooLargeError: an image is larger than ``max_image_bytes``.
            OutboxFullError: the disk or the size cap is full; nothing was written, nothing lost.
        """
        for index, image in enumerate(sighting.images):
            if len(image) > self.max_image_bytes:
                raise SightingTooLargeError(
                    f"sighting {sighting.link_id} image part {index + 1} is {len(image)} bytes, "
                    f"over the {self.max_image_bytes}-byte limit"
                )
        parts = sighting.parts()
        novel = int(sighting.novel)
        tiers = _TIER if isinstance(sighting, Sighting) else _UPDATE_TIERS
        with self._lock:
            if self.max_pages is not None:
                used = self._conn.execute("PRAGMA page_count").fetchone()[0]
                used -= self._conn.execute("PRAGMA freelist_count").fetchone()[0]
                needed = sum(len(p) for p in parts) // self._page_size + len(parts) + 1
                if used + needed > self.max_pages:
                    raise OutboxFullError(
                        f"outbox {self.path} is full ({used} of {self.max_pages} pages used); sighting "
                        f"{sighting.link_id} not queued, the queued sightings are kept"
                    )
            try:
                with self._conn:
                    self._conn.execute("BEGIN IMMEDIATE")
                    cursor = self._conn.execute(
                        "INSERT OR IGNORE INTO sightings (sighting_id, novel) VALUES (?, ?)",
                        (sighting.link_id, novel),
                    )
                    if cursor.rowcount == 0:
                        return False
                    seq = cursor.lastrowid
                    self._conn.executemany(
                        "INSERT INTO parts (sighting_id, part_index, tier, novel, seq, data) "
                        "VALUES (?, ?, ?, ?, ?, ?)",
                        [
                            (sighting.link_id, index, tiers.get(index, 3), novel, seq, data)
                            for index, data in enumerate(parts)
                        ],
                    )
            except sqlite3.OperationalError as error:
                if is_disk_full(error):
                    raise OutboxFullError(
                        f"outbox {self.path} is full ({error}); sighting {sighting.link_id} not queued, "
                        "the queued sightings are kept"
                    ) from error
                raise
        return True

    def pending(self, limit: int = 64, exclude: set[tuple[str, int]] | None = None) -> list[PartRef]:
        """The next parts to send, in priority order, skipping ``exclude`` (parts already in flight)."""
        exclude = exclude or set()
        with self._lock:
            rows = self._conn.execute(
                "SELECT sighting_id, part_index, length(data), novel, tier, seq FROM parts "
                "WHERE state='pending' ORDER BY tier, novel DESC, seq, part_index LIMIT ?",
                (limit + len(exclude),),
            ).fetchall()
        refs = [
            PartRef(r[0], r[1], r[2], bool(r[3]), (r[4], -r[3], r[5], r[1]))
            for r in rows
            if (r[0], r[1]) not in exclude
        ]
        return refs[:limit]

    def read_part(self, sighting_id: str, part_index: int) -> bytes:
        """The bytes of one part. Raises KeyError if it is not in the outbox."""
        with self._lock:
            row = self._conn.execute(
                "SELECT data FROM parts WHERE sighting_id=? AND part_index=?", (sighting_id, part_index)
            ).fetchone()
        if row is None:
            raise KeyError((sighting_id, part_index))
        return bytes(row[0])

    def mark_delivered(self, parts: list[tuple[str, int]], state: str = "delivered") -> None:
        """Record durable acknowledgements (one transaction). ``state`` 'rejected' keeps the part unsent.

        Raises OutboxFullError if even that cannot be written (the parts stay pending: sent again later,
        deduplicated by the station).
        """
        if not parts:
            return
        with self._lock:
            try:
                with self._conn:
                    self._conn.execute("BEGIN IMMEDIATE")
                    self._conn.executemany(
                        "UPDATE parts SET state=? WHERE sighting_id=? AND part_index=?",
                        [(state, sid, index) for sid, index in parts],
                    )
            except sqlite3.OperationalError as error:
                if is_disk_full(error):
                    raise OutboxFullError(
                        f"outbox {self.path} is full: acknowledgement not recorded"
                    ) from error
                raise

    def pending_count(self) -> int:
        """Parts still waiting for an acknowledgement."""
        with self._lock:
            return self._conn.execute("SELECT count(*) FROM parts WHERE state='pending'").fetchone()[0]

    def sighting_count(self) -> int:
        with self._lock:
            return self._conn.execute("SELECT count(*) FROM sightings").fetchone()[0]

    def states(self) -> dict[str, int]:
        """Number of parts by state (pending, delivered, rejected)."""
        with self._lock:
            rows = self._conn.execute("SELECT state, count(*) FROM parts GROUP BY state").fetchall()
        return {state: count for state, count in rows}

    def purge_delivered(self) -> int:
        """Free the space of fully delivered sightings; returns how many were removed."""
        with self._lock, self._conn:
            self._conn.execute("BEGIN IMMEDIATE")
            done = [
                r[0]
                for r in self._conn.execute(
                    "SELECT sighting_id FROM parts GROUP BY sighting_id HAVING sum(state='pending')=0"
                )
            ]
            self._conn.executemany("DELETE FROM parts WHERE sighting_id=?", [(s,) for s in done])
            # The sightings row stays (small) so a re-put of the same id stays idempotent.
        return len(done)

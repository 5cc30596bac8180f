"""The station's database (SQLite, WAL): individuals and their updates, the flights that saw them, partial
transfers, review decisions, the fleet's catalogue.

Ingest is idempotent by (link id, part index): a part is stored once however often it arrives. A link id is
a sighting's id (an individual's first record) or an update's own id (a
:class:`~detection.runtime.sighting.SightingUpdate`). Chunks of parts larger than one packet are kept in
``chunks`` until the part is whole, so a transfer resumes after a station restart. Every part is validated
before it is stored (part 0 against the Sighting or SightingUpdate schema, images as JPEG with the SHA-256
the record declares); an invalid part is recorded in ``rejected_parts``, never in the review queue. The link
acknowledges a chunk only after the transaction holding it has committed.

Updates are applied by revision and individuals of several drones merged as
:mod:`mission.station.individuals` says; reviews as :mod:`mission.station.review` says; the catalogue, its
revisions and its reference embeddings as :mod:`mission.station.catalogue_store` says. A database of an
older schema version is migrated on opening (:mod:`mission.station.migrations`).

The logic is written once over :mod:`mission.station.sql`, so the same store runs on SQLite (a file, the
default) and on PostgreSQL (a ``postgresql://`` DSN, for a fleet: several drones and station processes
writing one database at once). :class:`StationStore` is the link receiver's
:class:`~mission.link.inbox.Inbox` (the parts themselves: :mod:`mission.station.ingest`) and the catalogue
sync's :class:`~mission.link.catalogue_sync.CatalogueSource`.
"""

from __future__ import annotations

import json
import logging
import threading
from contextlib import contextmanager
from pathlib import Path

from detection.runtime.sighting import PART_METADATA
from mapping.errors import StationError
from mission.link.inbox import ChunkResult
from mission.link.packet import STATUS_OK, DataChunk
from mission.link.schema import LinkStoreFullError, check_schema
from mission.station import flights, individuals, ingest, review_queries
from mission.station.database import open_database
from mission.station.ingest import FUTURE_SKEW_LIMIT_S, utc_now_iso
from mission.station.migrations import migrate
from mission.station.review import ACTIONS, STATUS_BY_ACTION, DecisionConflictError, ReviewError
from mission.station.review_queries import GridQuery
from mission.station.sql import Database, DatabaseUnavailableError
from mission.station.store_review import CatalogueAndReview

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3
DEFAULT_MAX_PART_BYTES = 8 * 1024 * 1024
__all__ = [
    "ACTIONS", "FUTURE_SKEW_LIMIT_S", "STATUS_BY_ACTION", "DecisionConflictError", "ReviewError",
    "StationStore", "StoreFullError", "StoreUnavailableError", "utc_now_iso",
]  # fmt: skip


class StoreFullError(StationError, LinkStoreFullError):
    """The station's disk (or size cap) is full: the batch was not stored and not acknowledged."""


class StoreUnavailableError(StoreFullError):
    """The database server is unreachable: the batch was not stored and not acknowledged (sent again)."""


class StationStore(CatalogueAndReview):
    """Thread-safe access to the station database (one connection behind a lock).

    Args:
        path: SQLite file (created if missing), or a PostgreSQL DSN ``postgresql://user@host:port/dbname``
            (the database must exist; the tables are created on first use).
        max_part_bytes: largest accepted part (bytes).
        max_pages: optional database size cap in pages (``PRAGMA max_page_count``; SQLite only).

    A database of schema version 1 is migrated to the current one on opening, its rows intact.

    Raises:
        SchemaVersionError: the database was written by a newer Sylvan (left untouched).
        StoreUnavailableError: a PostgreSQL server cannot be reached.
        ValueError: a bad DSN, or ``max_pages`` with PostgreSQL.
    """

    def __init__(
        self, path: str | Path, max_part_bytes: int = DEFAULT_MAX_PART_BYTES, max_pages: int | None = None
    ) -> None:
        self.max_part_bytes = max_part_bytes
        self.lock = threading.RLock()
        try:
            self.db: Database = open_database(path)
        except DatabaseUnavailableError as error:
            raise StoreUnavailableError(str(error)) from error
        self.dialect = self.db.dialect
        self.path = Path(path) if self.dialect == "sqlite" else self.db.describe()
        try:
            if max_pages is not None and self.dialect != "sqlite":
                raise ValueError("max_pages (a size cap in pages) exists only for a SQLite station database")
            with self.db.transaction():
                self.db.lock_schema()
                migrate(self.db, SCHEMA_VERSION)
                check_schema(self.db, SCHEMA_VERSION, "station")
                for statement in self.db.schema_statements():
                    self.db.execute(statement)
            if max_pages is not None:
                self.db.set_max_pages(max_pages)
        except BaseException:
            self.db.close()
            raise
        # Parts known stored or rejected, by link id then part index (a record may reject its images).
        self._done_status: dict[str, dict[int, int]] = {}

    @property
    def conn(self) -> Database:
        """The connection (``execute(sql, params)`` with ``?`` placeholders on either engine)."""
        return self.db

    def close(self) -> None:
        with self.lock:
            self.db.close()

    def __enter__(self) -> StationStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def transaction(self, keys: list[str] | None = None):
        """Locked write transaction; engine errors for a full disk or a lost server become StoreFullError."""
        try:
            with self.lock, self.db.transaction():
                if keys:
                    self.db.lock_keys(keys)
                yield self.db
        except DatabaseUnavailableError as error:
            raise StoreUnavailableError(str(error)) from error
        except self.db.errors as error:
            if self.db.is_full(error):
                raise StoreFullError(f"station database {self.path} is full ({error})") from error
            raise

    # -- settings -----------------------------------------------------------------------------------------
    def setting(self, key: str, default: str | None = None) -> str | None:
        with self.lock:
            row = self.db.one("SELECT value FROM settings WHERE key=?", (key,))
        return row[0] if row else default

    def set_setting(self, key: str, value: str) -> None:
        with self.transaction() as db:
            db.execute(
                "INSERT INTO settings (key, value) VALUES (?, ?) "
                "ON CONFLICT (key) DO UPDATE SET value=excluded.value",
                (key, value),
            )

    def setdefault_setting(self, key: str, value: str) -> str:
        """The value of ``key``, storing ``value`` first if there is none (race-free across stations)."""
        with self.transaction() as db:
            db.execute(
                "INSERT INTO settings (key, value) VALUES (?, ?) ON CONFLICT (key) DO NOTHING", (key, value)
            )
            return db.one("SELECT value FROM settings WHERE key=?", (key,))[0]

    # -- ingest ---------------------------------------------------------------------------------------------
    def part_status(self, sighting_id: str, part_index: int) -> int | None:
        """STATUS_OK / STATUS_REJECTED if the part is already stored or rejected, else None."""
        key = (sighting_id, part_index)
        known = self._done_status.get(sighting_id, {}).get(part_index)
        if known is not None:
            return known
        try:
            with self.lock:
                status = ingest.part_status(self.db, key)
        except DatabaseUnavailableError:
            return None  # unknown for now: the chunk is staged and the batch reports the outage
        if status is not None:
            self._done_status.setdefault(sighting_id, {})[part_index] = status
        return status

    def add_chunks(self, chunks: list[DataChunk]) -> list[ChunkResult]:
        """Store a batch of chunks in one transaction; completes, validates and stores whole parts.

        Returns one result per chunk (in order). Raises StoreFullError (batch rolled back) on a full disk,
        StoreUnavailableError (rolled back) when the database server is unreachable.
        """
        results: list[ChunkResult] = []
        finished: dict[tuple[str, int], int] = {}
        with self.transaction(sorted({chunk.sighting_id for chunk in chunks})):
            for chunk in chunks:
                key = (chunk.sighting_id, chunk.part_index)
                status = finished.get(key)
                if status is None:
                    status = ingest.part_status(self.db, key)
                if status is None:
                    status = ingest.add_chunk(self.db, key, chunk, self.max_part_bytes)
                if status is not None:
                    finished[key] = status
                results.append(ChunkResult(chunk, status is not None, status or STATUS_OK))
        # A record that arrived may have rejected images stored before it: those are asked again.
        records = {link_id for link_id, part_index in finished if part_index == PART_METADATA}
        for link_id in records:
            self._done_status.pop(link_id, None)
        for (link_id, part_index), status in finished.items():
            if part_index == PART_METADATA or link_id not in records:
                self._done_status.setdefault(link_id, {})[part_index] = status
        # A chunk of a part finished later in the same batch is covered by the part's DONE.
        return [
            ChunkResult(r.chunk, True, finished[(r.chunk.sighting_id, r.chunk.part_index)])
            if (r.chunk.sighting_id, r.chunk.part_index) in finished
            else r
            for r in results
        ]

    # -- queries ----------------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """Individuals by status (``merged`` ones apart), plus images, partial chunks and rejected parts."""
        with self.lock:
            out = {r[0]: r[1] for r in self.db.all("SELECT status, count(*) FROM sightings GROUP BY status")}
            for name, table in (("images", "images"), ("partial_chunks", "chunks"),
                                ("rejected_parts", "rejected_parts")):  # fmt: skip
                out[name] = self.db.one(f"SELECT count(*) FROM {table}")[0]
        return out

    def list_sightings(self, status: str | None = "pending", limit: int = 100, offset: int = 0) -> list[dict]:
        """Individuals (novel first for the review queue), without image bytes.

        Args:
            status: one status ('pending' is the review queue: merged individuals are not in it; 'merged'
                lists those), or None for all.

        Returns:
            Dicts of the ``sightings`` columns (``lat_deg``... of a survivor are its fused position,
            ``covariance_en_m2`` a list or None, ``embedding`` a list, ``merged_into`` the survivor's id
            or None), with ``images`` (its own part indices) and ``photos`` (its own and its updates',
            see :func:`mission.station.individuals.photos`).
        """
        query = "SELECT * FROM sightings"
        args: list = []
        if status is not None:
            query += " WHERE status=?"
            args.append(status)
        query += " ORDER BY novel DESC, time_utc, sighting_id LIMIT ? OFFSET ?"
        with self.lock:
            return self._row_dicts(self.db.dicts(query, (*args, int(limit), int(offset))))

    def review_page(self, query: GridQuery) -> tuple[list[dict], int]:
        """One page of the review grid and how many individuals match in all (see
        :func:`mission.station.review_queries.grid_page`)."""
        with self.lock:
            return review_queries.grid_page(self.db, query)

    def review_facets(self) -> dict[str, list]:
        """The drones and flights the review grid's filters offer (see
        :func:`mission.station.review_queries.facets`)."""
        with self.lock:
            return review_queries.facets(self.db)

    def _row_dicts(self, rows: list[dict]) -> list[dict]:
        """``sightings`` rows as :meth:`list_sightings` gives them, their photos fetched in one batch."""
        photos = individuals.photos_of(self.db, [row["sighting_id"] for row in rows])
        for out in rows:
            out["scores"] = json.loads(out["scores"])
            out["novel"] = bool(out["novel"])
            out["clock_suspect"] = bool(out["clock_suspect"])
            out["metadata"] = json.loads(out["metadata"])
            out["covariance_en_m2"] = json.loads(out["covariance_en_m2"]) if out["covariance_en_m2"] else None
            out["embedding"] = individuals.embedding_list(out["embedding"])
            out["photos"] = photos[out["sighting_id"]]
            out["images"] = [p["part_index"] for p in out["photos"] if p["source"] == "sighting"]
        return rows

    def get_sighting(self, sighting_id: str) -> dict | None:
        """One individual as :meth:`list_sightings` gives it, plus ``decisions``, ``members`` (the
        individuals merged into it, each as in :meth:`list_sightings`) and ``all_photos`` (its photos, then
        its members')."""
        with self.lock:
            rows = self.db.dicts("SELECT * FROM sightings WHERE sighting_id=?", (sighting_id,))
            if not rows:
                return None
            out = self._row_dicts(rows)[0]
            out["decisions"] = self.db.dicts(
                "SELECT * FROM decisions WHERE sighting_id=? ORDER BY id", (sighting_id,)
            )
            out["members"] = self._row_dicts(
                self.db.dicts(
                    "SELECT * FROM sightings WHERE merged_into=? ORDER BY sighting_id", (sighting_id,)
                )
            )
        out["all_photos"] = out["photos"] + [p for m in out["members"] for p in m["photos"]]
        return out

    def flights(self) -> list[dict]:
        """Every survey flight, latest take-off first (see :func:`mission.station.flights.flight_dict`)."""
        with self.lock:
            return flights.list_flights(self.db)

    def get_flight(self, flight_id: str) -> dict | None:
        """One flight (as :meth:`flights`), or None."""
        with self.lock:
            return flights.get_flight(self.db, flight_id)

    def get_image(self, link_id: str, part_index: int) -> bytes | None:
        """The bytes of a photo: part ``part_index`` of a sighting or of an update (``link_id``)."""
        with self.lock:
            row = self.db.one(
                "SELECT data FROM images WHERE sighting_id=? AND part_index=?", (link_id, part_index)
            )
        return bytes(row[0]) if row else None

    def image_rows(self, sighting_ids: list[str] | None = None) -> list[tuple[str, str, int, bytes]]:
        """Every photo of the individuals (all, or those named) and of those merged into them.

        Returns:
            ``(sighting_id, link_id, part_index, data)``: the individual the photo belongs to (a merged
            one's photos belong to its survivor), where it was stored (a sighting's or an update's id) and
            its bytes; by individual, then as :meth:`get_sighting`'s ``all_photos``.
        """
        with self.lock:
            if sighting_ids is None:
                sighting_ids = [r[0] for r in self.db.all(
                    "SELECT sighting_id FROM sightings WHERE merged_into IS NULL ORDER BY sighting_id"
                )]  # fmt: skip
            out = []
            for sighting_id in sorted(set(sighting_ids)):
                group = [sighting_id, *individuals.members(self.db, sighting_id)]
                for member in group:
                    for photo in individuals.photos(self.db, member):
                        data = self.get_image(photo["link_id"], photo["part_index"])
                        if data is not None:
                            out.append((sighting_id, photo["link_id"], photo["part_index"], data))
        return out

"""The station's database (SQLite, WAL): inbox of sightings, partial transfers, review decisions, catalogue.

Ingest is idempotent by (sighting id, part index): a part is stored once however often it arrives. Chunks of
parts larger than one packet are kept in ``chunks`` until the part is whole, so a transfer resumes after a
station restart. Every part is validated before it is stored (metadata against the Sighting schema, images
as JPEG with the SHA-256 the metadata declares); an invalid part is recorded in ``rejected_parts``, never in
the review queue. The link acknowledges a chunk only after the transaction holding it has committed.

The logic is written once over :mod:`mission.station.sql`, so the same store runs on SQLite (a file, the
default) and on PostgreSQL (a ``postgresql://`` DSN, for a fleet: several drones and station processes
writing one database at once). :class:`StationStore` is the link receiver's
:class:`~mission.link.inbox.Inbox`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import uuid
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from detection.runtime.sighting import PART_METADATA, SightingError, SightingMetadata, is_jpeg
from mapping.errors import StationError
from mission.link.inbox import ChunkResult
from mission.link.packet import STATUS_OK, STATUS_REJECTED, DataChunk
from mission.link.schema import LinkStoreFullError, check_schema
from mission.station.database import open_database
from mission.station.sql import Database, DatabaseUnavailableError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_MAX_PART_BYTES = 8 * 1024 * 1024
FUTURE_SKEW_LIMIT_S = 300.0
ACTIONS = ("confirm_new", "assign", "reject")
STATUS_BY_ACTION = {"confirm_new": "confirmed_new", "assign": "assigned", "reject": "rejected"}


class StoreFullError(StationError, LinkStoreFullError):
    """The station's disk (or size cap) is full: the batch was not stored and not acknowledged."""


class StoreUnavailableError(StoreFullError):
    """The database server is unreachable: the batch was not stored and not acknowledged (sent again)."""


class ReviewError(StationError, ValueError):
    """A review action is invalid (unknown sighting, action or species); the message says which."""


def utc_now_iso() -> str:
    return datetime.now(tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _parse_utc(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


class StationStore:
    """Thread-safe access to the station database (one connection behind a lock).

    Args:
        path: SQLite file (created if missing), or a PostgreSQL DSN ``postgresql://user@host:port/dbname``
            (the database must exist; the tables are created on first use).
        max_part_bytes: largest accepted part (bytes).
        max_pages: optional database size cap in pages (``PRAGMA max_page_count``; SQLite only).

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
                check_schema(self.db, SCHEMA_VERSION, "station")
                for statement in self.db.schema_statements():
                    self.db.execute(statement)
            if max_pages is not None:
                self.db.set_max_pages(max_pages)
        except BaseException:
            self.db.close()
            raise
        self._done_status: dict[tuple[str, int], int] = {}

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
        if key in self._done_status:
            return self._done_status[key]
        try:
            with self.lock:
                status = self._part_status_db(key)
        except DatabaseUnavailableError:
            return None  # unknown for now: the chunk is staged and the batch reports the outage
        if status is not None:
            self._done_status[key] = status
        return status

    def _part_status_db(self, key: tuple[str, int]) -> int | None:
        # One round trip (it matters on a PostgreSQL server): rejected?, stored?
        if key[1] == PART_METADATA:
            stored, stored_args = "SELECT count(*) FROM sightings WHERE sighting_id=?", (key[0],)
        else:
            stored, stored_args = "SELECT count(*) FROM images WHERE sighting_id=? AND part_index=?", key
        rejected, found = self.db.one(
            f"SELECT (SELECT count(*) FROM rejected_parts WHERE sighting_id=? AND part_index=?), ({stored})",
            (*key, *stored_args),
        )
        if rejected:
            return STATUS_REJECTED
        return STATUS_OK if found else None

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
                    status = self._part_status_db(key)
                if status is None:
                    status = self._add_chunk(key, chunk)
                if status is not None:
                    finished[key] = status
                results.append(ChunkResult(chunk, status is not None, status or STATUS_OK))
        self._done_status.update(finished)
        # A chunk of a part finished later in the same batch is covered by the part's DONE.
        return [
            ChunkResult(r.chunk, True, finished[(r.chunk.sighting_id, r.chunk.part_index)])
            if (r.chunk.sighting_id, r.chunk.part_index) in finished
            else r
            for r in results
        ]

    def _add_chunk(self, key: tuple[str, int], chunk: DataChunk) -> int | None:
        if chunk.total > self.max_part_bytes:
            return self._reject(key, f"part of {chunk.total} bytes over the {self.max_part_bytes}-byte limit")
        if chunk.offset == 0 and len(chunk.data) == chunk.total:
            return self._complete_part(key, chunk.data)
        row = self.db.one("SELECT total FROM chunks WHERE sighting_id=? AND part_index=? LIMIT 1", key)
        if row is not None and row[0] != chunk.total:
            log.warning("chunk of %s declares %d bytes, earlier chunks %d: dropped", key, chunk.total, row[0])
            return None
        self.db.execute(
            'INSERT INTO chunks (sighting_id, part_index, "offset", total, data) VALUES (?,?,?,?,?) '
            "ON CONFLICT DO NOTHING",
            (*key, chunk.offset, chunk.total, chunk.data),
        )
        rows = self.db.all(
            'SELECT "offset", data FROM chunks WHERE sighting_id=? AND part_index=? ORDER BY "offset"', key
        )
        buffer, covered = bytearray(), 0
        for offset, data in rows:
            if offset > covered:
                return None  # a gap: not complete yet
            end = offset + len(data)
            if end > covered:
                buffer += data[covered - offset :]
                covered = end
        if covered < chunk.total:
            return None
        self.db.execute("DELETE FROM chunks WHERE sighting_id=? AND part_index=?", key)
        return self._complete_part(key, bytes(buffer))

    def _reject(self, key: tuple[str, int], reason: str) -> int:
        log.warning("rejected part %s: %s", key, reason)
        self.db.execute(
            "INSERT INTO rejected_parts (sighting_id, part_index, reason, received_utc) VALUES (?,?,?,?) "
            "ON CONFLICT DO NOTHING",
            (*key, reason, utc_now_iso()),
        )
        return STATUS_REJECTED

    def _complete_part(self, key: tuple[str, int], data: bytes) -> int:
        sighting_id, part_index = key
        now = utc_now_iso()
        if part_index == PART_METADATA:
            try:
                meta = SightingMetadata.from_json_bytes(data)
            except SightingError as error:
                return self._reject(key, str(error)[:500])
            if meta.sighting_id != sighting_id:
                return self._reject(key, "metadata sighting_id differs from the packet's")
            skew_s = (_parse_utc(meta.time_utc) - _parse_utc(now)).total_seconds()
            self.db.execute(
                "INSERT INTO sightings (sighting_id, drone_id, metadata, t_ns, time_utc, lat_deg, "
                "lon_deg, alt_m, uncertainty_m, species_id, novel, scores, model_version, part_count, "
                "received_utc, clock_skew_s, clock_suspect) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) "
                "ON CONFLICT DO NOTHING",
                (
                    sighting_id, meta.drone_id, data.decode(), meta.t_ns, meta.time_utc, meta.lat_deg,
                    meta.lon_deg, meta.alt_m, meta.uncertainty_m, meta.species_id, int(meta.novel),
                    json.dumps(meta.scores), meta.model_version, meta.part_count, now, skew_s,
                    int(skew_s > FUTURE_SKEW_LIMIT_S),
                ),
            )  # fmt: skip
            if skew_s > FUTURE_SKEW_LIMIT_S:
                log.warning(
                    "sighting %s is dated %.0f s in the future: drone clock skew", sighting_id, skew_s
                )
            self._check_images(meta)
            return STATUS_OK
        if not is_jpeg(data):
            return self._reject(key, "image part is not a JPEG")
        digest = hashlib.sha256(data).hexdigest()
        meta_row = self.db.one("SELECT metadata FROM sightings WHERE sighting_id=?", (sighting_id,))
        if meta_row is not None:
            meta = SightingMetadata.model_validate_json(meta_row[0])
            if part_index >= meta.part_count or meta.image_sha256[part_index - 1] != digest:
                return self._reject(key, "image does not match the SHA-256 in the metadata")
        self.db.execute(
            "INSERT INTO images (sighting_id, part_index, data, sha256, received_utc) VALUES (?,?,?,?,?) "
            "ON CONFLICT DO NOTHING",
            (sighting_id, part_index, data, digest, now),
        )
        return STATUS_OK

    def _check_images(self, meta: SightingMetadata) -> None:
        """Images that arrived before their metadata must match it; mismatches are removed and logged."""
        for part_index, digest in self.db.all(
            "SELECT part_index, sha256 FROM images WHERE sighting_id=?", (meta.sighting_id,)
        ):
            if part_index >= meta.part_count or meta.image_sha256[part_index - 1] != digest:
                log.error("image %s/%d does not match its metadata: removed", meta.sighting_id, part_index)
                self.db.execute(
                    "DELETE FROM images WHERE sighting_id=? AND part_index=?", (meta.sighting_id, part_index)
                )
                self._reject((meta.sighting_id, part_index), "image did not match the metadata")

    # -- queries ----------------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """Sightings by status, plus images, partial chunks and rejected parts."""
        with self.lock:
            out = {r[0]: r[1] for r in self.db.all("SELECT status, count(*) FROM sightings GROUP BY status")}
            for name, table in (("images", "images"), ("partial_chunks", "chunks"),
                                ("rejected_parts", "rejected_parts")):  # fmt: skip
                out[name] = self.db.one(f"SELECT count(*) FROM {table}")[0]
        return out

    def list_sightings(self, status: str | None = "pending", limit: int = 100, offset: int = 0) -> list[dict]:
        """Sightings (newest-novel first for the review queue), without image bytes."""
        query = "SELECT * FROM sightings"
        args: list = []
        if status is not None:
            query += " WHERE status=?"
            args.append(status)
        query += " ORDER BY novel DESC, time_utc, sighting_id LIMIT ? OFFSET ?"
        with self.lock:
            rows = self.db.dicts(query, (*args, int(limit), int(offset)))
            return [self._row_dict(row) for row in rows]

    def _row_dict(self, out: dict) -> dict:
        out["scores"] = json.loads(out["scores"])
        out["novel"] = bool(out["novel"])
        out["clock_suspect"] = bool(out["clock_suspect"])
        out["metadata"] = json.loads(out["metadata"])
        out["images"] = [
            r[0]
            for r in self.db.all(
                "SELECT part_index FROM images WHERE sighting_id=? ORDER BY part_index", (out["sighting_id"],)
            )
        ]
        return out

    def get_sighting(self, sighting_id: str) -> dict | None:
        with self.lock:
            rows = self.db.dicts("SELECT * FROM sightings WHERE sighting_id=?", (sighting_id,))
            if not rows:
                return None
            out = self._row_dict(rows[0])
            out["decisions"] = self.db.dicts(
                "SELECT * FROM decisions WHERE sighting_id=? ORDER BY id", (sighting_id,)
            )
        return out

    def get_image(self, sighting_id: str, part_index: int) -> bytes | None:
        with self.lock:
            row = self.db.one(
                "SELECT data FROM images WHERE sighting_id=? AND part_index=?", (sighting_id, part_index)
            )
        return bytes(row[0]) if row else None

    def image_rows(self, sighting_ids: list[str] | None = None) -> list[tuple[str, int, bytes]]:
        with self.lock:
            rows = self.db.all(
                "SELECT sighting_id, part_index, data FROM images ORDER BY sighting_id, part_index"
            )
        wanted = set(sighting_ids) if sighting_ids is not None else None
        return [(r[0], r[1], bytes(r[2])) for r in rows if wanted is None or r[0] in wanted]

    # -- catalogue and review ------------------------------------------------------------------------
    def add_species(
        self, species_id: str, scientific_name: str, vernacular_name: str | None = None,
        source: str = "catalogue", added_by: str | None = None,
    ) -> None:  # fmt: skip
        """Add (or replace) a catalogue species."""
        if not species_id.strip() or not scientific_name.strip():
            raise ReviewError("species_id and scientific_name must not be empty")
        with self.transaction() as db:
            db.execute(
                "INSERT INTO catalogue (species_id, scientific_name, vernacular_name, source, added_by, "
                "added_utc) VALUES (?,?,?,?,?,?) ON CONFLICT (species_id) DO UPDATE SET "
                "scientific_name=excluded.scientific_name, vernacular_name=excluded.vernacular_name, "
                "source=excluded.source, added_by=excluded.added_by, added_utc=excluded.added_utc",
                (species_id, scientific_name, vernacular_name, source, added_by, utc_now_iso()),
            )

    def catalogue(self) -> list[dict]:
        """The species catalogue (what the next flight should know), sorted by id."""
        with self.lock:
            return self.db.dicts("SELECT * FROM catalogue ORDER BY species_id")

    def decide(
        self, sighting_id: str, action: str, username: str, note: str = "",
        species_id: str | None = None, scientific_name: str | None = None,
    ) -> dict:  # fmt: skip
        """Record a reviewer's decision and update the sighting (and the catalogue for a new species).

        Args:
            action: 'confirm_new' (needs ``scientific_name``, e.g. a provisional name; adds a catalogue
                species, id ``species_id`` or generated), 'assign' (needs an existing catalogue
                ``species_id``) or 'reject'.
            username: who decided (stored with the decision).

        Returns:
            The updated sighting. Raises ReviewError for invalid input.
        """
        if action not in ACTIONS:
            raise ReviewError(f"unknown action {action!r}; expected one of {', '.join(ACTIONS)}")
        note = (note or "")[:4000]
        now = utc_now_iso()
        # Two reviewers deciding at once (or two stations on one PostgreSQL) serialise on the sighting and
        # on the catalogue, so a species id is taken once.
        with self.transaction([f"review:{sighting_id}", "catalogue"]) as db:
            if not db.one("SELECT 1 FROM sightings WHERE sighting_id=?", (sighting_id,)):
                raise ReviewError(f"no sighting {sighting_id!r}")
            if action == "confirm_new":
                name = (scientific_name or "").strip()
                if not name or len(name) > 200:
                    raise ReviewError("confirm_new needs a scientific_name (1-200 characters)")
                species_id = (species_id or "").strip() or f"new-{uuid.uuid4().hex[:8]}"
                if db.one("SELECT 1 FROM catalogue WHERE species_id=?", (species_id,)):
                    raise ReviewError(f"species_id {species_id!r} already exists; use assign")
                db.execute(
                    "INSERT INTO catalogue (species_id, scientific_name, source, added_by, added_utc) "
                    "VALUES (?,?,?,?,?)",
                    (species_id, name, f"sighting:{sighting_id}", username, now),
                )
            elif action == "assign":
                row = db.one("SELECT scientific_name FROM catalogue WHERE species_id=?", (species_id or "",))
                if row is None:
                    raise ReviewError(f"assign needs a catalogue species_id; {species_id!r} is unknown")
                name = row[0]
            else:
                species_id, name = None, None
            db.execute(
                "INSERT INTO decisions (sighting_id, action, species_id, scientific_name, note, username, "
                "decided_utc) VALUES (?,?,?,?,?,?,?)",
                (sighting_id, action, species_id, name, note, username, now),
            )
            db.execute(
                "UPDATE sightings SET status=?, scientific_name=?, decided_species_id=?, reviewed_by=?, "
                "reviewed_utc=? WHERE sighting_id=?",
                (STATUS_BY_ACTION[action], name, species_id, username, now, sighting_id),
            )
        return self.get_sighting(sighting_id) or {}

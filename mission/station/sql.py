"""The station's SQL dialect layer: one connection API over SQLite (default) and PostgreSQL (a fleet).

The store's logic is written once, in SQL both engines run (``?`` placeholders, ``INSERT ... ON CONFLICT``).
What differs lives here: column types in the schema, placeholder style, how a write transaction starts, how
concurrent writers to the same sighting are serialised, and which errors mean "disk full" or "database
gone" (both answered by not acknowledging, so the drones keep the data and send it again).

This module holds the shared base and the SQLite engine; :mod:`mission.station.store_pg` the PostgreSQL one,
and :func:`mission.station.database.open_database` picks one for a location.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from mapping.errors import StationError
from mission.link.schema import is_disk_full

# Columns schema version 2 added to version 1's tables (name, type): the migration adds them as they are.
V2_COLUMNS = {
    "sightings": [
        ("revision", "INTEGER NOT NULL DEFAULT 0"), ("first_seen_t_ns", "{bigint}"),
        ("last_seen_t_ns", "{bigint}"), ("observations", "INTEGER NOT NULL DEFAULT 1"),
        ("covariance_en_m2", "TEXT"), ("embedding", "{blob}"), ("merged_into", "TEXT"),
    ],
    "catalogue": [("revision", "INTEGER NOT NULL DEFAULT 0"), ("removed", "INTEGER NOT NULL DEFAULT 0")],
}  # fmt: skip

# Columns schema version 3 added to version 2's tables: flights, decisions as a history (the decision an
# individual stands on, what each one replaced and why, a second reviewer's validation), reviewer roles,
# provisional and edited catalogue names.
V3_COLUMNS = {
    "sightings": [
        ("flight_id", "TEXT"), ("decision_id", "{bigint}"), ("validated_by", "TEXT"),
        ("validated_utc", "TEXT"),
    ],
    "decisions": [
        ("reason", "TEXT"), ("supersedes", "{bigint}"), ("kind", "TEXT NOT NULL DEFAULT 'decision'"),
    ],
    "users": [("role", "TEXT NOT NULL DEFAULT 'reviewer'")],
    "catalogue": [
        ("provisional", "INTEGER NOT NULL DEFAULT 0"), ("edited_by", "TEXT"), ("edited_utc", "TEXT"),
    ],
}  # fmt: skip

# The schema once (version 3), with the types that differ between engines as {placeholders}.
SCHEMA_TEMPLATE = """
CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sightings (
    sighting_id TEXT PRIMARY KEY, drone_id TEXT NOT NULL, metadata TEXT NOT NULL, t_ns {bigint} NOT NULL,
    time_utc TEXT NOT NULL, lat_deg {real} NOT NULL, lon_deg {real} NOT NULL, alt_m {real} NOT NULL,
    uncertainty_m {real} NOT NULL, species_id TEXT, novel INTEGER NOT NULL, scores TEXT NOT NULL,
    model_version TEXT NOT NULL, part_count INTEGER NOT NULL, received_utc TEXT NOT NULL,
    clock_skew_s {real} NOT NULL, clock_suspect INTEGER NOT NULL DEFAULT 0,
    status TEXT NOT NULL DEFAULT 'pending', scientific_name TEXT, decided_species_id TEXT,
    reviewed_by TEXT, reviewed_utc TEXT{sightings_v2}{sightings_v3});
CREATE INDEX IF NOT EXISTS sightings_status ON sightings (status, novel DESC, time_utc);
CREATE INDEX IF NOT EXISTS sightings_merged ON sightings (merged_into);
CREATE INDEX IF NOT EXISTS sightings_time ON sightings (status, time_utc);
CREATE INDEX IF NOT EXISTS sightings_utc ON sightings (time_utc);
CREATE INDEX IF NOT EXISTS sightings_novel_time ON sightings (novel DESC, time_utc);
CREATE INDEX IF NOT EXISTS sightings_species ON sightings (species_id, status, time_utc);
CREATE INDEX IF NOT EXISTS sightings_decided_species ON sightings (decided_species_id, status, time_utc);
CREATE INDEX IF NOT EXISTS sightings_flight ON sightings (flight_id, status, time_utc);
CREATE INDEX IF NOT EXISTS sightings_drone ON sightings (drone_id, status, time_utc);
CREATE TABLE IF NOT EXISTS updates (
    update_id TEXT PRIMARY KEY, sighting_id TEXT NOT NULL, drone_id TEXT NOT NULL, revision INTEGER NOT NULL,
    metadata TEXT NOT NULL, received_utc TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS updates_sighting ON updates (sighting_id, revision);
CREATE TABLE IF NOT EXISTS images (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, data {blob} NOT NULL, sha256 TEXT NOT NULL,
    received_utc TEXT NOT NULL, PRIMARY KEY (sighting_id, part_index));
CREATE TABLE IF NOT EXISTS chunks (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, "offset" {bigint} NOT NULL,
    total {bigint} NOT NULL, data {blob} NOT NULL, PRIMARY KEY (sighting_id, part_index, "offset"));
CREATE TABLE IF NOT EXISTS rejected_parts (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, reason TEXT NOT NULL, received_utc TEXT NOT NULL,
    PRIMARY KEY (sighting_id, part_index));
CREATE TABLE IF NOT EXISTS decisions (
    id {serial_pk}, sighting_id TEXT NOT NULL, action TEXT NOT NULL,
    species_id TEXT, scientific_name TEXT, note TEXT NOT NULL, username TEXT NOT NULL,
    decided_utc TEXT NOT NULL{decisions_v3});
CREATE INDEX IF NOT EXISTS decisions_sighting ON decisions (sighting_id, id);
CREATE TABLE IF NOT EXISTS catalogue (
    species_id TEXT PRIMARY KEY, scientific_name TEXT NOT NULL, vernacular_name TEXT,
    source TEXT NOT NULL, added_by TEXT, added_utc TEXT NOT NULL{catalogue_v2}{catalogue_v3});
CREATE TABLE IF NOT EXISTS catalogue_embeddings (
    id {serial_pk}, species_id TEXT NOT NULL, model_version TEXT NOT NULL, vector {blob} NOT NULL,
    source TEXT NOT NULL, added_utc TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS catalogue_embeddings_species ON catalogue_embeddings (species_id, model_version);
CREATE TABLE IF NOT EXISTS users (
    username TEXT PRIMARY KEY, password_hash TEXT NOT NULL, created_utc TEXT NOT NULL{users_v3});
CREATE TABLE IF NOT EXISTS web_sessions (
    token_sha256 TEXT PRIMARY KEY, username TEXT NOT NULL, csrf TEXT NOT NULL, expires_utc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS flights (
    flight_id TEXT PRIMARY KEY, record_id TEXT NOT NULL, drone_id TEXT NOT NULL, revision INTEGER NOT NULL,
    metadata TEXT NOT NULL, started_utc TEXT NOT NULL, ended_utc TEXT, received_utc TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS flights_record ON flights (record_id);
CREATE TABLE IF NOT EXISTS catalogue_photos (
    id {serial_pk}, species_id TEXT NOT NULL, data {blob} NOT NULL, licence TEXT, added_by TEXT,
    added_utc TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS catalogue_photos_species ON catalogue_photos (species_id);
CREATE TABLE IF NOT EXISTS login_failures (
    key TEXT PRIMARY KEY, failures INTEGER NOT NULL, locked_until_utc TEXT, last_failure_utc TEXT NOT NULL);
"""


class DatabaseUnavailableError(StationError):
    """The database server cannot be reached (the batch was not stored); the store raises it as
    :class:`~mission.station.store.StoreUnavailableError`."""


class Database:
    """One connection (autocommit outside :meth:`transaction`) speaking the store's SQL.

    Subclasses set ``dialect``, ``types`` (the schema's {placeholders}) and ``errors`` (the driver's base
    error class), and implement ``_connect``, ``_begin``/``_commit``/``_rollback``, ``lock_keys``,
    ``is_full`` and ``is_unavailable``.
    """

    dialect = ""
    types: dict[str, str] = {}
    errors: type[BaseException] = Exception
    integrity_errors: type[BaseException] = Exception

    def __init__(self, location: str) -> None:
        self.location = location
        self.conn: Any = self._connect()
        self._depth = 0

    # -- to implement ----------------------------------------------------------------------------------
    def _connect(self) -> Any:
        raise NotImplementedError

    def _begin(self) -> None:
        raise NotImplementedError

    def _commit(self) -> None:
        self.conn.commit()

    def _rollback(self) -> None:
        self.conn.rollback()

    def lock_keys(self, keys: Iterable[str]) -> None:
        """Serialise this transaction against others touching the same keys (e.g. sighting ids)."""
        raise NotImplementedError

    def lock_schema(self) -> None:
        """Serialise creating or checking the schema (several stations may start at once)."""
        self.lock_keys(["sylvan-station-schema"])

    def is_full(self, error: BaseException) -> bool:
        raise NotImplementedError

    def is_unavailable(self, error: BaseException) -> bool:
        return False

    def sql(self, statement: str) -> str:
        """The statement in this driver's placeholder style (the store writes ``?``)."""
        return statement

    # -- shared ------------------------------------------------------------------------------------------
    def column_type(self, template: str) -> str:
        """A column type of :data:`V2_COLUMNS` (``{bigint}``...) in this engine's words."""
        return template.format(**self.types)

    def schema_statements(self) -> list[str]:
        """The CREATE statements of the current schema (each ``IF NOT EXISTS``)."""
        added = {
            f"{table}_v{version}": "".join(f", {name} {self.column_type(kind)}" for name, kind in columns)
            for version, added_columns in ((2, V2_COLUMNS), (3, V3_COLUMNS))
            for table, columns in added_columns.items()
        }
        text = SCHEMA_TEMPLATE.format(**self.types, **added)
        return [s.strip() for s in text.split(";") if s.strip()]

    def execute(self, statement: str, params: Sequence[Any] = ()) -> Any:
        """Run one statement; returns the driver's cursor (iterable of tuples, ``fetchone``, ``fetchall``)."""
        return self.conn.execute(self.sql(statement), tuple(params))

    def one(self, statement: str, params: Sequence[Any] = ()) -> tuple | None:
        return self.execute(statement, params).fetchone()

    def all(self, statement: str, params: Sequence[Any] = ()) -> list[tuple]:
        return list(self.execute(statement, params).fetchall())

    def dicts(self, statement: str, params: Sequence[Any] = ()) -> list[dict]:
        cursor = self.execute(statement, params)
        names = [d[0] for d in cursor.description]
        return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]

    @contextmanager
    def transaction(self) -> Iterator[Database]:
        """A write transaction (nested uses join the outer one); rolled back on any exception."""
        if self._depth:
            self._depth += 1
            try:
                yield self
            finally:
                self._depth -= 1
            return
        self._begin()
        self._depth = 1
        try:
            yield self
        except BaseException:
            self._depth = 0
            self._safe_rollback()
            raise
        self._depth = 0
        try:
            self._commit()
        except BaseException:
            self._safe_rollback()
            raise

    def _safe_rollback(self) -> None:
        try:
            self._rollback()
        except self.errors:
            pass

    def close(self) -> None:
        self.conn.close()

    def describe(self) -> str:
        """The location for messages (a DSN without its password)."""
        return self.location


class SqliteDatabase(Database):
    """SQLite in WAL mode with full fsync; writers serialise on ``BEGIN IMMEDIATE``."""

    dialect = "sqlite"
    types = {
        "bigint": "INTEGER", "real": "REAL", "blob": "BLOB", "serial_pk": "INTEGER PRIMARY KEY AUTOINCREMENT",
    }  # fmt: skip
    errors = sqlite3.Error
    integrity_errors = sqlite3.IntegrityError

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.location, isolation_level=None, check_same_thread=False, timeout=10.0)
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
        except BaseException:
            conn.close()
            raise
        return conn

    def _begin(self) -> None:
        self.conn.execute("BEGIN IMMEDIATE")

    def _commit(self) -> None:
        self.conn.execute("COMMIT")

    def _rollback(self) -> None:
        if self.conn.in_transaction:
            self.conn.execute("ROLLBACK")

    def lock_keys(self, keys: Iterable[str]) -> None:
        """Nothing to do: BEGIN IMMEDIATE already made this the only writer."""

    def is_full(self, error: BaseException) -> bool:
        return isinstance(error, sqlite3.OperationalError) and is_disk_full(error)

    def set_max_pages(self, max_pages: int) -> None:
        self.conn.execute(f"PRAGMA max_page_count={int(max_pages)}")

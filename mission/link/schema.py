"""What the stores at both ends of the sightings link share: the schema-version check, full-disk detection
and their errors.

The drone's :class:`~mission.link.outbox.Outbox` and the station's store are SQLite (or PostgreSQL)
databases that each record the schema version they were written with. Opening a database written by a
newer Sylvan raises :class:`SchemaVersionError` and leaves it untouched. A store that cannot take more data
raises a :class:`LinkStoreFullError`: nothing of the operation was written, nothing already stored was
lost, and on the station nothing is acknowledged, so the drone sends it again.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from typing import Any, Protocol

from mapping.errors import LinkError


class LinkStoreError(LinkError):
    """A store at either end of the link (the drone's outbox, the station's inbox) refused or failed."""


class LinkStoreFullError(LinkStoreError):
    """The store's disk (or its configured size cap) is full: nothing of the operation was written."""


class SchemaVersionError(LinkStoreError, ValueError):
    """The database was written by a newer (or unknown) version of Sylvan (a ValueError, so the CLI prints
    it as bad input rather than a traceback)."""


class Connection(Protocol):
    """What :func:`check_schema` needs of a connection: ``execute(sql, params)`` with ``?`` placeholders."""

    def execute(self, statement: str, params: Sequence[Any] = ()) -> Any: ...


def check_schema(conn: Connection, expected: int, what: str) -> None:
    """Create the ``schema_version`` table or check it, inside the caller's transaction.

    Args:
        conn: the database (``sqlite3.Connection`` or the station's dialect layer).
        expected: the schema version this code writes.
        what: the database's role in messages ("outbox", "station").

    Raises:
        SchemaVersionError: the database has a newer version, or an older one without a migration.
    """
    conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
    row = conn.execute("SELECT max(version) FROM schema_version").fetchone()
    if row[0] is None:
        conn.execute("INSERT INTO schema_version (version) VALUES (?)", (expected,))
    elif row[0] > expected:
        raise SchemaVersionError(
            f"{what} database has schema version {row[0]}, newer than this Sylvan ({expected}); "
            "upgrade Sylvan — the database was left untouched"
        )
    elif row[0] < expected:
        raise SchemaVersionError(f"{what} database schema version {row[0]} is older and has no migration")


def is_disk_full(error: sqlite3.Error) -> bool:
    """True for SQLite's 'database or disk is full' (SQLITE_FULL)."""
    return getattr(error, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL or "full" in str(error).lower()

"""Opening the station's database: a SQLite file (the default) or a PostgreSQL DSN (a fleet).

A SQLite database file is readable by its owner only (mode 0600): a new one is created so before SQLite
writes to it, and SQLite gives its ``-wal`` and ``-shm`` files the database file's mode.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from mission.station.sql import Database, SqliteDatabase

log = logging.getLogger(__name__)

PG_PREFIXES = ("postgresql://", "postgres://")
PRIVATE_MODE = 0o600


def is_postgres(location: str | Path) -> bool:
    """True for a ``postgresql://`` or ``postgres://`` DSN."""
    return isinstance(location, str) and location.startswith(PG_PREFIXES)


def open_database(location: str | Path) -> Database:
    """A :class:`~mission.station.sql.Database` for a SQLite path or a PostgreSQL DSN.

    Raises:
        DatabaseUnavailableError: a PostgreSQL server cannot be reached.
        ValueError: a bad DSN.
        RuntimeError: a DSN, and psycopg 3 is not installed.
    """
    if is_postgres(location):
        # Imported here: psycopg (~0.2 s) loads only for a fleet's DSN, not for every SQLite station.
        from mission.station.store_pg import PostgresDatabase

        return PostgresDatabase(str(location))
    if str(location) != ":memory:" and not str(location).startswith("file:"):
        make_private(Path(location))
    return SqliteDatabase(str(location))


def make_private(path: Path) -> None:
    """Create ``path`` empty with mode 0600 if missing; tighten an existing database file (and its
    ``-wal``/``-shm``) that others could read, with a warning (one left so by an older Sylvan)."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_MODE))
        return
    except FileNotFoundError:
        return  # no such directory: SQLite's own error says so
    except FileExistsError:
        pass
    for file in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        try:
            if file.stat().st_mode & 0o077:
                file.chmod(PRIVATE_MODE)
                log.warning("%s could be read by other users: now mode 0600", file)
        except FileNotFoundError:
            continue
        except PermissionError:
            log.warning("%s can be read by other users and is not ours to chmod", file)

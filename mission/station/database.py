"""Opening the station's database: a SQLite file (the default) or a PostgreSQL DSN (a fleet)."""

from __future__ import annotations

from pathlib import Path

from mission.station.sql import Database, SqliteDatabase

PG_PREFIXES = ("postgresql://", "postgres://")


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
    return SqliteDatabase(str(location))

"""Upgrading a station database written by an older Sylvan, in place, inside the opening transaction.

Schema versions:

1. sightings, images, chunks, rejected parts, decisions, catalogue (names only), users, web sessions.
2. Individuals and the fleet's catalogue: ``sightings`` gains the individual's latest revision, first/last
   seen, observations, horizontal covariance, appearance embedding and ``merged_into`` (cross-drone
   merging); ``updates`` holds :class:`~detection.runtime.sighting.SightingUpdate` records; ``catalogue``
   gains a ``revision`` (the catalogue-sync counter) and ``removed``; ``catalogue_embeddings`` holds the
   reference embeddings per species and detector ``model_version``.

A migration only adds (``ALTER TABLE ... ADD COLUMN``, new tables): rows already stored are kept as they are.
The link's :func:`~mission.link.schema.check_schema` still refuses a newer database and leaves it untouched.
"""

from __future__ import annotations

import logging

from mission.station.sql import V2_COLUMNS, Database

log = logging.getLogger(__name__)


def stored_version(db: Database) -> int | None:
    """The schema version the database records, or None for a new database."""
    db.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
    return db.one("SELECT max(version) FROM schema_version")[0]


def migrate(db: Database, target: int) -> None:
    """Bring a database of an older schema version up to ``target``, inside the caller's transaction.

    A new database (no version yet) and one of another version than 1 below ``target`` are left alone:
    the schema check that follows creates the first or refuses the second.
    """
    version = stored_version(db)
    if version is None or version >= target:
        return
    if version == 1 and target >= 2:
        _migrate_1_to_2(db)
        version = 2
    db.execute("UPDATE schema_version SET version=?", (version,))


def _migrate_1_to_2(db: Database) -> None:
    for table, columns in V2_COLUMNS.items():
        for name, kind in columns:
            db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {db.column_type(kind)}")
    # The species a version-1 station knew become catalogue revisions 1..N (oldest first), so a drone that
    # asks from revision 0 gets them all.
    rows = db.all("SELECT species_id FROM catalogue ORDER BY added_utc, species_id")
    for revision, (species_id,) in enumerate(rows, start=1):
        db.execute("UPDATE catalogue SET revision=? WHERE species_id=?", (revision, species_id))
    db.execute("UPDATE sightings SET last_seen_t_ns=t_ns, first_seen_t_ns=t_ns")
    log.info("station database migrated from schema version 1 to 2 (%d catalogue species)", len(rows))

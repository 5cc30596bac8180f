"""Upgrading a station database written by an older Sylvan, in place, inside the opening transaction.

Schema versions:

1. sightings, images, chunks, rejected parts, decisions, catalogue (names only), users, web sessions.
2. Individuals and the fleet's catalogue: ``sightings`` gains the individual's latest revision, first/last
   seen, observations, horizontal covariance, appearance embedding and ``merged_into`` (cross-drone
   merging); ``updates`` holds :class:`~detection.runtime.sighting.SightingUpdate` records; ``catalogue``
   gains a ``revision`` (the catalogue-sync counter) and ``removed``; ``catalogue_embeddings`` holds the
   reference embeddings per species and detector ``model_version``.
3. Flights and decisions as a history: ``flights`` (one row per survey flight: its area, track and times);
   ``sightings`` gains its ``flight_id``, the ``decision_id`` it stands on and a second reviewer's
   validation; ``decisions`` gain the ``reason`` for a change, the decision they ``supersede`` and their
   ``kind``; ``users`` a ``role``; ``catalogue`` a ``provisional`` flag and who edited it last;
   ``catalogue_photos`` holds reference photos; ``login_failures`` the login throttle.

A migration only adds (``ALTER TABLE ... ADD COLUMN``, new tables): rows already stored are kept as they are.
The link's :func:`~mission.link.schema.check_schema` still refuses a newer database and leaves it untouched.
"""

from __future__ import annotations

import logging

from mission.station.sql import V2_COLUMNS, V3_COLUMNS, Database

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
    if version == 2 and target >= 3:
        _migrate_2_to_3(db)
        version = 3
    db.execute("UPDATE schema_version SET version=?", (version,))


def _add_columns(db: Database, added: dict[str, list[tuple[str, str]]]) -> None:
    for table, columns in added.items():
        for name, kind in columns:
            db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {db.column_type(kind)}")


def _migrate_1_to_2(db: Database) -> None:
    _add_columns(db, V2_COLUMNS)
    # The species a version-1 station knew become catalogue revisions 1..N (oldest first), so a drone that
    # asks from revision 0 gets them all.
    rows = db.all("SELECT species_id FROM catalogue ORDER BY added_utc, species_id")
    for revision, (species_id,) in enumerate(rows, start=1):
        db.execute("UPDATE catalogue SET revision=? WHERE species_id=?", (revision, species_id))
    db.execute("UPDATE sightings SET last_seen_t_ns=t_ns, first_seen_t_ns=t_ns")
    log.info("station database migrated from schema version 1 to 2 (%d catalogue species)", len(rows))


def _migrate_2_to_3(db: Database) -> None:
    _add_columns(db, V3_COLUMNS)
    # An individual stands on its latest decision; each earlier one on it is superseded by the next.
    db.execute(
        "UPDATE sightings SET decision_id="
        "(SELECT max(id) FROM decisions d WHERE d.sighting_id=sightings.sighting_id)"
    )
    db.execute(
        "UPDATE decisions SET supersedes=(SELECT max(p.id) FROM decisions p "
        "WHERE p.sighting_id=decisions.sighting_id AND p.id < decisions.id)"
    )
    log.info("station database migrated from schema version 2 to 3")

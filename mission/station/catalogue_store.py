"""The station's species catalogue, the fleet's source of truth: species, reference embeddings, revisions.

Every change of the catalogue (a species added or renamed, given a reference embedding, removed) takes the
next catalogue *revision* (1, 2, ...), stored on the species' row: a species' ``revision`` is that of its
latest change, and the catalogue's revision is the highest. Changes are made inside a transaction holding
the ``catalogue`` lock key, so two station processes on one PostgreSQL database number them once.

Reference embeddings are kept per species and detector ``model_version`` (``catalogue_embeddings``, float32
vectors); a species' prototype for a model version is the normalised mean of its embeddings for it, as the
drone's :meth:`detection.runtime.catalogue.Catalogue.prototypes` computes it. A reviewer's ``confirm_new``
or ``assign`` adds the individual's embedding to the species (and removes it from a species an earlier
decision gave it to), so the next drones know it.

A station starts from the shipped catalogue (:func:`seed_from_file`): names and the reference embeddings of
every model version, as revisions 1..N, once (only while the station's catalogue is empty and unseeded).

The functions take the database inside the caller's transaction; :class:`~mission.station.store.StationStore`
opens it and offers them as methods (it is the link's
:class:`~mission.link.catalogue_sync.CatalogueSource`).
"""

from __future__ import annotations

import logging
import sqlite3
from pathlib import Path

import numpy as np

from mapping.errors import StationError
from mission.link.catalogue_sync import CatalogueChange
from mission.station.sql import Database

log = logging.getLogger(__name__)

CATALOGUE_LOCK = "catalogue"
SEEDED_SETTING = "catalogue_seeded_from"
MAX_PROTOTYPE_DIMS = 255  # a CATALOGUE change carries at most 255 prototype values (catalogue_sync.py)


class CatalogueInputError(StationError, ValueError):
    """A catalogue change got bad input (an empty name, an unknown species); the message says which."""


def catalogue_revision(db: Database) -> int:
    """The latest catalogue revision (0: no change yet)."""
    return int(db.one("SELECT coalesce(max(revision), 0) FROM catalogue")[0])


def _next_revision(db: Database) -> int:
    return catalogue_revision(db) + 1


def add_species(
    db: Database, species_id: str, scientific_name: str, vernacular_name: str | None, source: str,
    added_by: str | None, now: str,
) -> int:  # fmt: skip
    """Add a species, rename it, or bring it back after a removal; its revision (unchanged if nothing did).

    Raises:
        CatalogueInputError: an empty id or name.
    """
    if not species_id.strip() or not scientific_name.strip():
        raise CatalogueInputError("species_id and scientific_name must not be empty")
    row = db.one(
        "SELECT scientific_name, vernacular_name, removed, revision FROM catalogue WHERE species_id=?",
        (species_id,),
    )
    if row is not None and (row[0], row[1] or "", row[2]) == (scientific_name, vernacular_name or "", 0):
        return int(row[3])
    revision = _next_revision(db)
    db.execute(
        "INSERT INTO catalogue (species_id, scientific_name, vernacular_name, source, added_by, added_utc, "
        "revision, removed) VALUES (?,?,?,?,?,?,?,0) ON CONFLICT (species_id) DO UPDATE SET "
        "scientific_name=excluded.scientific_name, vernacular_name=excluded.vernacular_name, "
        "source=excluded.source, added_by=excluded.added_by, added_utc=excluded.added_utc, "
        "revision=excluded.revision, removed=0",
        (species_id, scientific_name, vernacular_name, source, added_by, now, revision),
    )
    return revision


def remove_species(db: Database, species_id: str) -> int:
    """Mark a species removed (drones drop it); its revision. Raises CatalogueInputError if unknown."""
    if not db.one("SELECT 1 FROM catalogue WHERE species_id=? AND removed=0", (species_id,)):
        raise CatalogueInputError(f"no catalogue species {species_id!r}")
    revision = _next_revision(db)
    db.execute("UPDATE catalogue SET removed=1, revision=? WHERE species_id=?", (revision, species_id))
    return revision


def add_embedding(
    db: Database, species_id: str, model_version: str, vector, source: str, now: str, touch: bool = True
) -> int | None:
    """Add a reference embedding to a species; the species' revision, or None if the vector was refused.

    With ``touch`` the species takes a new revision (its prototype changed); without, the caller's change
    of the species in the same transaction (just made) carries it.

    A vector that is empty, not finite, longer than a catalogue change carries, or of another length than
    the embeddings already kept for ``model_version`` is not added (logged).
    """
    vector = np.asarray(vector, np.float32).reshape(-1)
    if not len(vector) or not np.all(np.isfinite(vector)) or not np.linalg.norm(vector) > 0:
        return None
    if len(vector) > MAX_PROTOTYPE_DIMS:
        log.warning("embedding of %s has %d values, over the catalogue link's %d: not added",
                    source, len(vector), MAX_PROTOTYPE_DIMS)  # fmt: skip
        return None
    other = db.one("SELECT vector FROM catalogue_embeddings WHERE model_version=? LIMIT 1", (model_version,))
    if other is not None and len(bytes(other[0])) != vector.nbytes:
        log.warning("embedding of %s for %s has another length than the catalogue's: not added",
                    source, model_version)  # fmt: skip
        return None
    db.execute(
        "INSERT INTO catalogue_embeddings (species_id, model_version, vector, source, added_utc) "
        "VALUES (?,?,?,?,?)",
        (species_id, model_version, vector.tobytes(), source, now),
    )
    if touch:
        return _touch(db, species_id)
    return int(db.one("SELECT revision FROM catalogue WHERE species_id=?", (species_id,))[0])


def remove_embeddings(db: Database, source: str) -> None:
    """Remove the reference embeddings added from ``source``; each species that had one gets a revision."""
    species = [r[0] for r in db.all(
        "SELECT DISTINCT species_id FROM catalogue_embeddings WHERE source=? ORDER BY species_id", (source,)
    )]  # fmt: skip
    db.execute("DELETE FROM catalogue_embeddings WHERE source=?", (source,))
    for species_id in species:
        _touch(db, species_id)


def _touch(db: Database, species_id: str) -> int:
    revision = _next_revision(db)
    db.execute("UPDATE catalogue SET revision=? WHERE species_id=?", (revision, species_id))
    return revision


def prototype(db: Database, species_id: str, model_version: str) -> np.ndarray | None:
    """The species' unit prototype for a model version (normalised mean embedding), or None without one."""
    rows = db.all(
        "SELECT vector FROM catalogue_embeddings WHERE species_id=? AND model_version=? ORDER BY id",
        (species_id, model_version),
    )
    if not rows:
        return None
    mean = np.stack([np.frombuffer(bytes(r[0]), np.float32) for r in rows]).astype(np.float64).mean(0)
    norm = float(np.linalg.norm(mean))
    return (mean / norm).astype(np.float32) if norm > 0 else None


def catalogue_changes(
    db: Database, since_revision: int, model_version: str, limit: int
) -> list[CatalogueChange]:
    """The latest change of each species changed after ``since_revision``, oldest first, at most ``limit``."""
    rows = db.all(
        "SELECT revision, species_id, scientific_name, vernacular_name, removed FROM catalogue "
        "WHERE revision>? ORDER BY revision LIMIT ?",
        (int(since_revision), max(int(limit), 0)),
    )
    return [
        CatalogueChange(
            revision=int(revision),
            species_id=species_id,
            scientific_name=name,
            vernacular_name=vernacular or "",
            model_version=model_version,
            prototype=None if removed else prototype(db, species_id, model_version),
            removed=bool(removed),
        )  # fmt: skip
        for revision, species_id, name, vernacular, removed in rows
    ]


def seed_from_file(db: Database, path: Path, now: str) -> int:
    """Seed an empty, never-seeded station catalogue from a catalogue file; the species added.

    Names come first (revisions 1..N), then each model version's reference embeddings, so the seeded
    species' prototypes equal the file's. The caller holds the ``catalogue`` lock.
    """
    if catalogue_revision(db) or db.one("SELECT 1 FROM settings WHERE key=?", (SEEDED_SETTING,)):
        return 0
    from detection.runtime.catalogue import Catalogue  # OpenCV: only when a station is first started

    path = Path(path)
    if not path.is_file():
        log.warning("no species catalogue at %s: the station starts with an empty one", path)
        return 0
    with Catalogue.open(path, create=False) as shipped:
        species = shipped.list_species()
        by_version = {version: shipped.embeddings(version) for version in _model_versions(path)}
    # Each species once, its embeddings with it: one revision per species.
    for entry in species:
        revision = _next_revision(db)
        db.execute(
            "INSERT INTO catalogue (species_id, scientific_name, vernacular_name, source, added_by, "
            "added_utc, revision, removed) VALUES (?,?,?,?,?,?,?,0) ON CONFLICT (species_id) DO NOTHING",
            (entry.species_id, entry.scientific_name, entry.common_name, f"catalogue:{path.name}", None, now,
             revision),
        )  # fmt: skip
        for version, (ids, vectors) in by_version.items():
            for species_id, vector in zip(ids, vectors, strict=True):
                if species_id == entry.species_id:
                    db.execute(
                        "INSERT INTO catalogue_embeddings (species_id, model_version, vector, source, "
                        "added_utc) VALUES (?,?,?,?,?)",
                        (species_id, version, np.asarray(vector, np.float32).tobytes(),
                         f"catalogue:{path.name}", now),
                    )  # fmt: skip
    db.execute("INSERT INTO settings (key, value) VALUES (?, ?) ON CONFLICT (key) DO NOTHING",
               (SEEDED_SETTING, f"{path} {now}"))  # fmt: skip
    log.info("station catalogue seeded from %s: %d species, model versions %s", path, len(species),
             ", ".join(sorted(by_version)) or "none")  # fmt: skip
    return len(species)


def _model_versions(path: Path) -> list[str]:
    # The Catalogue API reads embeddings by model version but does not list the versions: ask the file.
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return [r[0] for r in conn.execute("SELECT DISTINCT model_version FROM embeddings ORDER BY 1")]
    finally:
        conn.close()

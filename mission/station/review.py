"""A reviewer's decision on an individual, and what it teaches the catalogue.

``confirm_new`` adds a catalogue species (named by the reviewer), ``assign`` names a catalogue species,
``reject`` dismisses the individual. For the first two, the appearance embedding of the individual and of
every individual merged into it becomes a reference embedding of the species under its ``model_version``
(replacing what an earlier decision on it gave another species), so the drones stop calling it novel. A
merged individual is decided through its survivor. The decision and its catalogue change are one
transaction, holding the ``catalogue`` and ``merge`` lock keys and the individual's.
"""

from __future__ import annotations

import uuid

from mapping.errors import StationError
from mission.station import catalogue_store
from mission.station.individuals import embedding_list
from mission.station.sql import Database

ACTIONS = ("confirm_new", "assign", "reject")
MAX_SPECIES_ID = 128  # as a sighting's species_id
STATUS_BY_ACTION = {"confirm_new": "confirmed_new", "assign": "assigned", "reject": "rejected"}


class ReviewError(StationError, ValueError):
    """A review action is invalid (unknown sighting, action or species); the message says which."""


def lock_keys(sighting_id: str) -> list[str]:
    """The keys a decision on ``sighting_id`` holds."""
    return [f"review:{sighting_id}", catalogue_store.CATALOGUE_LOCK, "merge"]


def decide(
    db: Database, sighting_id: str, action: str, username: str, note: str, species_id: str | None,
    scientific_name: str | None, now: str,
) -> None:  # fmt: skip
    """Record the decision and apply it (see the module docstring), inside the caller's transaction.

    Raises:
        ReviewError: an unknown action or individual, a merged one, a missing or taken name, an unknown
            species.
    """
    if action not in ACTIONS:
        raise ReviewError(f"unknown action {action!r}; expected one of {', '.join(ACTIONS)}")
    note = (note or "")[:4000]
    row = db.one("SELECT status, merged_into FROM sightings WHERE sighting_id=?", (sighting_id,))
    if row is None:
        raise ReviewError(f"no sighting {sighting_id!r}")
    if row[0] == "merged":
        raise ReviewError(f"sighting {sighting_id} was merged into {row[1]}: decide on that one")
    source = f"sighting:{sighting_id}"
    if action == "confirm_new":
        name = (scientific_name or "").strip()
        if not name or len(name) > 200:
            raise ReviewError("confirm_new needs a scientific_name (1-200 characters)")
        species_id = (species_id or "").strip() or f"new-{uuid.uuid4().hex[:8]}"
        if len(species_id) > MAX_SPECIES_ID:
            raise ReviewError(f"species_id is over {MAX_SPECIES_ID} characters")
        if db.one("SELECT 1 FROM catalogue WHERE species_id=?", (species_id,)):
            raise ReviewError(f"species_id {species_id!r} already exists; use assign")
        catalogue_store.remove_embeddings(db, source)
        catalogue_store.add_species(db, species_id, name, None, source, username, now)
        _teach(db, sighting_id, species_id, source, now, new_revision=False)
    elif action == "assign":
        found = db.one(
            "SELECT scientific_name FROM catalogue WHERE species_id=? AND removed=0", (species_id or "",)
        )
        if found is None:
            raise ReviewError(f"assign needs a catalogue species_id; {species_id!r} is unknown")
        name = found[0]
        catalogue_store.remove_embeddings(db, source)
        _teach(db, sighting_id, species_id, source, now, new_revision=True)
    else:
        species_id, name = None, None
        catalogue_store.remove_embeddings(db, source)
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


def _teach(
    db: Database, sighting_id: str, species_id: str, source: str, now: str, new_revision: bool
) -> None:
    """The embeddings of the individual and its merged members become references of the species."""
    rows = db.all(
        "SELECT model_version, embedding FROM sightings WHERE (sighting_id=? OR merged_into=?) "
        "AND embedding IS NOT NULL ORDER BY sighting_id",
        (sighting_id, sighting_id),
    )
    for model_version, blob in rows:
        catalogue_store.add_embedding(
            db, species_id, model_version, embedding_list(blob), source, now, touch=new_revision
        )

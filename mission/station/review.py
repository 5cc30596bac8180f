"""Reviewers' decisions on individuals, kept as a history, and what they teach the catalogue.

``confirm_new`` adds a catalogue species (named by the reviewer, or a generated provisional name, and
provisional either way until an admin names it), ``assign`` names a catalogue species, ``reject`` dismisses
the individual. For the first two, the appearance embedding of the individual and of every individual
merged into it becomes a reference embedding of the species under its ``model_version`` (replacing what an
earlier decision on it gave another species), so the drones stop calling it novel. A merged individual is
decided through its survivor.

Decisions are never overwritten: each is a row of ``decisions`` (who, when, note; a change also its
``reason`` and the decision it ``supersedes``) and the individual stands on the latest (``decision_id``).
The caller says which decision it saw (``expected_decision_id``, None for an undecided individual); when
another reviewer changed it since, :class:`DecisionConflictError` carries the current one and nothing is
written. A species a review created leaves the catalogue when the last individual standing on it is
decided otherwise (the drones drop it at their next sync).

``validate`` is the second reviewer's check (Agouti's "validated"): another user than the one whose
decision stands agrees with it; a row of kind ``validation`` (its ``supersedes`` names the decision it
validates) and the individual's ``validated_by``/``validated_utc``. Any later change clears them.

A decision and its catalogue change are one transaction, holding the ``catalogue`` and ``merge`` lock keys
and the individuals'.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping, Sequence

from mapping.errors import StationError
from mission.station import catalogue_store
from mission.station.individuals import embedding_list
from mission.station.sql import Database

ACTIONS = ("confirm_new", "assign", "reject", "validate")
MAX_SPECIES_ID = 128  # as a sighting's species_id
MAX_NAME_CHARS = 200
MAX_TEXT_CHARS = 4000  # a note or a reason
STATUS_BY_ACTION = {"confirm_new": "confirmed_new", "assign": "assigned", "reject": "rejected"}
DECIDED_STATUSES = ("confirmed_new", "assigned")  # an individual in one of these stands on its species
DECISION_FIELDS = (
    "id", "sighting_id", "action", "species_id", "scientific_name", "note", "username", "decided_utc",
    "reason", "supersedes", "kind",
)  # fmt: skip


class ReviewError(StationError, ValueError):
    """A review action is invalid (unknown sighting, action or species); the message says which."""


class DecisionConflictError(ReviewError):
    """The individual's decision is not the one the reviewer saw: another reviewer changed it since.

    Attributes:
        conflicts: sighting id -> its current decision (a dict of :data:`DECISION_FIELDS` plus
            ``validated_by``, or None for an undecided individual), for every conflicting individual.
        current: the first one's current decision (the only one for a single decision).
    """

    def __init__(self, conflicts: dict[str, dict | None]) -> None:
        self.conflicts = conflicts
        self.current = next(iter(conflicts.values()))
        parts = [f"{sighting_id}: {describe(decision)}" for sighting_id, decision in conflicts.items()]
        super().__init__(
            "the decision changed since you saw it (" + "; ".join(parts) + "): nothing was saved; "
            "look at the current decision and decide again"
        )


def describe(decision: dict | None) -> str:
    """A decision in words for a person ("assign Gentiana lutea by ana at ...", or "undecided")."""
    if decision is None:
        return "undecided"
    what = " ".join(v for v in (decision["action"], decision.get("scientific_name") or "") if v)
    return f"{what} by {decision['username']} at {decision['decided_utc']} (decision {decision['id']})"


def lock_keys(sighting_ids: Sequence[str]) -> list[str]:
    """The keys a decision on ``sighting_ids`` holds (the individuals' in sorted order, as every engine
    takes them, then the catalogue's and the merging's)."""
    return [*(f"review:{s}" for s in sorted(set(sighting_ids))), catalogue_store.CATALOGUE_LOCK, "merge"]


def current_decision(db: Database, sighting_id: str) -> dict | None:
    """The decision an individual stands on, with its ``validated_by`` (None: undecided)."""
    rows = db.dicts(
        f"SELECT {', '.join('d.' + f for f in DECISION_FIELDS)}, s.validated_by, s.validated_utc "
        "FROM sightings s JOIN decisions d ON d.id = s.decision_id WHERE s.sighting_id=?",
        (sighting_id,),
    )
    return rows[0] if rows else None


def decide(
    db: Database, sighting_ids: Sequence[str], action: str, username: str, note: str | None,
    species_id: str | None, scientific_name: str | None, expected: Mapping[str, int | None],
    reason: str | None, now: str,
) -> None:  # fmt: skip
    """Record one decision on each individual and apply it (see the module docstring), all or none, inside
    the caller's transaction. A ``confirm_new`` of several individuals makes them one new species.

    Args:
        expected: sighting id -> the decision id the reviewer saw (missing or None: undecided).
        reason: why an earlier decision is changed (needed then, ignored otherwise).

    Raises:
        DecisionConflictError: an individual's decision is not the one expected (every such one listed).
        ReviewError: an unknown action or individual, a merged one, a missing reason, a bad or taken name,
            an unknown species, a validation by the one whose decision stands.
    """
    if action not in ACTIONS:
        raise ReviewError(f"unknown action {action!r}; expected one of {', '.join(ACTIONS)}")
    sighting_ids = list(dict.fromkeys(sighting_ids))
    if not sighting_ids:
        raise ReviewError("no sighting to decide on")
    note, reason = (note or "")[:MAX_TEXT_CHARS], (reason or "").strip()[:MAX_TEXT_CHARS]
    guesses = []  # the detector's species of each, to name it when it is not in the catalogue
    for sighting_id in sighting_ids:
        row = db.one(
            "SELECT status, merged_into, species_id FROM sightings WHERE sighting_id=?", (sighting_id,)
        )
        if row is None:
            raise ReviewError(f"no sighting {sighting_id!r}")
        if row[0] == "merged":
            raise ReviewError(f"sighting {sighting_id} was merged into {row[1]}: decide on that one")
        guesses.append(row[2])
    current = {s: current_decision(db, s) for s in sighting_ids}
    conflicts = {
        s: current[s] for s in sighting_ids if (current[s] or {}).get("id") != _as_id(expected.get(s))
    }
    if conflicts:
        raise DecisionConflictError(conflicts)
    if action == "validate":
        for sighting_id in sighting_ids:
            _validate(db, sighting_id, current[sighting_id], username, note, now)
        return
    changed = [s for s in sighting_ids if current[s] is not None]
    if changed and not reason:
        raise ReviewError(
            f"changing a decision needs a reason ({changed[0]}: {describe(current[changed[0]])})"
        )
    if action == "confirm_new":
        species_id, name = _new_species(db, species_id, scientific_name, sighting_ids[0], username, now)
    elif action == "assign":
        found = db.one(
            "SELECT scientific_name FROM catalogue WHERE species_id=? AND removed=0", (species_id or "",)
        )
        if found is None:
            raise ReviewError(_unknown_species(species_id, guesses))
        name = found[0]
    else:
        species_id, name = None, None
    left = set()
    for sighting_id in sighting_ids:
        before = current[sighting_id]
        if before is not None and before["action"] in STATUS_BY_ACTION and before["species_id"]:
            left.add(before["species_id"])
        source = f"sighting:{sighting_id}"
        catalogue_store.remove_embeddings(db, source)
        if species_id is not None:
            # A new species' own change (just made) carries its first embeddings; an existing one takes one.
            _teach(db, sighting_id, species_id, source, now, new_revision=action == "assign")
        db.execute(
            "INSERT INTO decisions (sighting_id, action, species_id, scientific_name, note, username, "
            "decided_utc, reason, supersedes, kind) VALUES (?,?,?,?,?,?,?,?,?,'decision')",
            (sighting_id, action, species_id, name, note, username, now, reason if before else None,
             before["id"] if before else None),
        )  # fmt: skip
        decision_id = db.one("SELECT max(id) FROM decisions WHERE sighting_id=?", (sighting_id,))[0]
        db.execute(
            "UPDATE sightings SET status=?, scientific_name=?, decided_species_id=?, reviewed_by=?, "
            "reviewed_utc=?, decision_id=?, validated_by=NULL, validated_utc=NULL WHERE sighting_id=?",
            (STATUS_BY_ACTION[action], name, species_id, username, now, decision_id, sighting_id),
        )
    for left_species in sorted(left - {species_id}):
        _drop_if_unused(db, left_species)


def _as_id(value) -> int | None:
    """A decision id as the caller sent it (an int, or digits), or None."""
    if value is None or value == "":
        return None
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ReviewError(f"expected_decision_id must be a decision id or empty, not {value!r}") from None


def _validate(
    db: Database, sighting_id: str, standing: dict | None, username: str, note: str, now: str
) -> None:
    if standing is None:
        raise ReviewError(f"sighting {sighting_id} has no decision to validate")
    if standing["username"] == username:
        raise ReviewError(f"{username} made the decision on {sighting_id}: another reviewer validates it")
    if standing["validated_by"]:
        by, at = standing["validated_by"], standing["validated_utc"]
        raise ReviewError(f"sighting {sighting_id} was validated by {by} at {at}")
    db.execute(
        "INSERT INTO decisions (sighting_id, action, species_id, scientific_name, note, username, "
        "decided_utc, supersedes, kind) VALUES (?,'validate',?,?,?,?,?,?,'validation')",
        (sighting_id, standing["species_id"], standing["scientific_name"], note, username, now,
         standing["id"]),
    )  # fmt: skip
    db.execute(
        "UPDATE sightings SET validated_by=?, validated_utc=? WHERE sighting_id=?",
        (username, now, sighting_id),
    )


def _new_species(
    db: Database, species_id: str | None, scientific_name: str | None, first: str, username: str, now: str
) -> tuple[str, str]:
    """A new provisional species for a ``confirm_new``: (its id, its name)."""
    name = " ".join((scientific_name or "").split()) or provisional_name(db)
    if len(name) > MAX_NAME_CHARS:
        raise ReviewError(f"a scientific_name has at most {MAX_NAME_CHARS} characters")
    species_id = (species_id or "").strip() or f"new-{uuid.uuid4().hex[:8]}"
    if len(species_id) > MAX_SPECIES_ID:
        raise ReviewError(f"species_id is over {MAX_SPECIES_ID} characters")
    if db.one("SELECT 1 FROM catalogue WHERE species_id=? AND removed=0", (species_id,)):
        raise ReviewError(f"species_id {species_id!r} already exists; use assign")
    taken = catalogue_store.species_named(db, name)
    if taken is not None:
        raise ReviewError(f"the catalogue has {name!r} already (species {taken!r}); use assign")
    catalogue_store.add_species(
        db, species_id, name, None, f"sighting:{first}", username, now, provisional=True
    )
    return species_id, name


def provisional_name(db: Database) -> str:
    """The next free "Unnamed sp. N (Sylvan)": a confirmed new species' name until a taxonomist names it."""
    number = 1 + int(
        db.one("SELECT count(*) FROM catalogue WHERE scientific_name LIKE 'Unnamed sp. % (Sylvan)'")[0]
    )
    while catalogue_store.species_named(db, f"Unnamed sp. {number} (Sylvan)", removed_too=True):
        number += 1
    return f"Unnamed sp. {number} (Sylvan)"


def _unknown_species(species_id: str | None, guesses: list[str | None]) -> str:
    if species_id and species_id in guesses:
        return (
            f"the detector's guess {species_id!r} is unknown to the station's catalogue: add it on the "
            "catalogue page (an admin) or assign another species"
        )
    return f"assign needs a catalogue species_id; {species_id!r} is unknown to the station's catalogue"


def _drop_if_unused(db: Database, species_id: str) -> None:
    """Take a species a review created out of the catalogue once no individual stands on it."""
    row = db.one("SELECT source, removed FROM catalogue WHERE species_id=?", (species_id,))
    if row is None or row[1] or not str(row[0]).startswith("sighting:"):
        return  # the shipped catalogue's and the admins' species stay
    standing = db.one(
        "SELECT 1 FROM sightings WHERE decided_species_id=? AND status IN (?, ?) LIMIT 1",
        (species_id, *DECIDED_STATUSES),
    )
    if standing is None:
        catalogue_store.remove_species(db, species_id)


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

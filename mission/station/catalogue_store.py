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

Admins manage the catalogue on the station (:mod:`mission.station.web_catalogue`): species added by hand,
names given or corrected (a reviewer's confirmed new species is ``provisional`` until then; each edit
records ``edited_by``/``edited_utc``), reference photos (JPEG, ``catalogue_photos``; the drones get none),
and a search by name for the reviewers' species picker.

A station starts from the shipped catalogue (:func:`seed_from_file`): names and the reference embeddings of
every model version, as revisions 1..N, once (only while the station's catalogue is empty and unseeded).

The functions take the database inside the caller's transaction; :class:`~mission.station.store.StationStore`
opens it and offers them as methods (it is the link's
:class:`~mission.link.catalogue_sync.CatalogueSource`).
"""

from __future__ import annotations

import logging
import re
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
MAX_NAME_CHARS = 200


class CatalogueInputError(StationError, ValueError):
    """A catalogue change got bad input (an empty name, an unknown species); the message says which."""


def catalogue_revision(db: Database) -> int:
    """The latest catalogue revision (0: no change yet)."""
    return int(db.one("SELECT coalesce(max(revision), 0) FROM catalogue")[0])


def _next_revision(db: Database) -> int:
    return catalogue_revision(db) + 1


def add_species(
    db: Database, species_id: str, scientific_name: str, vernacular_name: str | None, source: str,
    added_by: str | None, now: str, provisional: bool = False,
) -> int:  # fmt: skip
    """Add a species, rename it, or bring it back after a removal; its revision (unchanged if nothing did).

    ``provisional`` marks a name a taxonomist has still to give (a reviewer's confirmed new species).

    Raises:
        CatalogueInputError: an empty id or name.
    """
    if not species_id.strip() or not scientific_name.strip():
        raise CatalogueInputError("species_id and scientific_name must not be empty")
    row = db.one(
        "SELECT scientific_name, vernacular_name, removed, revision, provisional FROM catalogue "
        "WHERE species_id=?",
        (species_id,),
    )
    if row is not None and (row[0], row[1] or "", row[2], row[4]) == (
        scientific_name, vernacular_name or "", 0, int(provisional)
    ):  # fmt: skip
        return int(row[3])
    revision = _next_revision(db)
    db.execute(
        "INSERT INTO catalogue (species_id, scientific_name, vernacular_name, source, added_by, added_utc, "
        "revision, removed, provisional) VALUES (?,?,?,?,?,?,?,0,?) ON CONFLICT (species_id) DO UPDATE SET "
        "scientific_name=excluded.scientific_name, vernacular_name=excluded.vernacular_name, "
        "source=excluded.source, added_by=excluded.added_by, added_utc=excluded.added_utc, "
        "revision=excluded.revision, removed=0, provisional=excluded.provisional",
        (species_id, scientific_name, vernacular_name, source, added_by, now, revision, int(provisional)),
    )
    return revision


def species_named(db: Database, scientific_name: str, removed_too: bool = False) -> str | None:
    """The id of the species called ``scientific_name`` (any case), or None."""
    rows = db.all(
        "SELECT species_id, scientific_name FROM catalogue WHERE lower(scientific_name)=lower(?)"
        + ("" if removed_too else " AND removed=0"),
        (scientific_name,),
    )
    # lower() folds ASCII only in SQLite: compare the candidates again, case-folded, here.
    wanted = scientific_name.casefold()
    return next((r[0] for r in rows if r[1].casefold() == wanted), None)


def edit_species(
    db: Database, species_id: str, scientific_name: str, vernacular_name: str | None, edited_by: str, now: str
) -> int:
    """Name a species (a taxonomist's, so no longer provisional); its revision, new when a name changed.

    The individuals standing on the species take the new name (the decisions keep the one they gave).

    Raises:
        CatalogueInputError: an unknown species, an empty name, a name another species has.
    """
    scientific_name = " ".join(scientific_name.split())
    vernacular_name = " ".join((vernacular_name or "").split()) or None
    row = db.one(
        "SELECT scientific_name, vernacular_name, revision, provisional FROM catalogue "
        "WHERE species_id=? AND removed=0",
        (species_id,),
    )
    if row is None:
        raise CatalogueInputError(f"no catalogue species {species_id!r}")
    check_name(scientific_name, vernacular_name)
    other = species_named(db, scientific_name)
    if other is not None and other != species_id:
        raise CatalogueInputError(f"species {other!r} is called {scientific_name!r} already")
    renamed = (row[0], row[1] or None) != (scientific_name, vernacular_name)
    if not renamed and not row[3]:
        return int(row[2])
    # The drones keep names, not the provisional flag: only a new name is a change for them.
    revision = _next_revision(db) if renamed else int(row[2])
    db.execute(
        "UPDATE catalogue SET scientific_name=?, vernacular_name=?, provisional=0, edited_by=?, "
        "edited_utc=?, revision=? WHERE species_id=?",
        (scientific_name, vernacular_name, edited_by, now, revision, species_id),
    )
    db.execute(
        "UPDATE sightings SET scientific_name=? WHERE decided_species_id=? AND status IN "
        "('confirmed_new', 'assigned')",
        (scientific_name, species_id),
    )
    return revision


def check_name(scientific_name: str, vernacular_name: str | None) -> None:
    """Refuse an empty or over-long name (CatalogueInputError)."""
    if not scientific_name or len(scientific_name) > MAX_NAME_CHARS:
        raise CatalogueInputError(f"a scientific name has 1-{MAX_NAME_CHARS} characters")
    if vernacular_name and len(vernacular_name) > MAX_NAME_CHARS:
        raise CatalogueInputError(f"a vernacular name has at most {MAX_NAME_CHARS} characters")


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


SPECIES_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}$")
MAX_PHOTO_BYTES = 2 * 1024 * 1024
SPECIES_FIELDS = (
    "species_id, scientific_name, vernacular_name, source, added_by, added_utc, revision, provisional, "
    "edited_by, edited_utc"
)


def create_species(
    db: Database, species_id: str | None, scientific_name: str, vernacular_name: str | None, added_by: str,
    now: str,
) -> str:  # fmt: skip
    """Add a new species by hand (an admin's); its id (``species_id`` or one made from the name).

    Raises:
        CatalogueInputError: a bad or taken id, an empty, over-long or taken name.
    """
    scientific_name = " ".join(scientific_name.split())
    vernacular_name = " ".join((vernacular_name or "").split()) or None
    check_name(scientific_name, vernacular_name)
    if species_named(db, scientific_name) is not None:
        raise CatalogueInputError(f"the catalogue has {scientific_name!r} already")
    species_id = (species_id or "").strip()
    if not species_id:
        # Drones show and log the id: made readable from the name, unique with a counter.
        stem = "station:" + (re.sub(r"[^a-z0-9]+", "-", scientific_name.lower()).strip("-")[:60] or "species")
        species_id, number = stem, 1
        while db.one("SELECT 1 FROM catalogue WHERE species_id=?", (species_id,)):
            number += 1
            species_id = f"{stem}-{number}"
    elif not SPECIES_ID_RE.match(species_id):
        raise CatalogueInputError(f"species id {species_id[:40]!r} must be 1-128 letters, digits or _.:-")
    elif db.one("SELECT 1 FROM catalogue WHERE species_id=?", (species_id,)):
        raise CatalogueInputError(f"species id {species_id!r} is taken")
    add_species(db, species_id, scientific_name, vernacular_name, "station", added_by, now)
    return species_id


def species(db: Database, species_id: str) -> dict | None:
    """One catalogue species (removed ones too, with ``removed``) and its reference photos' descriptions."""
    rows = db.dicts(f"SELECT {SPECIES_FIELDS}, removed FROM catalogue WHERE species_id=?", (species_id,))
    if not rows:
        return None
    out = rows[0]
    out["provisional"], out["removed"] = bool(out["provisional"]), bool(out["removed"])
    out["photos"] = db.dicts(
        "SELECT id, licence, added_by, added_utc FROM catalogue_photos WHERE species_id=? ORDER BY id",
        (species_id,),
    )
    return out


def search_species(db: Database, query: str, limit: int) -> list[dict]:
    """Catalogue species whose scientific or vernacular name or id holds ``query`` (case-insensitive), the
    best matches first: a whole name, then a name's beginning, a word's beginning, anywhere; then by name.

    An empty query lists the catalogue by scientific name. The matching is done here rather than in SQL:
    Unicode case-folding is the same on both engines, and a station's catalogue is a few thousand species
    at most.
    """
    rows = db.dicts(f"SELECT {SPECIES_FIELDS} FROM catalogue WHERE removed=0")
    wanted = " ".join(query.split()).casefold()

    def rank(row: dict) -> int | None:
        best = None
        for value in (row["scientific_name"], row["vernacular_name"] or "", row["species_id"]):
            value = value.casefold()
            if wanted not in value:
                continue
            if value == wanted:
                score = 0
            elif value.startswith(wanted):
                score = 1
            elif any(word.startswith(wanted) for word in re.split(r"[\s:_.-]+", value)):
                score = 2
            else:
                score = 3
            best = score if best is None else min(best, score)
        return best

    ranked = [(rank(row), row) for row in rows]
    found = sorted(
        ((r, row) for r, row in ranked if r is not None),
        key=lambda item: (item[0], item[1]["scientific_name"].casefold(), item[1]["species_id"]),
    )
    out = [row for _, row in found[: max(int(limit), 0)]]
    for row in out:
        row["provisional"] = bool(row["provisional"])
    return out


def check_jpeg(data: bytes) -> None:
    """Refuse what is not a JPEG photo within :data:`MAX_PHOTO_BYTES` (CatalogueInputError)."""
    if not data:
        raise CatalogueInputError("no photo was sent")
    if len(data) > MAX_PHOTO_BYTES:
        raise CatalogueInputError(f"a reference photo has at most {MAX_PHOTO_BYTES // 1024} KiB")
    if data[:3] != b"\xff\xd8\xff":
        raise CatalogueInputError("a reference photo must be a JPEG file")
    import cv2  # OpenCV: only when a photo is uploaded

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise CatalogueInputError("the photo is not a readable JPEG")


def add_photo(
    db: Database, species_id: str, data: bytes, licence: str | None, added_by: str, now: str
) -> int:
    """Keep a reference photo (a checked JPEG) of a species; its id. The drones get no photos: no revision.

    Raises:
        CatalogueInputError: an unknown species, not a JPEG, too big, a licence over 200 characters.
    """
    if not db.one("SELECT 1 FROM catalogue WHERE species_id=? AND removed=0", (species_id,)):
        raise CatalogueInputError(f"no catalogue species {species_id!r}")
    check_jpeg(data)
    licence = " ".join((licence or "").split()) or None
    if licence and len(licence) > MAX_NAME_CHARS:
        raise CatalogueInputError(f"a licence has at most {MAX_NAME_CHARS} characters")
    db.execute(
        "INSERT INTO catalogue_photos (species_id, data, licence, added_by, added_utc) VALUES (?,?,?,?,?)",
        (species_id, data, licence, added_by, now),
    )
    return int(db.one("SELECT max(id) FROM catalogue_photos WHERE species_id=?", (species_id,))[0])


def photo(db: Database, photo_id: int) -> bytes | None:
    """A reference photo's bytes, or None."""
    row = db.one("SELECT data FROM catalogue_photos WHERE id=?", (int(photo_id),))
    return bytes(row[0]) if row else None

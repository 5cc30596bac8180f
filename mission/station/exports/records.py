"""The individuals an export publishes, read from the store in a fixed number of queries (not per row).

One record per individual neither rejected nor merged (an individual merged into another, the same animal
seen by another drone, is published through its survivor, with its photos). Names come from the catalogue:

- reviewed (``assigned``, ``confirmed_new``): the reviewer's species, named as the catalogue names it now
  (a provisional name until a taxonomist names it), else the name the decision recorded;
- not reviewed: the detector's catalogue match, named by the catalogue; no name for a possible new species or
  a species id the catalogue does not know (a catalogue id is never published as a name).

``taxon_rank`` and ``kingdom`` are filled only where the catalogue has them (columns ``taxon_rank``,
``kingdom``): a station's catalogue usually does not, and a guessed rank would be wrong data.

Text that came from outside the export (names, notes, drone and user names, model versions, species ids)
may hold a spreadsheet formula such as ``=HYPERLINK("http://x","y")``: :func:`neutralise` defuses it, and
every export applies it to those fields (and only those: numbers, dates and ids the export makes itself
cannot hold a formula, and a leading apostrophe on ``-7.9`` would corrupt a longitude).
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

REVIEWED = ("assigned", "confirmed_new")
FORMULA_TRIGGERS = ("=", "+", "-", "@", "\t", "\r")


def neutralise(text: str | None) -> str:
    """``text`` safe to open in a spreadsheet (OWASP CSV injection): a leading apostrophe before a first
    character that starts a formula (``= + - @``, tab, carriage return); None becomes ''."""
    value = "" if text is None else str(text)
    return "'" + value if value.startswith(FORMULA_TRIGGERS) else value


def utc_text(moment: datetime) -> str:
    """``YYYY-MM-DDThh:mm:ssZ`` (UTC, whole seconds): what Darwin Core and Camtrap DP both read."""
    return moment.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_utc(text: str) -> datetime:
    """An ISO 8601 time with a zone (as the store keeps them) as an aware datetime."""
    return datetime.fromisoformat(text).astimezone(UTC)


def radius_m(uncertainty_m: float) -> int:
    """Darwin Core's ``coordinateUncertaintyInMeters``: a maximum radius, so the 95 % radius rounded up to
    whole metres (at least 1)."""
    return max(1, math.ceil(uncertainty_m - 1e-9))


@dataclass(frozen=True)
class Photo:
    """One photo of an individual.

    Attributes:
        link_id, part_index: where it is stored (a sighting's or an update's id; the part).
        taken: when (UTC) the record that carried it was made.
        drone_id: the drone that took it.
        title: what it is (thumbnail, burst frame, an update's or a merged individual's photo).
    """

    link_id: str
    part_index: int
    taken: datetime
    drone_id: str
    title: str

    @property
    def archive_path(self) -> str:
        """Its path inside an export archive."""
        return f"media/{self.link_id}_{self.part_index}.jpg"

    @property
    def media_id(self) -> str:
        return f"{self.link_id}_{self.part_index}"


@dataclass
class Individual:
    """An individual as every export publishes it (text fields already neutralised where they come from
    outside; see the module docstring).

    Attributes:
        sighting_id: its UUID (``occurrenceID`` ``urn:uuid:<sighting_id>``, stable across exports).
        reviewed: a reviewer confirmed or assigned it (a human observation); else a machine one.
        scientific_name, taxon_id, taxon_rank, kingdom, vernacular_name: as the module docstring says
            ('' where unknown).
        provisional: the name is a provisional one for a species new to science.
        time, event_start, event_end: when the record was made and the track's first and last detection.
        lat_deg, lon_deg: WGS84 position (degrees); ``uncertainty_m`` its 95 % horizontal radius (m).
        identified_by, identified_utc: the reviewer and when (``YYYY-MM-DDThh:mm:ssZ``), or the detector's
            model version and ''.
        probability: the detector's species probability (0-1) for a machine identification, else None.
        note: the reviewer's note on the decision the individual stands on ('' without one).
        photos: its photos, then those of the individuals merged into it.
    """

    sighting_id: str
    drone_id: str
    flight_id: str | None
    status: str
    reviewed: bool
    novel: bool
    scientific_name: str
    taxon_id: str
    taxon_rank: str
    kingdom: str
    vernacular_name: str
    provisional: bool
    time: datetime
    event_start: datetime
    event_end: datetime
    lat_deg: float
    lon_deg: float
    uncertainty_m: float
    identified_by: str
    identified_utc: str
    validated_by: str
    probability: float | None
    note: str
    photos: list[Photo] = field(default_factory=list)

    @property
    def occurrence_id(self) -> str:
        return f"urn:uuid:{self.sighting_id}"


def _catalogue(db) -> dict[str, dict]:
    # SELECT *: a catalogue may carry taxon_rank / kingdom columns, or not.
    return {row["species_id"]: row for row in db.dicts("SELECT * FROM catalogue")}


def _notes(db) -> dict[str, str]:
    """The note of the decision each individual stands on (its ``decision_id``: every decision sets it, and
    the migration to schema 3 set it for older ones)."""
    rows = db.all("SELECT s.sighting_id, d.note FROM sightings s JOIN decisions d ON d.id = s.decision_id")
    return {sighting_id: note or "" for sighting_id, note in rows}


def _shift(moment: datetime, from_ns: int | None, to_ns: int | None) -> datetime:
    """``moment`` (at mission time ``from_ns``) moved to mission time ``to_ns`` on the same drone clock."""
    if from_ns is None or to_ns is None:
        return moment
    return moment + timedelta(microseconds=(int(to_ns) - int(from_ns)) / 1000)


def _photos(db, rows: dict[str, dict]) -> dict[str, list[Photo]]:
    """Every stored photo by the individual it is published with, ordered as the review page shows them
    (own parts, then updates by revision; then each merged member's, by id)."""
    updates = {}
    # As individuals.photos: only the updates of the drone that reported the individual count as its own.
    for update_id, sighting_id, revision, metadata in db.all(
        "SELECT u.update_id, u.sighting_id, u.revision, u.metadata FROM updates u "
        "JOIN sightings s ON s.sighting_id = u.sighting_id WHERE u.drone_id = s.drone_id"
    ):
        updates[update_id] = (sighting_id, revision, json.loads(metadata).get("t_ns"))
    keyed: dict[str, list[tuple]] = {}
    for link_id, part_index in db.all("SELECT sighting_id, part_index FROM images"):
        if link_id in rows:
            own, revision, taken_ns = link_id, 0, rows[link_id]["t_ns"]
        elif link_id in updates:
            own, revision, taken_ns = updates[link_id]
        else:
            continue  # an update of an individual not stored (yet), or of another drone's
        member = rows.get(own)
        if member is None:
            continue
        survivor = member["merged_into"] or own
        if survivor not in rows or rows[survivor]["status"] in ("rejected", "merged"):
            continue
        taken = _shift(parse_utc(member["time_utc"]), member["t_ns"], taken_ns)
        if own != survivor:
            title = f"photo of merged individual {own}"
        elif revision:
            title = f"update {revision} photo"
        else:
            title = "thumbnail" if part_index == 1 else f"burst frame {part_index - 1}"
        key = (own != survivor, own, revision, link_id, part_index)
        keyed.setdefault(survivor, []).append(
            (key, Photo(link_id, part_index, taken, neutralise(member["drone_id"]), title))
        )
    return {sid: [p for _, p in sorted(items, key=lambda kp: kp[0])] for sid, items in keyed.items()}


def _provisional(entry: dict, row: dict) -> bool:
    """A name still to be given by a taxonomist: flagged so in the catalogue, or the name a reviewer gave
    when confirming this individual as new, never edited since."""
    if entry.get("provisional"):
        return True
    made_here = entry.get("source") == f"sighting:{row['sighting_id']}"
    return row["status"] == "confirmed_new" and made_here and not entry.get("edited_by")


def _probability(scores: dict) -> float | None:
    """The detector's probability for its species match (the detector's own score is about being a
    specimen, not about the species, so it is not one)."""
    value = scores.get("species_probability")
    return min(1.0, max(0.0, float(value))) if value is not None else None


def collect(store) -> list[Individual]:
    """The individuals to publish, in time order (then id), each with its photos.

    Six queries whatever the number of individuals; the photos' bytes are written by :func:`archive_photos`.
    """
    with store.lock:
        db = store.conn
        rows = {
            r["sighting_id"]: r
            for r in db.dicts(
                "SELECT sighting_id, drone_id, flight_id, status, merged_into, t_ns, time_utc, "
                "first_seen_t_ns, last_seen_t_ns, lat_deg, lon_deg, uncertainty_m, species_id, novel, "
                "scores, model_version, scientific_name, decided_species_id, reviewed_by, reviewed_utc, "
                "validated_by FROM sightings"
            )
        }
        catalogue = _catalogue(db)
        notes = _notes(db)
        photos = _photos(db, rows)
    members: dict[str, list[dict]] = {}
    for row in rows.values():
        if row["merged_into"]:
            members.setdefault(row["merged_into"], []).append(row)
    out = [
        _individual(row, catalogue, notes, photos.get(sighting_id, []), members.get(sighting_id, []))
        for sighting_id, row in rows.items()
        if row["status"] not in ("rejected", "merged")
    ]
    out.sort(key=lambda ind: (ind.time, ind.sighting_id))
    return out


def _individual(
    row: dict, catalogue: dict, notes: dict, photos: list[Photo], members: list[dict]
) -> Individual:
    reviewed = row["status"] in REVIEWED
    taxon = (row["decided_species_id"] if reviewed else (None if row["novel"] else row["species_id"])) or ""
    entry = catalogue.get(taxon) or {}
    name = entry.get("scientific_name") or (row["scientific_name"] if reviewed else "") or ""
    time = parse_utc(row["time_utc"])
    start = _shift(time, row["t_ns"], row["first_seen_t_ns"])
    end = _shift(time, row["t_ns"], row["last_seen_t_ns"])
    for member in members:
        member_time = parse_utc(member["time_utc"])
        start = min(start, _shift(member_time, member["t_ns"], member["first_seen_t_ns"]))
        end = max(end, _shift(member_time, member["t_ns"], member["last_seen_t_ns"]))
    scores = json.loads(row["scores"]) if row["scores"] else {}
    return Individual(
        sighting_id=row["sighting_id"],
        drone_id=neutralise(row["drone_id"]),
        flight_id=row["flight_id"],
        status=row["status"],
        reviewed=reviewed,
        novel=bool(row["novel"]) and not reviewed,
        scientific_name=neutralise(name),
        taxon_id=neutralise(taxon if entry or reviewed else ""),
        taxon_rank=neutralise(entry.get("taxon_rank")),
        kingdom=neutralise(entry.get("kingdom")),
        vernacular_name=neutralise(entry.get("vernacular_name")),
        provisional=bool(name) and _provisional(entry, row),
        time=time,
        event_start=min(start, time),
        event_end=max(end, time),
        lat_deg=float(row["lat_deg"]),
        lon_deg=float(row["lon_deg"]),
        uncertainty_m=float(row["uncertainty_m"]),
        identified_by=neutralise(row["reviewed_by"] if reviewed else row["model_version"]),
        identified_utc=utc_text(parse_utc(row["reviewed_utc"])) if reviewed and row["reviewed_utc"] else "",
        validated_by=neutralise(row["validated_by"]),
        probability=None if reviewed or not name else _probability(scores),
        note=neutralise(notes.get(row["sighting_id"], "")),
        photos=photos,
    )


def archive_photos(archive, store, inds: list[Individual]):
    """Write the photos of ``inds`` still stored into the zip ``archive`` (one pass over the images table);
    yield ``(photo, its individual)`` for each one written.

    A photo deleted since :func:`collect` (or never whole) is skipped: callers list only what they wrote.
    """
    wanted = {(p.link_id, p.part_index): (p, ind) for ind in inds for p in ind.photos}
    if not wanted:
        return
    with store.lock:
        cursor = store.conn.execute("SELECT sighting_id, part_index, data FROM images")
        for link_id, part_index, data in cursor:
            found = wanted.get((link_id, part_index))
            if found is not None and data:
                # JPEG is compressed already: deflating it again costs time and saves nothing.
                archive.writestr(found[0].archive_path, bytes(data), compress_type=zipfile.ZIP_STORED)
                yield found

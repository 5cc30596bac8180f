"""The review grid's queries: one page of individuals filtered, sorted and paged in SQL, and its count.

A page is two statements whatever its size (the rows, with the catalogue names of the detector's guess and
of the reviewer's decision joined in, and the count of all that match) plus one batch of photo queries
(:func:`mission.station.individuals.photos_of`). Filtering and sorting run on the ``sightings`` columns and
their indexes (``sql.py``); the species probability is read from the scores JSON with the engine's JSON
functions. Merged individuals never appear: they are shown on their survivor's page.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass

from mission.station import individuals
from mission.station.sql import Database

# A sighting's probability for its species guess: the catalogue check's softmax probability where the drone
# sent one (detection.runtime.reporting), else the detector's score (older records, tests).
PROBABILITY_SQL = {
    "sqlite": "COALESCE(json_extract(s.scores, '$.species_probability'), "
    "json_extract(s.scores, '$.detector'))",
    "postgresql": "COALESCE((s.scores::json->>'species_probability')::float8, "
    "(s.scores::json->>'detector')::float8)",
}
# The species an individual stands as: the reviewer's, else the detector's guess.
SPECIES_SQL = "COALESCE(s.decided_species_id, s.species_id)"
SORTS = {
    "novel": "s.novel DESC, s.time_utc, s.sighting_id",
    "time": "s.time_utc, s.sighting_id",
    "newest": "s.time_utc DESC, s.sighting_id",
    "confidence": "probability DESC, s.time_utc, s.sighting_id",
    "uncertainty": "probability, s.time_utc, s.sighting_id",
    "species": "s.novel DESC, COALESCE(d.scientific_name, g.scientific_name), s.time_utc, s.sighting_id",
}
# The grid's columns: the sightings row without its record and embedding (neither is shown on a card).
_COLUMNS = (
    "s.sighting_id, s.drone_id, s.flight_id, s.t_ns, s.time_utc, s.lat_deg, s.lon_deg, s.alt_m, "
    "s.uncertainty_m, s.species_id, s.novel, s.scores, s.model_version, s.part_count, s.received_utc, "
    "s.clock_skew_s, s.clock_suspect, s.status, s.scientific_name, s.decided_species_id, s.reviewed_by, "
    "s.reviewed_utc, s.revision, s.observations, s.decision_id, s.validated_by, "
    "g.scientific_name AS guess_name, g.vernacular_name AS guess_vernacular, "
    "d.vernacular_name AS decided_vernacular"
)


@dataclass(frozen=True)
class GridQuery:
    """What the reviewer asked the grid for; None (or "") means "any".

    Attributes:
        status: one status, or None for every individual (merged ones are never listed).
        species_id: the species an individual stands as (the reviewer's, else the detector's guess).
        novel: True for possible new species only, False for matches only.
        min_probability: lowest species probability (0..1).
        flight_id, drone_id: one flight, one drone.
        date_from, date_to: first and last UTC day (inclusive).
        sighting_id: one individual (its own card).
        sort: a key of :data:`SORTS`.
        limit, offset: the page.
    """

    status: str | None = "pending"
    species_id: str | None = None
    novel: bool | None = None
    min_probability: float | None = None
    flight_id: str | None = None
    drone_id: str | None = None
    date_from: dt.date | None = None
    date_to: dt.date | None = None
    sighting_id: str | None = None
    sort: str = "novel"
    limit: int = 50
    offset: int = 0


def _where(query: GridQuery, probability: str) -> tuple[str, list]:
    # A merged individual has status 'merged' (and merged_into set): a status lets the index answer alone.
    if query.status is None:
        clauses, args = ["s.status<>'merged'"], []
    else:
        clauses, args = ["s.status=?"], [query.status]
    if query.species_id:
        clauses.append(f"{SPECIES_SQL}=?")
        args.append(query.species_id)
    if query.novel is not None:
        clauses.append("s.novel=?")
        args.append(int(query.novel))
    if query.min_probability is not None:
        clauses.append(f"{probability}>=?")
        args.append(float(query.min_probability))
    for column in ("flight_id", "drone_id", "sighting_id"):
        if getattr(query, column):
            clauses.append(f"s.{column}=?")
            args.append(getattr(query, column))
    # time_utc is ISO 8601 UTC, so a day's bounds compare as strings (and use the index).
    if query.date_from is not None:
        clauses.append("s.time_utc>=?")
        args.append(query.date_from.isoformat())
    if query.date_to is not None:
        clauses.append("s.time_utc<?")
        args.append((query.date_to + dt.timedelta(days=1)).isoformat())
    return " AND ".join(clauses), args


def grid_page(db: Database, query: GridQuery) -> tuple[list[dict], int]:
    """One page of individuals and how many match in all.

    Returns:
        ``(cards, total)``: each card the ``sightings`` columns but ``metadata`` and ``embedding``
        (``scores`` a dict, ``novel`` and ``clock_suspect`` bools), plus ``probability`` (float or None),
        ``guess_name`` / ``guess_vernacular`` (the catalogue names of the detector's ``species_id``),
        ``decided_vernacular``, ``members`` (how many individuals were merged into it) and ``photos`` (as
        :func:`~mission.station.individuals.photos`).
    """
    if query.sort not in SORTS:
        raise ValueError(f"sort must be one of {', '.join(SORTS)}")
    probability = PROBABILITY_SQL[db.dialect]
    where, args = _where(query, probability)
    # A removed species keeps its name on the individuals that stand as it.
    rows = db.dicts(
        f"SELECT {_COLUMNS}, {probability} AS probability FROM sightings s "
        "LEFT JOIN catalogue g ON g.species_id = s.species_id "
        f"LEFT JOIN catalogue d ON d.species_id = s.decided_species_id WHERE {where} "
        f"ORDER BY {SORTS[query.sort]} LIMIT ? OFFSET ?",
        (*args, int(query.limit), int(query.offset)),
    )
    total = db.one(f"SELECT count(*) FROM sightings s WHERE {where}", args)[0]
    ids = [row["sighting_id"] for row in rows]
    photos = individuals.photos_of(db, ids)
    merged = member_counts(db, ids)
    for row in rows:
        row["scores"] = json.loads(row["scores"])
        row["novel"], row["clock_suspect"] = bool(row["novel"]), bool(row["clock_suspect"])
        row["probability"] = None if row["probability"] is None else float(row["probability"])
        row["photos"] = photos[row["sighting_id"]]
        row["members"] = merged.get(row["sighting_id"], 0)
    return rows, int(total)


def member_counts(db: Database, sighting_ids: list[str]) -> dict[str, int]:
    """How many individuals were merged into each of ``sighting_ids`` (those with none left out)."""
    out: dict[str, int] = {}
    for batch in individuals.batches(sighting_ids):
        marks = ",".join("?" * len(batch))
        rows = db.all(
            f"SELECT merged_into, count(*) FROM sightings WHERE merged_into IN ({marks}) "
            "GROUP BY merged_into",
            batch,
        )
        out.update({r[0]: int(r[1]) for r in rows})
    return out


def species_guesses(db: Database, sighting_ids: list[str]) -> dict[str, str | None]:
    """The detector's species guess of each individual (those not stored left out)."""
    out: dict[str, str | None] = {}
    for batch in individuals.batches(list(dict.fromkeys(sighting_ids))):
        marks = ",".join("?" * len(batch))
        rows = db.all(f"SELECT sighting_id, species_id FROM sightings WHERE sighting_id IN ({marks})", batch)
        out.update({r[0]: r[1] for r in rows})
    return out


def facets(db: Database) -> dict[str, list]:
    """What the grid's filters offer: ``drones`` (ids, sorted) and ``flights`` (``(flight_id, drone_id,
    started_utc)``, latest first; a flight whose record has not arrived has only its id). The ids come from
    the sightings' indexes; a flight's record, with its track, is not read."""
    drones = [r[0] for r in db.all("SELECT DISTINCT drone_id FROM sightings ORDER BY drone_id")]
    flown = [r[0] for r in db.all("SELECT DISTINCT flight_id FROM sightings WHERE flight_id IS NOT NULL")]
    known = {r[0]: tuple(r) for r in db.all("SELECT flight_id, drone_id, started_utc FROM flights")}
    flights = sorted(
        (known.get(f, (f, None, None)) for f in flown), key=lambda f: (f[2] or "", f[0]), reverse=True
    )
    return {"drones": drones, "flights": flights}

"""Survey flights at the station: the latest revision of each drone's :class:`FlightRecord`.

A flight's record arrives at take-off and again as the flight goes; the highest revision of a ``flight_id``
wins whatever order they arrive in. A record naming a flight of another drone is refused. Individuals name
their flight by ``flight_id`` (the ``sightings`` column), which may be NULL for records of older drones.
"""

from __future__ import annotations

import json

from detection.runtime.sighting import FlightRecord
from mission.station.sql import Database

COLUMNS = "flight_id, drone_id, revision, started_utc, ended_utc, metadata"


def store_flight(db: Database, record: FlightRecord, data: bytes, now: str) -> str | None:
    """Keep ``record`` if it is the flight's newest revision, inside the ingest transaction; the reason when
    it is refused (None when kept or older than the one kept)."""
    row = db.one("SELECT drone_id FROM flights WHERE flight_id=?", (record.flight_id,))
    if row is not None and row[0] != record.drone_id:
        return f"flight record from drone {record.drone_id!r} names a flight of drone {row[0]!r}"
    db.execute(
        "INSERT INTO flights (flight_id, record_id, drone_id, revision, metadata, started_utc, ended_utc, "
        "received_utc) VALUES (?,?,?,?,?,?,?,?) ON CONFLICT (flight_id) DO UPDATE SET "
        "record_id=excluded.record_id, revision=excluded.revision, metadata=excluded.metadata, "
        "started_utc=excluded.started_utc, ended_utc=excluded.ended_utc, received_utc=excluded.received_utc "
        "WHERE excluded.revision > flights.revision",
        (
            record.flight_id, record.record_id, record.drone_id, record.revision, data.decode(),
            record.started_utc, record.ended_utc, now,
        ),
    )  # fmt: skip
    return None


def flight_dict(row: dict) -> dict:
    """A ``flights`` row as the review pages use it: its columns, ``area_latlon_deg`` and
    ``track_latlon_deg`` (lists of ``[lat, lon]``, degrees)."""
    meta = json.loads(row.pop("metadata"))
    return {**row, "area_latlon_deg": meta["area_latlon_deg"], "track_latlon_deg": meta["track_latlon_deg"]}


def list_flights(db: Database) -> list[dict]:
    """Every flight, latest take-off first, as :func:`flight_dict`."""
    return [flight_dict(r) for r in db.dicts(f"SELECT {COLUMNS} FROM flights ORDER BY started_utc DESC")]


def get_flight(db: Database, flight_id: str) -> dict | None:
    """One flight as :func:`flight_dict`, or None."""
    rows = db.dicts(f"SELECT {COLUMNS} FROM flights WHERE flight_id=?", (flight_id,))
    return flight_dict(rows[0]) if rows else None

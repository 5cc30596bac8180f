"""A station store filled with many individuals at once, for the review grid's speed (test and bench).

The rows go straight into the tables in one transaction (ingesting 10,000 sightings through the link
would take minutes and measure the ingest, not the pages): individuals of 5 drones over 20 flights (each
with its survey area and a 400-point track) and 30 days, 40 catalogue species and one in seven possible
new species, a tenth merged into another, a fifth refined by an update with a better photo, a third
already decided.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import uuid

import numpy as np

from mission.station.store import StationStore
from tests.mission.link.fixtures import small_jpeg

SPECIES = 40
DRONES = 5
FLIGHTS = 20
START = dt.datetime(2026, 6, 1, 6, 0, tzinfo=dt.UTC)


def species_id(index: int) -> str:
    return f"sp-{index:03d}"


def fill_many(store: StationStore, count: int, seed: int = 0) -> None:
    """Add ``count`` individuals (and their species) to an empty ``store``."""
    rng = np.random.default_rng(seed)
    for index in range(SPECIES):
        store.add_species(species_id(index), f"Genus{index:03d} species{index:03d}", f"common name {index}")
    photo = small_jpeg(rng, 64)
    digest = hashlib.sha256(photo).hexdigest()
    now = dt.datetime.now(dt.UTC).isoformat()
    ids = [str(uuid.UUID(bytes=rng.bytes(16), version=4)) for _ in range(count)]
    sightings, images, updates = [], [], []
    for i, sighting_id in enumerate(ids):
        drone = f"drone-{i % DRONES + 1}"
        when = START + dt.timedelta(seconds=float(rng.uniform(0, 30 * 86400)))
        novel = rng.random() < 1 / 7
        guess = species_id(int(rng.integers(SPECIES)))
        status, decided, name, decision_id, merged_into = "pending", None, None, None, None
        roll = rng.random()
        if roll < 0.1 and i > 0:
            status, merged_into = "merged", ids[int(rng.integers(i))]
        elif roll < 0.4:
            status, decided, name, decision_id = "assigned", guess, f"Genus{guess[3:]} species{guess[3:]}", i
        scores = {
            "detector": round(float(rng.uniform(0.4, 1.0)), 4),
            "species_probability": round(float(rng.beta(5, 1.5)), 4),
            "frames": float(rng.integers(3, 200)),
        }
        embedding = [round(float(x), 3) for x in rng.normal(0, 0.1, 64)]
        metadata = json.dumps(
            {"sighting_id": sighting_id, "drone_id": drone, "scores": scores, "embedding": embedding}
        )
        sightings.append((
            sighting_id, drone, metadata, i * 10**9, when.isoformat().replace("+00:00", "Z"),
            46.5 + float(rng.normal(0, 2e-3)), 7.9 + float(rng.normal(0, 2e-3)), 1200.0,
            float(rng.uniform(1, 10)), guess, int(novel), json.dumps(scores), "bench-0", 2, now, 0.0, status,
            decided, name, "ana" if decided else None, now if decided else None, merged_into,
            f"flight-{i % FLIGHTS:02d}", decision_id, int(rng.integers(1, 40)),
            np.asarray(embedding, np.float32).tobytes(),
        ))  # fmt: skip
        images.append((sighting_id, 1, photo, digest, now))
        if rng.random() < 0.2:
            update_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
            updates.append((update_id, sighting_id, drone, 1, "{}", now))
            images.append((update_id, 1, photo, digest, now))
    flights = []
    for f in range(FLIGHTS):
        # A 400 m x 300 m survey area flown in lawnmower lines, 400 track points (what a drone keeps).
        lat0, lon0 = 46.5 + 0.004 * (f % 5), 7.9 + 0.005 * (f // 5)
        area = [[lat0, lon0], [lat0, lon0 + 0.005], [lat0 + 0.0027, lon0 + 0.005], [lat0 + 0.0027, lon0]]
        track = [[lat0 + 0.0027 * (i // 20) / 20, lon0 + 0.005 * (i % 20) / 20] for i in range(400)]
        started = (START + dt.timedelta(days=1.5 * f)).isoformat().replace("+00:00", "Z")
        meta = json.dumps({"area_latlon_deg": area, "track_latlon_deg": track})
        flights.append(
            (f"flight-{f:02d}", str(uuid.uuid4()), f"drone-{f % DRONES + 1}", 3, meta, started, None, now)
        )
    with store.transaction() as db:
        cursor = db.conn.cursor()
        cursor.executemany(
            db.sql(
                "INSERT INTO flights (flight_id, record_id, drone_id, revision, metadata, started_utc, "
                "ended_utc, received_utc) VALUES (?,?,?,?,?,?,?,?)"
            ),
            flights,
        )
        cursor.executemany(
            db.sql(
                "INSERT INTO sightings (sighting_id, drone_id, metadata, t_ns, time_utc, lat_deg, lon_deg, "
                "alt_m, uncertainty_m, species_id, novel, scores, model_version, part_count, received_utc, "
                "clock_skew_s, status, decided_species_id, scientific_name, reviewed_by, reviewed_utc, "
                "merged_into, flight_id, decision_id, observations, embedding) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
            ),
            sightings,
        )
        cursor.executemany(
            db.sql(
                "INSERT INTO images (sighting_id, part_index, data, sha256, received_utc) VALUES (?,?,?,?,?)"
            ),
            images,
        )
        cursor.executemany(
            db.sql(
                "INSERT INTO updates (update_id, sighting_id, drone_id, revision, metadata, received_utc) "
                "VALUES (?,?,?,?,?,?)"
            ),
            updates,
        )
    if store.dialect == "postgresql":
        store.conn.execute("ANALYZE")

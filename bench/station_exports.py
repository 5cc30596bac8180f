"""Export speed (issue 17): the Darwin Core Archive, the Camtrap DP package and the CSV of a station holding
many individuals, and the SQL statements each export runs (a fixed number, not one or more per individual).

A SQLite station is filled with ``--individuals`` sightings of one drone (a thumbnail and two burst frames of
64x48 px each, a quarter on a flight record), half of them assigned by a reviewer, a tenth rejected; each
export is then built ``--repeats`` times and the median wall time printed, with its statement count for the
full store and for a tenth of it.

    .venv/bin/python bench/station_exports.py [--individuals 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from pathlib import Path

import cv2
import numpy as np

from detection.runtime.sighting import FlightRecord, Sighting
from mission.link.packet import DataChunk
from mission.station.exports import ExportSettings, build_camtrap_dp, build_csv, build_dwca
from mission.station.store import StationStore

BUILDERS = {"dwca": build_dwca, "camtrap-dp": build_camtrap_dp, "csv": build_csv}
SETTINGS = ExportSettings(public_url="https://station.example.org/", contact_email="ana@example.org")


def _jpeg(rng: np.random.Generator) -> bytes:
    ok, data = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    assert ok
    return data.tobytes()


def fill(store: StationStore, count: int, seed: int = 0) -> None:
    """``count`` individuals of one drone, their photos, decisions and a flight record."""
    rng = np.random.default_rng(seed)
    for i in range(4):
        store.add_species(f"sp-{i}", f'Species number{i}, "quoted"')
    sightings = []
    for i in range(count):
        sightings.append(
            Sighting.create(
                t_ns=i * 1_000_000_000, lat_deg=46.5 + float(rng.normal(0, 1e-3)),
                lon_deg=7.9 + float(rng.normal(0, 1e-3)), alt_m=1200.0,
                uncertainty_m=float(rng.uniform(1, 5)),
                novel=i % 7 == 0, species_id=None if i % 7 == 0 else f"sp-{i % 4}",
                scores={"detector": 0.9, "species_probability": 0.8}, model_version="bench-0",
                drone_id="drone-1", thumbnail_jpeg=_jpeg(rng), burst_jpeg=[_jpeg(rng), _jpeg(rng)],
            )
        )  # fmt: skip
    for start in range(0, count, 200):
        batch = sightings[start : start + 200]
        store.add_chunks(
            [DataChunk(s.sighting_id, j, len(p), 0, p) for s in batch for j, p in enumerate(s.parts())]
        )
    flight = FlightRecord(
        record_id=str(uuid.uuid4()),
        flight_id=str(uuid.uuid4()),
        drone_id="drone-1",
        revision=0,
        started_utc="2026-01-01T00:00:00Z",
        area_latlon_deg=[[46.49, 7.89], [46.49, 7.91], [46.51, 7.91], [46.51, 7.89]],
    )
    store.add_chunks([DataChunk(flight.link_id, 0, len(flight.parts()[0]), 0, flight.parts()[0])])
    with store.transaction() as db:  # a quarter of the individuals name the flight, as a drone's records do
        for s in sightings[: count // 4]:
            db.execute(
                "UPDATE sightings SET flight_id=? WHERE sighting_id=?", (flight.flight_id, s.sighting_id)
            )
    for i, s in enumerate(sightings):
        if i % 10 == 1:
            store.decide(s.sighting_id, "reject", "ana", "not an organism")
        elif i % 2 == 0 and i % 7:
            store.decide(s.sighting_id, "assign", "ana", "=looks right", species_id=f"sp-{i % 4}")


def statements(store: StationStore, build) -> int:
    """How many SQL statements one export runs."""
    count = 0
    execute = store.db.execute

    def counting(statement, params=()):
        nonlocal count
        count += 1
        return execute(statement, params)

    store.db.execute = counting
    try:
        build(store, SETTINGS)
    finally:
        del store.db.execute
    return count


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--individuals", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        small, full = StationStore(Path(tmp) / "small.db"), StationStore(Path(tmp) / "full.db")
        started = time.perf_counter()
        fill(small, max(1, args.individuals // 10))
        fill(full, args.individuals)
        print(f"filled {args.individuals} individuals in {time.perf_counter() - started:.1f} s")
        for name, build in BUILDERS.items():
            times = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                size = len(build(full, SETTINGS))
                times.append(time.perf_counter() - started)
            print(
                f"{name:>10}: {statistics.median(times) * 1000:7.0f} ms median of {args.repeats} "
                f"({size / 1e6:.1f} MB); SQL statements {statements(full, build)} for {args.individuals} "
                f"individuals, {statements(small, build)} for {max(1, args.individuals // 10)}"
            )
        small.close()
        full.close()


if __name__ == "__main__":
    main()

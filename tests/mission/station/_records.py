"""Records for the station's individual tests: sightings and updates at given ENU offsets, sent as chunks."""

from __future__ import annotations

import numpy as np

from detection.runtime.sighting import Sighting, SightingUpdate
from mapping.frames import LocalTangentPlane
from mission.link.packet import DataChunk
from mission.station.store import StationStore
from tests.mission.link.fixtures import small_jpeg

ORIGIN = (46.5, 7.9, 1200.0)
PLANE = LocalTangentPlane(*ORIGIN)
MODEL = "test-0"


def at(east_m: float, north_m: float) -> tuple[float, float]:
    """(lat_deg, lon_deg) of a point east_m, north_m (m) from the test origin."""
    lat, lon, _ = PLANE.to_wgs84(np.array([east_m, north_m, 0.0]))
    return lat, lon


def unit(*values: float) -> list[float]:
    """A unit embedding (16-D, the given leading values, zeros after)."""
    vector = np.zeros(16)
    vector[: len(values)] = values
    return (vector / np.linalg.norm(vector)).tolist()


def sighting(
    rng: np.random.Generator, drone_id: str = "drone-1", east_m: float = 0.0, north_m: float = 0.0,
    radius_m: float = 3.0, species_id: str | None = "sp-1", embedding: list[float] | None = None,
    covariance_en_m2: list[float] | None = None, burst: int = 1, model_version: str = MODEL,
) -> Sighting:  # fmt: skip
    """A sighting of ``species_id`` (None: novel) at an ENU offset, with a 95 % radius ``radius_m``."""
    lat, lon = at(east_m, north_m)
    return Sighting.create(
        t_ns=1_000_000_000, lat_deg=lat, lon_deg=lon, alt_m=ORIGIN[2], uncertainty_m=radius_m,
        novel=species_id is None, species_id=species_id, scores={"detector": 0.9},
        model_version=model_version, drone_id=drone_id, thumbnail_jpeg=small_jpeg(rng),
        burst_jpeg=[small_jpeg(rng, 32) for _ in range(burst)],
        first_seen_t_ns=1_000_000_000, last_seen_t_ns=1_000_000_000,
        embedding=embedding if embedding is not None else [], covariance_en_m2=covariance_en_m2,
    )  # fmt: skip


def update(
    of: Sighting, revision: int, east_m: float = 0.0, north_m: float = 0.0, radius_m: float = 2.0,
    species_id: str | None = "sp-1", photo: bytes | None = None, drone_id: str | None = None,
    embedding: list[float] | None = None,
) -> SightingUpdate:  # fmt: skip
    """Revision ``revision`` of the individual ``of``: a new position, label and optionally a photo."""
    lat, lon = at(east_m, north_m)
    return SightingUpdate.create(
        sighting_id=of.sighting_id, drone_id=drone_id or of.metadata.drone_id, revision=revision,
        t_ns=(1 + revision) * 1_000_000_000, last_seen_t_ns=(1 + revision) * 1_000_000_000,
        observations=1 + revision, lat_deg=lat, lon_deg=lon, alt_m=ORIGIN[2], uncertainty_m=radius_m,
        species_id=species_id, novel=species_id is None, scores={"detector": 0.5 + revision / 100},
        embedding=embedding or [], photo_jpeg=photo,
    )  # fmt: skip


def chunks(record, parts: list[int] | None = None) -> list[DataChunk]:
    """The record's parts (all, or those indexed) as whole-part chunks under its link id."""
    payloads = record.parts()
    wanted = range(len(payloads)) if parts is None else parts
    return [DataChunk(record.link_id, i, len(payloads[i]), 0, payloads[i]) for i in wanted]


def send(store: StationStore, *records, parts: list[int] | None = None) -> list[int]:
    """Ingest the records (each whole); the status of every chunk."""
    results = store.add_chunks([c for record in records for c in chunks(record, parts)])
    assert all(r.done for r in results)
    return [r.status for r in results]


def enu(row: dict) -> np.ndarray:
    """A stored row's (east, north) position (m) from the test origin."""
    return PLANE.to_enu(row["lat_deg"], row["lon_deg"], ORIGIN[2])[:2]

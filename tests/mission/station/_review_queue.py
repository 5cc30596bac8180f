"""A review queue with a known truth: 50 sightings of 10 animals from 5 drones, and the decisions it needs.

Every animal is reported once by each drone; the station merges the five reports into one individual, so
the grid shows 10. Six are guessed right by the detector, one is guessed as the wrong catalogue species,
one is no animal at all (to reject) and two are species the catalogue lacks (to confirm as new).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detection.runtime.sighting import Sighting
from mapping.messages import NavState
from mission.link.packet import DataChunk
from mission.onboard.flight_track import FlightTrack
from mission.station.store import StationStore
from tests.mission.link.fixtures import small_jpeg
from tests.mission.station._records import MODEL, ORIGIN, PLANE, at, chunks, unit

CATALOGUE = (
    ("sp-squirrel", "Sciurus vulgaris", "red squirrel"), ("sp-fox", "Vulpes vulpes", "red fox"),
    ("sp-wolf", "Canis lupus", "grey wolf"), ("sp-deer", "Capreolus capreolus", "roe deer"),
    ("sp-marmot", "Marmota marmota", "Alpine marmot"), ("sp-chamois", "Rupicapra rupicapra", "chamois"),
    ("sp-gentian", "Gentiana lutea", "great yellow gentian"), ("sp-ibex", "Capra ibex", "Alpine ibex"),
)  # fmt: skip
DRONES = 5
AREA_ENU_M = np.array([[-20.0, -20.0], [180.0, -20.0], [180.0, 60.0], [-20.0, 60.0]])
BOX = [0.3, 0.25, 0.7, 0.8]  # where the detector saw the animal in every photo


@dataclass(frozen=True)
class Truth:
    """What a reviewer should decide for an animal: ``action`` and the species (``species_id`` for assign,
    ``scientific_name`` for a new species); ``guess`` is what the drones said."""

    action: str
    guess: str
    novel: bool = False
    species_id: str | None = None
    scientific_name: str | None = None


ANIMALS = (
    Truth("assign", "sp-squirrel", species_id="sp-squirrel"),
    Truth("assign", "sp-deer", species_id="sp-deer"),
    Truth("assign", "sp-marmot", species_id="sp-marmot"),
    Truth("assign", "sp-squirrel", species_id="sp-squirrel"),
    Truth("assign", "sp-chamois", species_id="sp-chamois"),
    Truth("assign", "sp-ibex", species_id="sp-ibex"),
    Truth("assign", "sp-fox", species_id="sp-wolf"),  # the detector took a wolf for a fox
    Truth("reject", "sp-gentian"),  # a yellow rock
    Truth("confirm_new", "sp-gentian", novel=True, scientific_name="Saxifraga sp. nov. A"),
    Truth("confirm_new", "sp-marmot", novel=True, scientific_name="Carabus sp. nov. B"),
)  # fmt: skip


def fill_queue(store: StationStore, seed: int = 17) -> dict[str, Truth]:
    """Ingest the 50 sightings into ``store`` (its catalogue seeded with :data:`CATALOGUE`), and each
    drone's flight: the survey area and a lawnmower track over it.

    Returns:
        The truth by individual (the id of each animal's surviving record).
    """
    rng = np.random.default_rng(seed)
    for species_id, name, vernacular in CATALOGUE:
        store.add_species(species_id, name, vernacular)
    truth: dict[str, Truth] = {}
    for drone in range(DRONES):
        track = FlightTrack(PLANE, AREA_ENU_M, f"drone-{drone + 1}")
        for north_m in range(-20, 61, 20):
            for east_m in range(-20, 181, 10) if north_m % 40 == 0 else range(180, -21, -10):
                pose = np.eye(4)
                pose[:3, 3] = (east_m, north_m + drone, 20.0)
                track.add(NavState(t_ns=0, T_world_body=pose, velocity_world_mps=np.zeros(3)))
        flight = track.record(ended=True)
        records = []
        for index, animal in enumerate(ANIMALS):
            lat, lon = at(40.0 * (index % 5) + rng.normal(0, 0.5), 40.0 * (index // 5) + rng.normal(0, 0.5))
            probability = 0.45 if animal.action == "reject" else float(rng.uniform(0.72, 0.99))
            records.append(Sighting.create(
                t_ns=(index * 60 + drone) * 1_000_000_000, lat_deg=lat, lon_deg=lon, alt_m=ORIGIN[2],
                uncertainty_m=3.0, novel=animal.novel, species_id=animal.guess, model_version=MODEL,
                scores={"detector": float(rng.uniform(0.6, 0.95)), "species_probability": probability},
                drone_id=f"drone-{drone + 1}", thumbnail_jpeg=small_jpeg(rng, 48),
                burst_jpeg=[small_jpeg(rng, 64)], embedding=unit(1.0, index + 1.0, 0.1 * drone),
                utc_ns=1_790_000_000_000_000_000 + (index * 60 + drone) * 1_000_000_000,
                flight_id=track.flight_id, image_boxes=[BOX, BOX],
            ))  # fmt: skip
        store.add_chunks(
            chunks(flight)
            + [DataChunk(r.sighting_id, i, len(p), 0, p) for r in records for i, p in enumerate(r.parts())]
        )
        if drone == 0:
            truth = {r.sighting_id: animal for r, animal in zip(records, ANIMALS, strict=True)}
    return truth

"""A station catalogue in a list and an onboard one, for the catalogue-sync tests (seeded)."""

from __future__ import annotations

import numpy as np

from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.postprocess import Detections
from mission.link.catalogue_sync import CatalogueChange

MODEL = "sylvan-det-v1-0badc0de"
DIMS = 32
THRESHOLDS = {"distance": 0.25}


def unit(rng: np.random.Generator, dims: int = DIMS) -> np.ndarray:
    vector = rng.normal(size=dims)
    return (vector / np.linalg.norm(vector)).astype(np.float32)


def near(rng: np.random.Generator, prototype: np.ndarray, spread: float = 0.05) -> np.ndarray:
    """A unit embedding close to ``prototype`` (a detection of that species)."""
    vector = prototype + rng.normal(0.0, spread / np.sqrt(len(prototype)), len(prototype))
    return vector / np.linalg.norm(vector)


def detections(embeddings: list[np.ndarray]) -> Detections:
    e = np.asarray(embeddings, np.float32)
    n = len(e)
    return Detections(np.zeros((n, 4), np.float32), np.ones(n, np.float32), e, np.zeros((n, 2), np.float32))


class ListSource:
    """A CatalogueSource over a list of changes: revision = the list's last, latest change per species."""

    def __init__(self, changes: list[CatalogueChange] | None = None) -> None:
        self.changes: list[CatalogueChange] = list(changes or [])
        self.calls = 0

    def add(self, species_id: str, prototype: np.ndarray | None, removed: bool = False,
            scientific_name: str = "", vernacular_name: str = "", model_version: str = MODEL,
            ) -> CatalogueChange:  # fmt: skip
        change = CatalogueChange(
            self.catalogue_revision() + 1, species_id, scientific_name or f"Species {species_id}",
            vernacular_name, model_version, prototype, removed,
        )  # fmt: skip
        self.changes.append(change)
        return change

    def catalogue_revision(self) -> int:
        return self.changes[-1].revision if self.changes else 0

    def catalogue_changes(
        self, since_revision: int, model_version: str, limit: int = 64
    ) -> list[CatalogueChange]:
        self.calls += 1
        latest = {c.species_id: c for c in self.changes}
        fresh = sorted((c for c in latest.values() if c.revision > since_revision), key=lambda c: c.revision)
        return fresh[:limit]

    def state(self) -> dict[str, np.ndarray | None]:
        """Species -> prototype the station holds now (removed species left out)."""
        latest = {c.species_id: c for c in self.changes}
        return {s: c.prototype for s, c in latest.items() if not c.removed}


def station_catalogue(rng: np.random.Generator, n: int) -> ListSource:
    """``n`` species with prototypes and names, one revision each."""
    source = ListSource()
    for k in range(n):
        source.add(f"gbif:{1000 + k}", unit(rng), scientific_name=f"Genus species{k}",
                   vernacular_name=f"common name {k}")  # fmt: skip
    return source


def onboard(rng: np.random.Generator, n_shipped: int = 3) -> OnboardCatalogue:
    """A drone's catalogue from a 'shipped' checker of ``n_shipped`` species, at revision 0."""
    ids = [f"shipped:{k}" for k in range(n_shipped)]
    checker = NoveltyChecker(ids, np.stack([unit(rng) for _ in ids]), THRESHOLDS)
    return OnboardCatalogue(checker, MODEL)

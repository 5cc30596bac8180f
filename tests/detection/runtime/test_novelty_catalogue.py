"""The onboard novelty check takes the station's catalogue changes: added, re-embedded and removed species."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.postprocess import Detections

MODEL = "sylvan-det-v1-test"
DIMS = 16


@dataclass(frozen=True)
class Change:
    """The fields of mission.link.catalogue_sync.CatalogueChange (the runtime does not import mission)."""

    revision: int
    species_id: str
    scientific_name: str = "Genus species"
    vernacular_name: str = ""
    model_version: str = MODEL
    prototype: np.ndarray | None = None
    removed: bool = False


def unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=DIMS)
    return v / np.linalg.norm(v)


def dets(*embeddings: np.ndarray) -> Detections:
    e = np.asarray(embeddings, np.float32)
    n = len(e)
    return Detections(np.zeros((n, 4), np.float32), np.ones(n, np.float32), e, np.zeros((n, 2), np.float32))


@pytest.fixture
def shipped():
    rng = np.random.default_rng(0)
    protos = np.stack([unit(rng) for _ in range(3)])
    checker = NoveltyChecker(["a", "b", "c"], protos, {"distance": 0.2, "proto_energy": -0.5})
    return rng, checker


def test_added_replaced_and_removed_species(shipped, caplog):
    rng, checker = shipped
    new, moved = unit(rng), unit(rng)
    assert checker.match(dets(new))[0].novel
    updated = checker.with_changes(
        [
            Change(1, "d", "Genus novus", "newcomer", prototype=new * 3.0),  # normalised on the way in
            Change(2, "b", "Genus beta", prototype=moved),
            Change(3, "c", removed=True),
            Change(4, "e", "Genus nominatus", "names only"),
            Change(5, "a", "Genus alpha renamed"),  # names only: the prototype stays
        ]
    )
    assert updated.species_ids == ["a", "b", "d"]
    d, b, old_b, c, a = updated.match(dets(new, moved, checker.prototypes[1], checker.prototypes[2],
                                           checker.prototypes[0]))  # fmt: skip
    assert (d.species_id, d.novel) == ("d", False) and d.scores["distance"] == pytest.approx(0.0, abs=1e-6)
    assert (b.species_id, b.novel) == ("b", False)
    assert old_b.novel, "the replaced prototype no longer matches"
    assert c.novel, "a removed species is novel again"
    assert (a.species_id, a.novel) == ("a", False)
    assert updated.names["d"].vernacular_name == "newcomer" and updated.names["e"].scientific_name.endswith(
        "us"
    )
    assert updated.names["a"].scientific_name == "Genus alpha renamed" and "c" not in updated.names
    assert updated.thresholds == checker.thresholds and updated.method == checker.method
    assert checker.species_ids == ["a", "b", "c"] and not checker.names, "the old checker is unchanged"
    with caplog.at_level(logging.WARNING):
        same = updated.with_changes(
            [Change(6, "f", prototype=np.ones(DIMS + 1)), Change(7, "g", prototype=np.zeros(DIMS))]
        )
    assert same.species_ids == updated.species_ids and len(caplog.records) == 2


def test_proto_energy_uses_the_same_threshold_on_added_species(shipped):
    rng, checker = shipped
    energy = NoveltyChecker(checker.species_ids, checker.prototypes, checker.thresholds, "proto_energy")
    new = unit(rng)
    assert energy.match(dets(new))[0].novel
    assert not energy.with_changes([Change(1, "d", prototype=new)]).match(dets(new))[0].novel


def test_onboard_catalogue_applies_in_revision_order_once(shipped, caplog):
    rng, checker = shipped
    catalogue = OnboardCatalogue(checker, MODEL)
    p1, p2 = unit(rng), unit(rng)
    catalogue.apply_catalogue_changes([Change(2, "d", prototype=p2), Change(1, "d", prototype=p1)])
    assert catalogue.revision == catalogue.catalogue_revision == 2
    np.testing.assert_allclose(catalogue.checker.prototypes[-1], p2), "revision 2 applied last"
    first = catalogue.snapshot()
    catalogue.apply_catalogue_changes([Change(1, "x", prototype=unit(rng)), Change(2, "y", removed=True)])
    assert catalogue.snapshot() is first, "changes at or below the revision are ignored"
    with caplog.at_level(logging.WARNING):
        catalogue.apply_catalogue_changes([Change(3, "z", prototype=unit(rng), model_version="other")])
    assert catalogue.revision == 3 and "z" not in catalogue.checker.species_ids
    assert "other" in caplog.text
    assert [c.revision for c in catalogue.changes_since(1)] == [2, 3]
    assert catalogue.changes_since(3) == [] and catalogue.model_version == MODEL
    assert catalogue() is catalogue.checker, "callable: what a Spotter's checker may be"


def test_changes_since_says_when_history_no_longer_reaches(shipped):
    rng, checker = shipped
    catalogue = OnboardCatalogue(checker, MODEL, revision=10, history=4)
    assert catalogue.changes_since(9) is None
    catalogue.apply_catalogue_changes([Change(r, f"s{r}", prototype=unit(rng)) for r in range(11, 17)])
    assert catalogue.changes_since(11) is None
    assert [c.revision for c in catalogue.changes_since(12)] == [13, 14, 15, 16]


def test_the_link_thread_applies_while_the_spotter_reads(shipped):
    """Every snapshot a reader takes is consistent: at revision r, the 3 shipped species and r added ones."""
    rng, checker = shipped
    catalogue = OnboardCatalogue(checker, MODEL)
    changes = [Change(r, f"s{r}", prototype=unit(rng)) for r in range(1, 201)]
    probe = dets(*[unit(rng) for _ in range(8)])
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            for change in changes:
                catalogue.apply_catalogue_changes([change])
        except BaseException as error:  # surfaced below
            errors.append(error)

    thread = threading.Thread(target=writer)
    thread.start()
    reads = 0
    while thread.is_alive() or reads == 0:
        revision, current = catalogue.snapshot()
        assert len(current.species_ids) == 3 + revision == len(current.prototypes)
        assert len(current.match(probe)) == 8
        reads += 1
    thread.join()
    assert not errors and catalogue.revision == 200 and len(catalogue.checker.species_ids) == 203


def test_from_the_shipped_catalogue_names_and_prototypes(shipped_detector):
    from detection.runtime.catalogue import Catalogue
    from detection.runtime.checkpoints import default_catalogue_path

    with Catalogue.open(default_catalogue_path(), create=False) as shipped:
        catalogue = OnboardCatalogue.from_catalogue(shipped, shipped_detector.version)
        entries = {e.species_id: e for e in shipped.list_species()}
    checker = catalogue.checker
    assert catalogue.revision == 0 and checker.species_ids and "distance" in checker.thresholds
    for species in checker.species_ids:
        assert checker.names[species].scientific_name == entries[species].scientific_name

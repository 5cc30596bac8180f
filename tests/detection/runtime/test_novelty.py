from __future__ import annotations

import numpy as np
import pytest

from detection.runtime.novelty import NoveltyChecker, auroc, calibrate_threshold, open_set_scores
from detection.runtime.postprocess import Detections


def dets(embeddings, logits=None) -> Detections:
    e = np.asarray(embeddings, np.float32)
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    lg = np.zeros((len(e), 2), np.float32) if logits is None else np.asarray(logits, np.float32)
    return Detections(np.zeros((len(e), 4), np.float32), np.ones(len(e), np.float32), e, lg)


def test_scores_order_known_below_novel():
    protos = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    scores = open_set_scores(
        dets([[1, 0, 0], [0, 0, 1]]).embeddings, np.array([[10.0, 0.0], [1.0, 1.0]]), protos
    )
    assert scores["distance"][0] == pytest.approx(0.0, abs=1e-6) and scores["distance"][1] == pytest.approx(
        1.0
    )
    for method in ("proto_energy", "max_logit", "energy"):
        assert scores[method][0] < scores[method][1]


def test_match_species_probability_and_novel_flag():
    checker = NoveltyChecker(["a", "b"], np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), {"distance": 0.3})
    known, novel = checker.match(dets([[0.1, 1.0, 0.0], [0.0, 0.2, 1.0]]))
    assert known.species_id == "b" and known.probability > 0.99 and not known.novel
    assert novel.novel and novel.scores["distance"] > 0.3
    empty = NoveltyChecker([], np.zeros((0, 3)))
    assert empty.match(dets([[1, 0, 0]]))[0].novel
    with pytest.raises(ValueError):
        NoveltyChecker([], np.zeros((0, 3)), method="vibes")


def test_auroc_and_calibration():
    assert auroc([0.1, 0.2], [0.8, 0.9]) == 1.0
    assert auroc([0.8, 0.9], [0.1, 0.2]) == 0.0
    assert auroc([0.5, 0.5], [0.5]) == 0.5
    rng = np.random.default_rng(0)
    known = rng.normal(0, 1, 2000)
    threshold = calibrate_threshold(known, 0.95)
    assert threshold == pytest.approx(1.645, abs=0.1)
    with pytest.raises(ValueError):
        calibrate_threshold(np.zeros(3))


def test_species_added_from_reference_images_is_recognised(shipped_detector, tmp_path):
    """A species re-enters the catalogue from new reference crops alone (no retraining) and is matched."""
    import shutil

    import cv2

    from detection.runtime.catalogue import Catalogue, add_species_from_images
    from detection.runtime.checkpoints import default_catalogue_path
    from detection.training.dataset import RenderConfig, ViewRenderer, world_config_for_split
    from detection.training.evaluation import match_known
    from sim.world import World

    rng = np.random.default_rng(5)
    references, views = [], []
    with World.build(world_config_for_split("test", 10), 10_031) as world:
        renderer = ViewRenderer(world, RenderConfig())
        ducks = [o for o in world.objects if o.kind == "specimen" and o.species_id == "sim:duck"]
        for k in range(10):
            view = renderer.render(renderer.sample_pose(rng, ducks[k % len(ducks)], 7.0), rng)
            for box, species, vis in zip(view.boxes_xyxy, view.species, view.visibility, strict=True):
                if species == "sim:duck" and vis > 0.6:
                    if len(references) < 4:
                        x0, y0, x1, y1 = box.astype(int)
                        m = max(x1 - x0, y1 - y0)
                        path = tmp_path / f"ref{k}.jpg"
                        crop = view.image_rgb[max(0, y0 - m) : y1 + m, max(0, x0 - m) : x1 + m]
                        cv2.imwrite(str(path), np.ascontiguousarray(crop[:, :, ::-1]))
                        references.append(path)
                    else:
                        views.append(view)
                    break
    db = tmp_path / "c.sqlite"
    shutil.copy(default_catalogue_path(), db)
    with Catalogue.open(db) as catalogue:
        catalogue.remove_species("sim:duck")
        add_species_from_images(
            catalogue, shipped_detector, "sim:duck", "Anas platyrhynchos", "mallard", "species", references
        )
        checker = NoveltyChecker.from_catalogue(catalogue, shipped_detector.version)
    assert "sim:duck" in checker.species_ids and len(checker.species_ids) == 6
    hits = total = 0
    for view in views:
        dets = shipped_detector.detect_one(view.image_rgb)
        for result, j in zip(checker.match(dets), match_known(view, dets), strict=True):
            if j >= 0 and view.species[j] == "sim:duck":
                total += 1
                hits += int(result.species_id == "sim:duck")
    assert total >= 3 and hits / total >= 0.5  # chance is 1/6

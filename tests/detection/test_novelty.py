from __future__ import annotations

import numpy as np
import pytest

from detection.model import Detections
from detection.novelty import NoveltyChecker, auroc, calibrate_threshold, open_set_scores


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

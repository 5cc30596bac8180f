"""The mAP rule and the breakdown on views whose detections are known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from detection.runtime.novelty import NoveltyChecker
from detection.runtime.postprocess import Detections
from detection.training.dataset import View
from detection.training.evaluation import SIZE_EDGES_PX, SpeciesAP, format_breakdown, score_views


def _view(boxes, species, ignore=()):
    return View(
        np.zeros((240, 320, 3), np.uint8),
        np.zeros((240, 320), np.float32),
        np.asarray(boxes, float).reshape(-1, 4),
        list(species),
        [10.0] * len(species),
        [1.0] * len(species),
        np.asarray(ignore, float).reshape(-1, 4),
        np.eye(4),
    )


def test_species_ap_counts_swaps_ignores_novel_boxes_and_duplicates():
    view = _view(
        [[10, 10, 30, 30], [100, 100, 106, 105], [200, 50, 240, 90]],
        ["a", "b", "shared:fish"],
        [[0, 200, 20, 220]],
    )
    ap = SpeciesAP(["a", "b"])
    boxes = np.array(
        [[10, 10, 30, 30], [11, 10, 30, 30], [100, 100, 106, 105], [200, 50, 240, 90], [0, 200, 20, 220]]
    )
    # a: right then a duplicate (false); b's box called a (false for a, a miss for b); the novel and the
    # don't-care box are ignored.
    ap.add(view, boxes, ["a", "a", "a", "a", "a"], np.array([0.9, 0.8, 0.7, 0.6, 0.5]))
    aps = ap.aps()
    assert aps["a"] == pytest.approx(1.0) and aps["b"] == pytest.approx(0.0)
    assert ap.per_class["a"][1] == [True, False, False] and ap.per_class["b"][2] == 1


class _FixedDetector:
    """Stands for a SpeciesDetector: the same detections on every view (the rule is what is tested)."""

    def __init__(self, detections: Detections) -> None:
        self.detections = detections

    def detect_one(self, image_rgb):
        return self.detections


def test_score_views_breaks_recall_down_by_size_and_counts_swaps():
    view = _view([[10, 10, 16, 15], [100, 100, 130, 140]], ["a", "b"])  # 6 px and 40 px long sides
    prototypes = np.eye(2)
    # Two detections: the big box, embedded like a (a species swap); nothing on the small box.
    dets = Detections(
        np.array([[100, 100, 130, 140], [300, 200, 310, 210]], np.float32),
        np.array([0.9, 0.2], np.float32),
        np.array([[1.0, 0.0], [0.0, 1.0]], np.float32),
        np.zeros((2, 2), np.float32),
    )
    f = score_views(_FixedDetector(dets), NoveltyChecker(["a", "b"], prototypes), [(0, view)])
    buckets = f["recall_by_size"]
    assert list(buckets) == list(SIZE_EDGES_PX)
    assert buckets[0] == (0, 1) and buckets[24] == (1, 1)
    assert f["confusion"] == {("b", "a"): 1}
    assert f["map50"] == pytest.approx(0.0)  # a: one false positive; b: missed
    assert f["map50_species_oracle"] == pytest.approx(0.5)  # b found with its own species, a still missed
    lines = format_breakdown(f)
    assert lines[0].startswith("recall_by_box_long_side 0-8px=0.00(1)") and "b->a:1" in lines[1]

from __future__ import annotations

import re

import numpy as np
import pytest

from detection.training import bench, evaluation


def test_average_precision_and_iou():
    assert evaluation.average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(1.0)
    assert evaluation.average_precision(np.array([0.9, 0.8]), np.array([False, True]), 2) == pytest.approx(
        0.25
    )
    assert np.isnan(evaluation.average_precision(np.zeros(0), np.zeros(0, bool), 0))
    iou = evaluation.box_iou(
        np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    )
    np.testing.assert_allclose(iou, [[1.0, 1 / 3, 0.0]])


def test_training_seeds_are_refused(shipped_detector):
    with pytest.raises(ValueError, match="train or calibrate"):
        bench.run([0, 1], views=1)


def test_bench_on_a_never_trained_world(shipped_detector):
    figures = bench.run([10_003], views=8, georeference=False)
    lines = bench.format_figures(figures)
    assert re.fullmatch(r"map50=\d\.\d{3} novelty_auroc=(\d\.\d{3}|nan) latency_ms=\d+\.\d", lines[-1])
    # Behaviour of the shipped model on an unseen world (a loose floor; bench reports the real figure).
    assert figures["map50"] >= 0.5
    assert figures["recall_5_20m"] >= 0.6
    assert figures["params"] <= 2_000_000

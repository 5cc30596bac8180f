"""An image without detections gives empty arrays of the right widths, not an error."""

from __future__ import annotations

import numpy as np

from detection.runtime.detector import SpeciesDetector


def test_no_detection_gives_empty_arrays():
    detector = SpeciesDetector.load(score_threshold=1.01)  # no probability reaches it
    found = detector.detect_one(np.full((240, 320, 3), 90, np.uint8))
    assert len(found) == 0
    assert found.boxes_xyxy.shape == (0, 4)
    assert found.embeddings.shape == (0, detector.embedding_dim)
    assert found.logits.shape == (0, len(detector.class_names))

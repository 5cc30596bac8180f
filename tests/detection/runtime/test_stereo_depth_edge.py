"""stereo_depth_at_box at the image's left edge: no depth (None) instead of an OpenCV error."""

from __future__ import annotations

import numpy as np

from detection.runtime.spotter import stereo_depth_at_box


def _pair(shift_px: int, width_px: int = 320, height_px: int = 240) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (height_px, width_px + shift_px), dtype=np.uint8)
    # A point at column x of the left image is at x - shift in the right one: disparity shift everywhere.
    left = np.repeat(texture[:, :width_px, None], 3, axis=2)
    right = np.repeat(texture[:, shift_px:, None], 3, axis=2)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def test_box_at_the_left_edge_has_no_depth():
    left, right = _pair(8)
    assert stereo_depth_at_box(left, right, np.array([0.0, 100.0, 20.0, 130.0]), 160.0, 0.1, 64) is None


def test_box_away_from_the_edge_gets_the_true_disparity():
    left, right = _pair(8)  # every pixel has disparity 8 px
    depth, spread = stereo_depth_at_box(left, right, np.array([150.0, 100.0, 190.0, 140.0]), 160.0, 0.1, 64)
    assert abs(depth - 160.0 * 0.1 / 8) < 0.05
    assert spread < 0.5

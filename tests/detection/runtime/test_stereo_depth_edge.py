"""Depth at a box: the Spotter's own strip matching (stereo_depth_at_box; at the image's left edge no depth
instead of an OpenCV error) and the mapper's disparity of the frame (depth_from_disparity)."""

from __future__ import annotations

import numpy as np

from detection.runtime.novelty import NoveltyChecker
from detection.runtime.spotter import Spotter, depth_from_disparity, stereo_depth_at_box
from mapping.messages import NavState, StereoFrame
from mapping.obstacle_map import FrameDisparity, ObstacleMapper
from tests.detection.runtime.test_spotter import HOME, RIG, StubDetector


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


def _frame_and_disparity(shift_px: int) -> tuple[StereoFrame, FrameDisparity]:
    """A 320x240 pair of disparity ``shift_px`` everywhere and the mapper's disparity of it (half size)."""
    left, right = _pair(shift_px)
    frame = StereoFrame(0, left, right)
    mapper = ObstacleMapper(RIG)
    mapper.update(frame, np.eye(4))
    disparity = mapper.disparity_of(frame)
    assert disparity is not None and disparity.scale == 2.0
    return frame, disparity


def test_the_mappers_disparity_gives_the_depth_where_it_is_fine_enough():
    frame, disparity = _frame_and_disparity(10)  # 5 matched pixels: over min_shared_disparity_px
    box = np.array([150.0, 100.0, 190.0, 140.0])
    fx, baseline = RIG.cam0.fx_px, RIG.baseline_m
    spotter = Spotter(StubDetector(), NoveltyChecker([], np.zeros((0, 3))), RIG, HOME)
    depth, spread = depth_from_disparity(disparity, box, fx, baseline, spotter.config.min_shared_disparity_px)
    assert abs(depth - fx * baseline / 10) < 0.05 and spread < 0.5
    nav = NavState(0, np.eye(4), np.zeros(3))
    shared, own = spotter.georeference(frame, nav, box, disparity), spotter.georeference(frame, nav, box)
    assert np.linalg.norm(shared.position_world_m - own.position_world_m) < 0.05
    # Matched at half resolution: the stated depth error is that of the coarser pixels.
    assert shared.sigma_m > own.sigma_m


def test_a_disparity_too_coarse_for_the_box_leaves_the_spotter_matching_it_itself():
    frame, disparity = _frame_and_disparity(4)  # 2 matched pixels: under min_shared_disparity_px
    box = np.array([150.0, 100.0, 190.0, 140.0])
    spotter = Spotter(StubDetector(), NoveltyChecker([], np.zeros((0, 3))), RIG, HOME)
    minimum = spotter.config.min_shared_disparity_px
    assert depth_from_disparity(disparity, box, RIG.cam0.fx_px, RIG.baseline_m, minimum) is None
    nav = NavState(0, np.eye(4), np.zeros(3))
    shared, own = spotter.georeference(frame, nav, box, disparity), spotter.georeference(frame, nav, box)
    assert own.position_world_m is not None
    np.testing.assert_array_equal(shared.position_world_m, own.position_world_m)
    assert shared.sigma_m == own.sigma_m

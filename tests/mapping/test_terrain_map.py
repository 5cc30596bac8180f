"""The elevation map: ground heights from noisy stereo ground points, against the true surface."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.terrain_map import TerrainMap, TerrainMapConfig


def _valley(x, y):
    """A descent flattening into a valley floor, with a cross slope: z in metres."""
    return -0.25 * np.minimum(x, 8.0) + 0.02 * np.maximum(x - 8.0, 0.0) ** 2 + 0.1 * y


def _frames(rng, camera_xs, depth_noise_px=0.15, focal_baseline_px_m=9.7, height_m=3.0):
    """Ground points seen from a camera flying east at 3 m: 2.4-10 m ahead, each displaced along its ray by
    a depth error of Z² σd / (f·B) (disparity noise), as stereo gives them."""
    for cx in camera_xs:
        ahead = rng.uniform(2.4, 10.0, 3000)
        across = rng.uniform(-0.6, 0.6, 3000) * ahead
        x, y = cx + ahead, across
        z = _valley(x, y)
        camera = np.array([cx, 0.0, _valley(cx, 0.0) + height_m])
        points = np.column_stack([x, y, z])
        ray = points - camera
        depth = np.linalg.norm(ray, axis=1) * 0.9  # roughly the optical-axis depth
        error = rng.normal(0.0, 1.0, len(depth)) * depth**2 * depth_noise_px / focal_baseline_px_m
        points = points + ray / np.linalg.norm(ray, axis=1)[:, None] * error[:, None]
        yield points, depth


def test_heights_under_the_path_match_the_true_ground_where_the_plane_would_not():
    rng = np.random.default_rng(0)
    terrain = TerrainMap()
    for points, depth in _frames(rng, np.arange(-6.0, 14.0, 0.2)):
        terrain.add(points, depth)
    xs = np.arange(-3.0, 16.0, 0.25)
    errors = np.array([terrain.height_at(x, 0.3) - _valley(x, 0.3) for x in xs])
    assert np.all(np.isfinite(errors))
    # Within the slope across a 0.5 m cell (at most 0.3 x 0.25 m here) and the depth noise.
    assert np.max(np.abs(errors)) < 0.15 and np.mean(np.abs(errors)) < 0.05
    # The plane of the descent, extrapolated onto the valley floor 4 m past its end, is 1.3 m off there.
    assert abs(-0.25 * 12.0 - _valley(12.0, 0.0)) > 1.25


def test_unseen_ground_is_nan_and_bad_points_are_ignored():
    terrain = TerrainMap()
    assert np.isnan(terrain.height_at(0.0, 0.0))
    points = np.array([[0.1, 0.1, 1.0], [np.nan, 0.1, 5.0], [0.2, 0.2, np.inf], [0.2, 0.1, 1.2]])
    terrain.add(np.repeat(points, 3, axis=0), np.full(12, 3.0))
    assert terrain.height_at(0.1, 0.1) == pytest.approx(1.1)
    assert np.isnan(terrain.height_at(5.0, 5.0)) and np.isnan(terrain.height_at(np.nan, 0.0))
    # Far points are left out: their height error is too large.
    terrain.add(np.array([[5.0, 5.0, 9.0]] * 10), np.full(10, 8.0))
    assert np.isnan(terrain.height_at(5.0, 5.0))
    with pytest.raises(ValueError, match="depths"):
        terrain.add(points, np.ones(3))


def test_a_cell_seen_once_is_read_with_its_neighbours_and_new_points_keep_moving_it():
    terrain = TerrainMap(TerrainMapConfig(max_weight=20.0))
    terrain.add(np.array([[0.2, 0.2, 1.0]] * 30), np.full(30, 3.0))
    terrain.add(np.array([[0.7, 0.2, 2.0]]), np.array([3.0]))  # the next cell, one point
    # The first cell's weight is capped at 20.
    assert terrain.height_at(0.7, 0.2) == pytest.approx((20 * 1.0 + 1 * 2.0) / 21)
    for _ in range(10):  # the frame drifted 0.3 m up: the capped weight lets the cell follow
        terrain.add(np.array([[0.2, 0.2, 1.3]] * 10), np.full(10, 3.0))
    assert terrain.height_at(0.2, 0.2) == pytest.approx(1.3, abs=0.02)


def test_memory_is_bounded_over_a_long_flight():
    terrain = TerrainMap(TerrainMapConfig(max_cells=500))
    for x in np.arange(0.0, 500.0, 5.0):
        xs, ys = np.meshgrid(np.arange(x, x + 5.0, 0.25), np.arange(-2.0, 2.0, 0.25))
        points = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
        terrain.add(points, np.full(len(points), 3.0))
        assert len(terrain) <= 500
    assert terrain.height_at(497.0, 0.0) == 0.0
    assert np.isnan(terrain.height_at(2.0, 0.0))

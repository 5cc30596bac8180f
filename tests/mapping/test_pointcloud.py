"""Disparity -> points: geometry against projection, range limits, world transform."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.calibration import PinholeCamera
from mapping.frames import make_transform, rotation_from_rpy, transform_points
from mapping.pointcloud import disparity_to_depth, disparity_to_points, points_to_world, reproject_image

CAMERA = PinholeCamera(160, 120, 80.0, 80.0, 80.0, 59.0)
BASELINE = 0.12


def test_points_project_back_to_their_pixels_at_fB_over_d():
    disparity = np.full((120, 160), np.nan, np.float32)
    disparity[30, 100] = 4.0
    disparity[90, 20] = 9.6
    pts = disparity_to_points(disparity, CAMERA, BASELINE, max_range_m=50.0)
    assert len(pts) == 2
    z = CAMERA.fx_px * BASELINE / disparity[pts.rows, pts.cols]
    np.testing.assert_allclose(pts.points_cam_m[:, 2], z, rtol=1e-5)
    pixels = CAMERA.project(pts.points_cam_m)
    np.testing.assert_allclose(pixels, np.stack([pts.cols, pts.rows], axis=1), atol=1e-3)


def test_range_limits_and_invalid_are_dropped():
    disparity = np.array([[0.1, 1.0, 5.0, np.nan, -3.0, 100.0]], np.float32).repeat(3, axis=0)
    camera = PinholeCamera(6, 3, 80.0, 80.0, 3.0, 1.0)
    pts = disparity_to_points(disparity, camera, BASELINE, max_range_m=10.0, min_range_m=0.5)
    # Z = 9.6 / d: 96 m (too far), 9.6 m, 1.92 m kept, NaN/negative dropped, 0.096 m too near.
    assert sorted(set(pts.cols.tolist())) == [1, 2]
    assert np.all(pts.points_cam_m[:, 2] <= 10.0)


def test_dense_reprojection_agrees_with_sparse_and_depth():
    rng = np.random.default_rng(1)
    disparity = rng.uniform(1.0, 20.0, (120, 160)).astype(np.float32)
    disparity[rng.random((120, 160)) < 0.2] = np.nan
    dense = reproject_image(disparity, CAMERA, BASELINE)
    sparse = disparity_to_points(disparity, CAMERA, BASELINE, max_range_m=1e3, min_range_m=0.0)
    np.testing.assert_allclose(dense[sparse.rows, sparse.cols], sparse.points_cam_m, rtol=1e-4, atol=1e-5)
    depth = disparity_to_depth(disparity, CAMERA, BASELINE)
    np.testing.assert_allclose(depth[sparse.rows, sparse.cols], sparse.points_cam_m[:, 2], rtol=1e-5)
    assert np.isnan(depth[np.isnan(disparity)]).all()


def test_half_resolution_disparity_gives_the_same_depth():
    disparity = np.full((60, 80), 2.0, np.float32)  # half size: 2 px at half = 4 px at full
    pts = disparity_to_points(disparity, CAMERA, BASELINE, max_range_m=50.0)
    np.testing.assert_allclose(pts.points_cam_m[:, 2], 80.0 * BASELINE / 4.0, rtol=1e-5)
    with pytest.raises(ValueError):
        disparity_to_points(np.zeros((50, 80), np.float32), CAMERA, BASELINE)


def test_points_to_world():
    T = make_transform(rotation_from_rpy(0.1, -0.2, 1.0), [3.0, -2.0, 5.0])
    p = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(points_to_world(p, T), transform_points(T, p), atol=1e-5)

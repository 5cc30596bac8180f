"""Disparity -> 3D points in the camera (optical) frame, and on to the world frame.

``Z = f·B / d``, ``X = (x - cx)·Z / fx``, ``Y = (y - cy)·Z / fy``, with the ``Q`` matrix of OpenCV's
``reprojectImageTo3D`` for a rectified pair (applied to the valid pixels only; ``reproject_image`` calls
OpenCV for a whole image). Points beyond ``max_range_m`` are dropped: stereo depth error grows as
``Z² / (f·B)`` times the disparity error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapping.calibration import PinholeCamera
from mapping.frames import transform_points


@dataclass(slots=True)
class CameraPoints:
    """Valid points of one disparity image.

    Attributes:
        points_cam_m: (N, 3) float32 optical-frame points (x right, y down, z forward), metres.
        rows, cols: (N,) pixel row/column of each point in the disparity image.
    """

    points_cam_m: np.ndarray
    rows: np.ndarray
    cols: np.ndarray

    def __len__(self) -> int:
        return len(self.points_cam_m)


def reprojection_matrix(camera: PinholeCamera, baseline_m: float, scale: float = 1.0) -> np.ndarray:
    """The 4x4 ``Q`` of ``cv2.reprojectImageTo3D`` for a rectified pair (cam0 = left, cam1 to its right).

    Args:
        camera: cam0 intrinsics at full resolution.
        baseline_m: stereo baseline, metres (positive).
        scale: the disparity image's size relative to the camera's (0.5 for half resolution).
    """
    if not baseline_m > 0.0:
        raise ValueError(f"baseline_m must be positive, got {baseline_m}")
    fx, fy = camera.fx_px * scale, camera.fy_px * scale
    cx, cy = camera.cx_px * scale, camera.cy_px * scale
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, fx / fy, 0.0, -cy * fx / fy],
            [0.0, 0.0, 0.0, fx],
            [0.0, 0.0, 1.0 / baseline_m, 0.0],
        ]
    )


def disparity_to_points(
    disparity: np.ndarray,
    camera: PinholeCamera,
    baseline_m: float,
    max_range_m: float = 20.0,
    min_range_m: float = 0.3,
) -> CameraPoints:
    """Valid disparities -> optical-frame points.

    Args:
        disparity: (H, W) float disparity px, NaN invalid; H, W may be a uniform scaling of the camera's size.
        camera: cam0 intrinsics.
        baseline_m: stereo baseline, metres.
        max_range_m: points with larger depth Z are dropped, metres.
        min_range_m: points with smaller depth Z are dropped, metres.

    Returns:
        The kept points with their pixel coordinates.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {disparity.shape}")
    scale = disparity.shape[1] / camera.width_px
    if abs(disparity.shape[0] / camera.height_px - scale) > 0.02:
        raise ValueError(
            f"disparity {disparity.shape} is not a scaling of the camera's "
            f"{camera.height_px}x{camera.width_px}"
        )
    # Depth limits as disparity limits, so only the kept pixels are reprojected.
    f_b = camera.fx_px * scale * baseline_m
    with np.errstate(invalid="ignore"):
        keep = (disparity >= f_b / max_range_m) & (disparity > 0)
        if min_range_m > 0:
            keep &= disparity <= f_b / min_range_m
    rows, cols = np.nonzero(keep)
    if rows.size == 0:
        empty = np.zeros(0, dtype=np.int32)
        return CameraPoints(np.zeros((0, 3), np.float32), empty, empty.copy())
    Q = reprojection_matrix(camera, baseline_m, scale)
    # reprojectImageTo3D on the sparse pixels: one row of (x, y) pairs with their disparities.
    d = disparity[rows, cols]
    homogeneous = np.stack([cols, rows, d, np.ones_like(d)], axis=1).astype(np.float64) @ Q.T
    points = (homogeneous[:, :3] / homogeneous[:, 3:4]).astype(np.float32)
    return CameraPoints(points, rows.astype(np.int32), cols.astype(np.int32))


def disparity_to_depth(disparity: np.ndarray, camera: PinholeCamera, baseline_m: float) -> np.ndarray:
    """Per-pixel depth Z (metres) of a disparity image, NaN where invalid or non-positive."""
    scale = disparity.shape[1] / camera.width_px
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (camera.fx_px * scale * baseline_m) / disparity.astype(np.float32)
    depth[~(disparity > 0)] = np.nan
    return depth


def reproject_image(disparity: np.ndarray, camera: PinholeCamera, baseline_m: float) -> np.ndarray:
    """Dense (H, W, 3) optical-frame points of a whole disparity image via ``cv2.reprojectImageTo3D``.

    Invalid pixels come back NaN.
    """
    scale = disparity.shape[1] / camera.width_px
    Q = reprojection_matrix(camera, baseline_m, scale)
    valid = np.isfinite(disparity) & (disparity > 0)
    points = cv2.reprojectImageTo3D(np.where(valid, disparity, 0).astype(np.float32), Q)
    points[~valid] = np.nan
    return points


def points_to_world(points_cam_m: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Optical-frame points (N, 3) -> world ENU (N, 3) float32 with the camera pose ``T_world_cam``."""
    return transform_points(T_world_cam, points_cam_m).astype(np.float32)

"""Depth along the left camera's optical axis from a rectified stereo pair: disparity (SGBM,
:mod:`mapping.disparity`) turned into metres, ``z = f B / d``.

It is what a depth-image consumer (the reinforcement-learning navigator) reads from the stereo camera, as a
ZED's depth map: at the matched (downscaled) resolution, inf where no disparity was found.
"""

from __future__ import annotations

import numpy as np

from mapping.calibration import StereoRig
from mapping.disparity import StereoMatcher


def depth_from_stereo(
    matcher: StereoMatcher, rig: StereoRig, left: np.ndarray, right: np.ndarray
) -> np.ndarray:
    """Depth (metres along cam0's optical axis, float32, at the matched size; inf where the disparity is
    invalid or not positive) of the rectified pair ``left``, ``right`` (uint8, one shape) of ``rig``.

    Raises:
        ValueError, TypeError: the images are not uint8 arrays of one shape (the matcher's check).
    """
    disparity, scale = matcher.compute_native(left, right)
    focal_baseline = rig.cam0.fx_px / scale * rig.baseline_m  # metres x matched pixels
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.isfinite(disparity) & (disparity > 0.0), focal_baseline / disparity, np.inf)
    return depth.astype(np.float32)

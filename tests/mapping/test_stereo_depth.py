"""Depth from a stereo pair: a plane at a known disparity comes back at z = f B / d; holes are inf."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.calibration import PinholeCamera, StereoRig
from mapping.disparity import DisparityConfig, StereoMatcher
from mapping.stereo_depth import depth_from_stereo
from tests.mapping.test_disparity import _shifted_pair


def _rig(width: int, height: int, f_px: float, baseline_m: float) -> StereoRig:
    def camera(x_m: float) -> PinholeCamera:
        T = np.eye(4)
        T[0, 3] = x_m
        return PinholeCamera(width, height, f_px, f_px, width / 2.0, height / 2.0, np.zeros(4), T)

    return StereoRig(camera(0.0), camera(baseline_m))


@pytest.mark.parametrize("downscale", [1, 2])
def test_a_plane_at_a_known_disparity_comes_back_at_its_depth(downscale):
    left, right = _shifted_pair(8.0)
    rig = _rig(left.shape[1], left.shape[0], f_px=200.0, baseline_m=0.12)
    matcher = StereoMatcher(DisparityConfig(downscale=downscale))
    depth = depth_from_stereo(matcher, rig, left, right)
    assert depth.dtype == np.float32
    assert depth.shape == (left.shape[0] // downscale, left.shape[1] // downscale)
    known = np.isfinite(depth)
    assert known.mean() > 0.6
    assert np.median(depth[known]) == pytest.approx(200.0 * 0.12 / 8.0, rel=0.05)  # 3 m


def test_a_textureless_pair_is_all_unknown():
    flat = np.full((96, 160), 128, np.uint8)
    depth = depth_from_stereo(StereoMatcher(), _rig(160, 96, 200.0, 0.12), flat, flat)
    assert np.all(np.isinf(depth))

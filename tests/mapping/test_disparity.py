"""Dense disparity: real Middlebury accuracy, synthetic shifts with known truth, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.disparity import DisparityConfig, StereoMatcher, compute_disparity, default_num_disparities


def _textured(height: int, width: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (height, width), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (3, 3), 0)


def _shifted_pair(disparity_px: float, height: int = 96, width: int = 160):
    """A fronto-parallel textured plane at a known sub-pixel disparity (right = left shifted by d)."""
    big = _textured(height, width + 64)
    M = np.float32([[1, 0, -disparity_px], [0, 1, 0]])  # right(x) = left(x + d)
    right_big = cv2.warpAffine(big, M, (big.shape[1], height), flags=cv2.INTER_LINEAR)
    return big[:, 32 : 32 + width], right_big[:, 32 : 32 + width]


def _score(disparity: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    known = truth > 0
    returned = known & np.isfinite(disparity)
    bad = np.abs(disparity[returned] - truth[returned]) > 2.0
    return 100.0 * bad.mean(), 100.0 * returned.sum() / known.sum()


@pytest.mark.data
def test_middlebury_aloe_full_size_meets_target(shared_data):
    folder = shared_data / "middlebury-aloe"
    left = cv2.imread(str(folder / "aloeL.jpg"))
    right = cv2.imread(str(folder / "aloeR.jpg"))
    truth = cv2.imread(str(folder / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    disparity = compute_disparity(left, right, 256)
    assert disparity.dtype == np.float32 and disparity.shape == truth.shape
    bad_percent, density_percent = _score(disparity, truth)
    assert bad_percent <= 3.0, f"{bad_percent:.2f} % bad"
    assert density_percent >= 80.0, f"{density_percent:.1f} % density"
    # The left border (where plain SGBM returns nothing) is covered too.
    border = np.isfinite(disparity[:, 10:200]) & (truth[:, 10:200] > 0)
    assert border.mean() > 0.6


@pytest.mark.parametrize("d", [3.0, 7.25, 12.5])
def test_known_subpixel_shift_is_recovered(d):
    left, right = _shifted_pair(d)
    disparity = compute_disparity(left, right, 32)
    inner = disparity[8:-8, 40:-8]
    assert np.isfinite(inner).mean() > 0.9
    assert abs(float(np.nanmedian(inner)) - d) < 0.15
    assert np.nanpercentile(np.abs(inner - d), 90) < 0.5


def test_colour_and_grey_agree_and_shape_dtype():
    left, right = _shifted_pair(5.0)
    grey = compute_disparity(left, right, 16)
    colour = compute_disparity(np.dstack([left] * 3), np.dstack([right] * 3), 16)
    assert grey.dtype == np.float32 and grey.shape == left.shape
    both = np.isfinite(grey) & np.isfinite(colour)
    assert both.mean() > 0.8
    assert np.nanmedian(np.abs(grey[both] - colour[both])) < 0.1


def test_downscaled_matcher_returns_input_pixels():
    left, right = _shifted_pair(8.0, 192, 320)
    matcher = StereoMatcher(DisparityConfig(downscale=2, lr_check=False, num_disparities=32))
    disparity = matcher.compute(left, right)
    assert disparity.shape == left.shape
    assert abs(float(np.nanmedian(disparity[16:-16, 80:-16])) - 8.0) < 0.3


@pytest.mark.parametrize(
    "name, image",
    [("black", np.zeros((60, 80), np.uint8)), ("saturated", np.full((60, 80, 3), 255, np.uint8))],
)
def test_textureless_frames_are_all_invalid(name, image):
    assert not np.isfinite(compute_disparity(image, image.copy())).any(), name


@pytest.mark.parametrize("channels", [1, 3])
def test_identical_frames_are_all_invalid(channels):
    # Zero disparity is a point at infinity: never a valid match for a real pair at the configured range.
    image = _textured(60, 80)
    if channels == 3:
        image = np.dstack([image] * 3)
    disparity = compute_disparity(image, image.copy(), 16)
    assert disparity.shape == image.shape[:2] and not np.isfinite(disparity).any()


def test_disparities_below_the_minimum_are_invalid_and_above_kept():
    near, far = _shifted_pair(4.0), _shifted_pair(0.5)
    matcher = StereoMatcher(DisparityConfig(min_disparity_px=1.0))
    assert np.isfinite(matcher.compute(*far, 16)[8:-8, 8:-8]).mean() < 0.05
    assert np.isfinite(matcher.compute(*near, 16)[8:-8, 8:-8]).mean() > 0.9


def test_native_resolution_matches_upsampled_and_grey_mode():
    left, right = _shifted_pair(8.0, 192, 320)
    matcher = StereoMatcher(DisparityConfig(downscale=2, lr_check=False, num_disparities=32, grey=True))
    native, scale = matcher.compute_native(np.dstack([left] * 3), np.dstack([right] * 3))
    assert native.shape == (96, 160) and scale == 2.0
    assert abs(float(np.nanmedian(native[8:-8, 40:-8])) * scale - 8.0) < 0.3
    full = matcher.compute(left, right)
    np.testing.assert_allclose(full[::2, ::2], native * scale, equal_nan=True)


@pytest.mark.parametrize(
    "left, right, error",
    [
        (np.zeros((40, 40), np.float32), np.zeros((40, 40), np.float32), ValueError),
        (np.zeros((40, 40), np.uint8), np.zeros((40, 50), np.uint8), ValueError),
        (np.zeros((40, 40, 2), np.uint8), np.zeros((40, 40, 2), np.uint8), ValueError),
        ([[0]], [[0]], TypeError),
    ],
)
def test_bad_arrays_are_refused_clearly(left, right, error):
    with pytest.raises(error):
        compute_disparity(left, right)


def test_default_range():
    assert default_num_disparities(1282) == 256
    assert default_num_disparities(640) == 128
    assert default_num_disparities(50) == 16

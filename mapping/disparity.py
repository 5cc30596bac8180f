"""Dense disparity of a rectified stereo pair: OpenCV SGBM with border padding and a left-right check.

What each step is for (measured on the real Middlebury Aloe pair, full size, 256 disparities; see
``bench/disparity_middlebury.py``):

* plain SGBM (3-way, block 5, speckle filter) returns nothing for the left ``num_disparities`` columns,
  because it needs the whole disparity range inside the right image: 3.6 % bad (> 2 px) at 70 % density;
* padding both images on the left by ``num_disparities`` lets SGBM score the left border too, with the
  disparity range clipped by the image edge (matches falling into the padding are masked afterwards):
  2.6 % at 85 %;
* a left-right consistency check (the right image's disparity, computed on the mirrored pair, must agree
  within ``lr_tolerance_px``) removes occlusions and mismatches: 1.6 % at 83 %;
* small holes between two valid neighbours that agree within ``fill_max_step_px`` are interpolated along the
  row (a background fill of occlusions was measured too and costs more accuracy than it gains density).

Sub-pixel precision is SGBM's own (parabola fit, 1/16 px). WLS filtering (opencv-contrib) was not needed.

The mapper uses :class:`StereoMatcher` with a faster configuration (downscaled images, fewer disparities,
no left-right check): see :class:`DisparityConfig` and ``bench/mapping_speed.py``.
"""

from __future__ import annotations

import logging
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

logger = logging.getLogger(__name__)

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


class DisparityConfig(BaseModel):
    """SGBM and post-processing settings (pixels are pixels of the image SGBM sees, after ``downscale``).

    Attributes:
        num_disparities: disparity search range, px (rounded up to a multiple of 16); None picks
            ``width / 5`` (at the processed resolution) clipped to [16, 256].
        block_size: SGBM matching block side, px (odd).
        p1, p2: smoothness penalties per channel per block pixel (OpenCV's usual 8 and 32).
        uniqueness_ratio: SGBM uniqueness margin, percent.
        speckle_window_px, speckle_range_px: speckle filter (0 window disables it).
        pre_filter_cap: SGBM's x-derivative clip.
        mode: "3way" (fast), "sgbm" (5 paths), "hh" or "hh4" (8 paths, slow).
        pad_left: pad the pair on the left so the left border gets disparities.
        lr_check: run the right-image disparity and keep only pixels that agree.
        lr_tolerance_px: allowed left-right disagreement, px.
        fill_max_gap_px: longest run of invalid pixels interpolated along a row (0 disables filling).
        fill_max_step_px: the two neighbours of a filled run must agree within this, px.
        min_texture: pixels whose block has a mean absolute x-gradient (3x3 Sobel of the grey image) below
            this are invalid; without it SGBM returns a confident 0 on black, saturated or sky regions.
        downscale: integer factor the images are shrunk by before matching; :meth:`StereoMatcher.compute`
            returns the disparity at the input size (nearest-neighbour upsampling, values scaled back to input
            pixels), :meth:`StereoMatcher.compute_native` at the matched size.
        grey: match the grey image instead of the three colour channels (about half the SGBM time; used by
            the mapper, not by the accurate default).
        min_disparity_px: disparities below this (input pixels) are invalid. Zero disparity is a point at
            infinity, never a real match at a configured range (identical frames give it everywhere); 1 px is
            ``f·B`` metres away (38 m for the simulated 640 px, 0.12 m rig).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    num_disparities: int | None = Field(None, ge=1, le=1024)
    block_size: int = Field(5, ge=1, le=31)
    p1: int = Field(8, ge=0)
    p2: int = Field(32, ge=0)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_px: int = Field(100, ge=0)
    speckle_range_px: int = Field(2, ge=0)
    pre_filter_cap: int = Field(63, ge=1, le=63)
    mode: Literal["sgbm", "3way", "hh", "hh4"] = "3way"
    pad_left: bool = True
    lr_check: bool = True
    lr_tolerance_px: float = Field(1.0, gt=0.0)
    fill_max_gap_px: int = Field(16, ge=0)
    fill_max_step_px: float = Field(1.0, ge=0.0)
    min_texture: float = Field(1.0, ge=0.0)
    downscale: int = Field(1, ge=1, le=8)
    grey: bool = False
    min_disparity_px: float = Field(1.0, ge=0.0)


def _as_matchable(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"{name} must be HxW grey or HxWx3 colour, got shape {image.shape}")
    if min(image.shape[:2]) < 8:
        raise ValueError(f"{name} is too small to match: {image.shape[:2]}")
    return np.ascontiguousarray(image)


def default_num_disparities(width_px: int) -> int:
    """Disparity range picked when none is given: a fifth of the width, multiple of 16, in [16, 256]."""
    return int(np.clip(16 * int(np.ceil(width_px / 5.0 / 16.0)), 16, 256))


class StereoMatcher:
    """Reusable dense matcher (keeps the OpenCV objects between frames).

    Args:
        config: matching settings.
    """

    def __init__(self, config: DisparityConfig | None = None) -> None:
        self.config = config or DisparityConfig()
        self._sgbm: dict[int, cv2.StereoSGBM] = {}

    def _matcher(self, num_disparities: int, channels: int) -> cv2.StereoSGBM:
        key = num_disparities * 8 + channels
        if key not in self._sgbm:
            c = self.config
            area = channels * c.block_size * c.block_size
            self._sgbm[key] = cv2.StereoSGBM_create(
                minDisparity=0,
                numDisparities=num_disparities,
                blockSize=c.block_size,
                P1=c.p1 * area,
                P2=max(c.p2, c.p1 + 1) * area,
                disp12MaxDiff=-1,  # the left-right check below is exact, SGBM's own one is approximate
                preFilterCap=c.pre_filter_cap,
                uniquenessRatio=c.uniqueness_ratio,
                speckleWindowSize=c.speckle_window_px,
                speckleRange=c.speckle_range_px,
                mode=_MODES[c.mode],
            )
        return self._sgbm[key]

    def _one_side(self, left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
        pad = num_disparities if self.config.pad_left else 0
        if pad:
            left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        channels = 1 if left.ndim == 2 else left.shape[2]
        raw = self._matcher(num_disparities, channels).compute(left, right)[:, pad:]
        disparity = raw.astype(np.float32) * (1.0 / 16.0)
        disparity[raw < 0] = np.nan  # SGBM marks invalid pixels with (minDisparity - 1) * 16
        if pad:
            # A match that lands in the padding has no real correspondence.
            columns = np.arange(disparity.shape[1], dtype=np.float32)
            disparity[columns[None, :] - disparity < -0.5] = np.nan
        return disparity

    def compute(self, left: np.ndarray, right: np.ndarray, num_disparities: int | None = None) -> np.ndarray:
        """Disparity of the left image at the input size.

        Args:
            left, right: rectified pair, uint8, HxW grey or HxWx3 (any channel order, the same for both).
            num_disparities: overrides the configured range, in input-image pixels.

        Returns:
            float32 (H, W) disparity in input pixels, NaN where invalid.

        Raises:
            ValueError, TypeError: the images are not uint8 arrays of one shape.
        """
        height, width = np.shape(left)[:2]
        disparity, scale = self.compute_native(left, right, num_disparities)
        if scale != 1.0:
            disparity = cv2.resize(disparity, (width, height), interpolation=cv2.INTER_NEAREST)
            disparity *= scale
        return disparity

    def compute_native(
        self, left: np.ndarray, right: np.ndarray, num_disparities: int | None = None
    ) -> tuple[np.ndarray, float]:
        """Disparity of the left image at the matched (downscaled) size, without upsampling.

        Args:
            left, right: as for :meth:`compute`.
            num_disparities: as for :meth:`compute`, in input-image pixels.

        Returns:
            (disparity, scale): float32 disparity in pixels of the matched image (NaN invalid), and the input
            width over the matched width (multiply a disparity by it to get input pixels).

        Raises:
            ValueError, TypeError: the images are not uint8 arrays of one shape.
        """
        left = _as_matchable(left, "left")
        right = _as_matchable(right, "right")
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape} and right {right.shape} differ in shape")
        c = self.config
        height, width = left.shape[:2]
        if c.downscale > 1:
            size = (max(8, width // c.downscale), max(8, height // c.downscale))
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        if c.grey and left.ndim == 3:
            left = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
            right = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        scale = float(width) / left.shape[1]
        wanted = num_disparities if num_disparities is not None else c.num_disparities
        if wanted is None:
            n = default_num_disparities(left.shape[1])
        else:
            n = max(16, 16 * int(np.ceil(int(wanted) / c.downscale / 16.0)))
        disparity = self._one_side(left, right, n)
        if c.lr_check:
            mirrored = self._one_side(right[:, ::-1].copy(), left[:, ::-1].copy(), n)[:, ::-1]
            disparity = left_right_check(disparity, mirrored, c.lr_tolerance_px)
        if c.min_texture > 0:
            disparity[texture_strength(left, c.block_size) < c.min_texture] = np.nan
        if c.min_disparity_px > 0:
            with np.errstate(invalid="ignore"):
                disparity[disparity < c.min_disparity_px / scale] = np.nan
        if c.fill_max_gap_px > 0:
            disparity = fill_small_gaps(disparity, c.fill_max_gap_px, c.fill_max_step_px)
        return disparity, scale


def texture_strength(image: np.ndarray, block_size: int) -> np.ndarray:
    """Mean absolute horizontal gradient (3x3 Sobel, grey levels) over a ``block_size`` square, float32."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    gradient = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3))
    return cv2.boxFilter(gradient, -1, (block_size, block_size))


def left_right_check(
    disparity_left: np.ndarray, disparity_right: np.ndarray, tolerance_px: float
) -> np.ndarray:
    """Keeps left disparities whose match in the right image maps back within ``tolerance_px``.

    Args:
        disparity_left: (H, W) disparity of the left image, NaN invalid (left pixel x matches right x - d).
        disparity_right: (H, W) disparity of the right image (right pixel x matches left x + d).
        tolerance_px: allowed disagreement, px.

    Returns:
        A copy of ``disparity_left`` with inconsistent pixels set to NaN.
    """
    height, width = disparity_left.shape
    finite = np.isfinite(disparity_left)
    columns = np.broadcast_to(np.arange(width), (height, width))
    x_right = np.rint(columns - np.where(finite, disparity_left, 0.0)).astype(np.int32)
    inside = finite & (x_right >= 0) & (x_right < width)
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    back = np.full_like(disparity_left, np.nan)
    back[inside] = disparity_right[rows[inside], x_right[inside]]
    with np.errstate(invalid="ignore"):
        good = inside & (np.abs(back - disparity_left) <= tolerance_px)
    return np.where(good, disparity_left, np.float32(np.nan)).astype(np.float32)


def fill_small_gaps(disparity: np.ndarray, max_gap_px: int, max_step_px: float) -> np.ndarray:
    """Interpolates runs of at most ``max_gap_px`` invalid pixels along each row when both ends agree.

    Runs touching the image border, and runs whose two valid neighbours differ by more than ``max_step_px``
    (a depth edge, where the hole is most likely an occlusion), stay invalid.
    """
    height, width = disparity.shape
    valid = np.isfinite(disparity)
    columns = np.arange(width)
    left_index = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    right_index = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    hole = ~valid & (left_index >= 0) & (right_index < width) & (right_index - left_index - 1 <= max_gap_px)
    if not hole.any():
        return disparity
    rows, cols = np.nonzero(hole)
    li, ri = left_index[rows, cols], right_index[rows, cols]
    d_left, d_right = disparity[rows, li], disparity[rows, ri]
    agree = np.abs(d_left - d_right) <= max_step_px
    weight = (cols - li) / (ri - li)
    out = disparity.copy()
    out[rows[agree], cols[agree]] = (d_left + (d_right - d_left) * weight)[agree]
    return out


_DEFAULT_MATCHER: StereoMatcher | None = None


def compute_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int | None = None) -> np.ndarray:
    """Disparity of the left image of a rectified pair (the stable outside interface).

    Args:
        left, right: rectified pair as uint8 numpy arrays, HxW grey or HxWx3 (BGR or RGB, the same for both).
        num_disparities: search range in pixels (rounded up to a multiple of 16); None picks a fifth of the
            width, clipped to [16, 256].

    Returns:
        float32 (H, W) disparity in pixels of the left image, NaN where invalid (occluded, textureless,
        inconsistent between left and right, or out of range). Black, saturated or otherwise textureless
        images come back all NaN; so do identical images (zero disparity is a point at infinity, and
        disparities below 1 px are refused as such).
    """
    global _DEFAULT_MATCHER
    if _DEFAULT_MATCHER is None:
        _DEFAULT_MATCHER = StereoMatcher(DisparityConfig())
    return _DEFAULT_MATCHER.compute(left, right, num_disparities)

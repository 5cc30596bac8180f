"""The specimen's own pixels inside its box: a colour mask, their robust centre, their stereo depth.

A detector box holds the specimen and some background: ground in front of and behind a small specimen,
which at a 0.12 m baseline dominates the box's mean disparity. :func:`specimen_mask` keeps the pixels whose
colour stands out from a ring of background just outside the box (Mahalanobis distance in RGB to the ring's
colours); their median is the specimen's centre and, in :func:`stereo_depth_at_box`, only their disparities
count. A box whose ring is not background-like (the box is cut by the image edge, the ring holds as many
colours as the box) falls back to the inner half of the box.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

RING_PX = 3
MASK_SIGMA = 3.0  # a pixel is the specimen's when its colour lies this many ring-sigmas from the ring's
MIN_MASK_FRACTION = 0.08


def _inner_half(h: int, w: int) -> np.ndarray:
    mask = np.zeros((h, w), bool)
    mask[h // 4 : h - h // 4 + (h < 4), w // 4 : w - w // 4 + (w < 4)] = True
    return mask


def specimen_mask(image_rgb: np.ndarray, box_xyxy: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """Pixels of the box (a bool mask of the box's size, and its top-left corner) that are the specimen's.

    Falls back to the inner half of the box when the background ring cannot be read or the mask would be
    nearly empty or nearly full.
    """
    h, w = image_rgb.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box_xyxy)
    x0, x1, y0, y1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    bh, bw = max(1, y1 - y0), max(1, x1 - x0)
    fallback = _inner_half(bh, bw), (x0, y0)
    ra, rb, rc, rd = x0 - RING_PX, y0 - RING_PX, x1 + RING_PX, y1 + RING_PX
    if ra < 0 or rb < 0 or rc > w or rd > h or bw < 3 or bh < 3:
        return fallback
    outer = image_rgb[rb:rd, ra:rc].reshape(-1, 3).astype(np.float64)
    ring_mask = np.ones((rd - rb, rc - ra), bool)
    ring_mask[RING_PX:-RING_PX, RING_PX:-RING_PX] = False
    ring = outer[ring_mask.ravel()]
    mean = ring.mean(0)
    covariance = np.cov(ring.T) + np.eye(3) * 4.0  # a floor: flat rendered ground has almost no spread
    box = image_rgb[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64) - mean
    distance2 = np.einsum("ni,ij,nj->n", box, np.linalg.inv(covariance), box)
    mask = (distance2 > MASK_SIGMA**2).reshape(bh, bw)
    if not MIN_MASK_FRACTION <= mask.mean() <= 1.0 - MIN_MASK_FRACTION:
        return fallback
    return mask, (x0, y0)


def specimen_centre_px(mask: np.ndarray, corner: tuple[int, int]) -> np.ndarray:
    """Median (u, v) of a :func:`specimen_mask` (frame pixels; OpenCV: pixel centres at integers)."""
    x0, y0 = corner
    rows, cols = np.nonzero(mask)
    return np.array([x0 + float(np.median(cols)), y0 + float(np.median(rows))])


def stereo_depth_at_box(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    box_xyxy: np.ndarray,
    fx_px: float,
    baseline_m: float,
    max_disparity_px: int = 64,
    mask: np.ndarray | None = None,
) -> tuple[float, float] | None:
    """Depth (m) of the specimen's pixels in a box, by SGBM on a strip around it; with its disparity spread.

    Args:
        mask: the specimen's pixels in the box (as :func:`specimen_mask` gives, box-sized); None: the inner
            half of the box.

    Returns:
        (depth_m, disparity_mad_px), or None when too few of those pixels get a disparity.
    """
    h, w = left_rgb.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box_xyxy)
    x0, x1, y0, y1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    num = int(math.ceil(max_disparity_px / 16) * 16)
    block = 5
    ya, yb = max(0, y0 - block), min(h, y1 + block)
    xa, xb = max(0, x0 - num - block), min(w, x1 + block)
    if xb - xa - num <= block // 2:
        # A box at the image's left edge: no column of it has ``num`` pixels of search range to its left
        # (SGBM refuses such a strip); without depth the individual rests on its rays.
        return None
    grey = [
        cv2.cvtColor(np.ascontiguousarray(im[ya:yb, xa:xb]), cv2.COLOR_RGB2GRAY)
        for im in (left_rgb, right_rgb)
    ]
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        uniquenessRatio=5,
        disp12MaxDiff=1,
    )
    disparity = sgbm.compute(grey[0], grey[1]).astype(np.float32) / 16.0
    in_box = disparity[y0 - ya : y1 - ya, x0 - xa : x1 - xa]
    if mask is None or mask.shape != in_box.shape:
        mask = _inner_half(*in_box.shape)
    # Columns closer than ``num`` to the strip's left edge have no disparity: SGBM leaves them at -1.
    valid = in_box[mask & (in_box > 0.1)]
    if len(valid) < 4:
        return None
    d = float(np.median(valid))
    mad = float(np.median(np.abs(valid - d)))
    return fx_px * baseline_m / d, mad

"""Dense disparity on the real Middlebury Aloe pair (full size, 256 disparities) against its ground truth.

Prints the percentage of returned pixels off by more than 2 px and the percentage of ground-truth pixels that
got a disparity, for plain OpenCV SGBM (the issue's baseline) and for ``mapping.disparity.compute_disparity``.

    .venv/bin/python bench/disparity_middlebury.py
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from mapping.disparity import compute_disparity
from mapping.paths import shared_data_dir


def score(disparity: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """(bad % of returned pixels with |error| > 2 px, density % of known pixels, median |error| px)."""
    known = truth > 0
    returned = known & np.isfinite(disparity)
    error = np.abs(disparity[returned] - truth[returned])
    return 100.0 * (error > 2.0).mean(), 100.0 * returned.sum() / known.sum(), float(np.median(error))


def plain_sgbm(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    block = 5
    sgbm = cv2.StereoSGBM_create(
        0,
        256,
        block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = sgbm.compute(left, right)
    return np.where(raw < 0, np.nan, raw / 16.0).astype(np.float32)


def main() -> None:
    folder = shared_data_dir() / "middlebury-aloe"
    left = cv2.imread(str(folder / "aloeL.jpg"))
    right = cv2.imread(str(folder / "aloeR.jpg"))
    truth = cv2.imread(str(folder / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    for name, fn in [("plain SGBM 3-way", plain_sgbm), ("compute_disparity", compute_disparity)]:
        start = time.perf_counter()
        disparity = fn(left, right) if fn is plain_sgbm else fn(left, right, 256)
        elapsed = time.perf_counter() - start
        bad, density, median = score(disparity, truth)
        print(
            f"{name:20s} bad>2px {bad:5.2f} %   density {density:5.1f} %   median |err| {median:.2f} px"
            f"   {elapsed:.2f} s ({left.shape[1]}x{left.shape[0]})"
        )


if __name__ == "__main__":
    main()

"""Photos of an individual: crops around its box, scored by sharpness, size and centring; the thumbnail.

A reviewer wants the specimen large, sharp, whole and near the middle of the frame: the quality of a crop
is the detector score times a size term (saturating at 48 x 48 px), a sharpness term (variance of the
Laplacian, saturating), a centring term (1 at the image centre, 0.5 at its corner) and a penalty for a box
cut by the image edge (the specimen is probably not whole).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

CROP_MARGIN = 0.25  # of the box on each side
JPEG_QUALITY = 90
SHARPNESS_HALF = 60.0  # variance of the Laplacian (grey levels^2) at which the sharpness term is 0.5
EDGE_PENALTY = 0.3


@dataclass(slots=True)
class Photo:
    """A crop of an individual: quality (higher is better), mission time (ns), JPEG bytes, and the detector's
    box in the crop as ``[x0, y0, x1, y1]`` fractions of its width and height (what a reviewer sees drawn)."""

    quality: float
    t_ns: int
    jpeg: bytes
    box: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)


def touches_edge(box_xyxy: np.ndarray, width_px: int, height_px: int) -> bool:
    """True when the box reaches within 2 px of the image border (the specimen may be cut)."""
    x0, y0, x1, y1 = box_xyxy
    return x0 <= 1 or y0 <= 1 or x1 >= width_px - 2 or y1 >= height_px - 2


def crop_photo(image_rgb: np.ndarray, box_xyxy: np.ndarray, score: float, t_ns: int) -> Photo | None:
    """The crop around a box (with a quarter box of margin) as a JPEG, with its quality; None if empty."""
    h, w = image_rgb.shape[:2]
    x0, y0, x1, y1 = box_xyxy
    bw, bh = x1 - x0, y1 - y0
    cx0, cy0 = int(max(0, x0 - CROP_MARGIN * bw)), int(max(0, y0 - CROP_MARGIN * bh))
    cx1, cy1 = int(min(w, x1 + CROP_MARGIN * bw)) + 1, int(min(h, y1 + CROP_MARGIN * bh)) + 1
    if cx1 - cx0 < 2 or cy1 - cy0 < 2:
        return None
    crop_bgr = np.ascontiguousarray(image_rgb[cy0:cy1, cx0:cx1, ::-1])
    grey = cv2.cvtColor(crop_bgr, cv2.COLOR_BGR2GRAY)
    sharpness = float(cv2.Laplacian(grey, cv2.CV_32F).var())
    size = min(1.0, max(bw, 0.0) * max(bh, 0.0) / 48.0**2)
    centre_offset = math.hypot((x0 + x1) / 2 / w - 0.5, (y0 + y1) / 2 / h - 0.5) / math.hypot(0.5, 0.5)
    quality = (
        float(score)
        * size
        * (sharpness / (sharpness + SHARPNESS_HALF))
        * (1.0 - 0.5 * centre_offset)
        * (EDGE_PENALTY if touches_edge(box_xyxy, w, h) else 1.0)
    )
    ok, jpg = cv2.imencode(".jpg", crop_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    crop_w, crop_h = cx1 - cx0, cy1 - cy0
    box = tuple(
        round(min(max(v, 0.0), 1.0), 3)
        for v in ((x0 - cx0) / crop_w, (y0 - cy0) / crop_h, (x1 - cx0) / crop_w, (y1 - cy0) / crop_h)
    )
    return Photo(quality, int(t_ns), jpg.tobytes(), box) if ok else None


def thumbnail(jpeg: bytes, size_px: int) -> bytes:
    """The photo shrunk to fit ``size_px`` on its longer side (never enlarged), as a JPEG."""
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    scale = size_px / max(image.shape[:2])
    if scale < 1.0:
        image = cv2.resize(
            image,
            (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))),
            interpolation=cv2.INTER_AREA,
        )
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()

"""Feature detection, KLT tracking and left-right matching on rectified stereo images (OpenCV).

Image coordinates are pixels (u right, v down) of the rectified images; points are float32 arrays (N, 2).
"""

from __future__ import annotations

import cv2
import numpy as np

_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)


def to_grey(image: np.ndarray) -> np.ndarray:
    """A uint8 grey copy-free view of a grey, RGB or 16-bit image (16-bit scaled down by 256)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"images must be uint8 or uint16, got {image.dtype}")
    if image.ndim == 3:
        code = cv2.COLOR_RGBA2GRAY if image.shape[2] == 4 else cv2.COLOR_RGB2GRAY
        image = cv2.cvtColor(image, code)
    return np.ascontiguousarray(image)


def image_is_usable(grey: np.ndarray, min_std: float = 3.0) -> bool:
    """False for black, saturated or flat images (intensity standard deviation below ``min_std``)."""
    _, std = cv2.meanStdDev(np.ascontiguousarray(grey[::4, ::4]))
    return bool(std[0, 0] >= min_std)


def detect_features(
    grey: np.ndarray,
    existing_px: np.ndarray,
    cell_px: int,
    per_cell: int,
    fast_threshold: int,
    border_px: int = 12,
) -> np.ndarray:
    """FAST corners spread over a grid: up to ``per_cell`` of the strongest per cell, counting existing ones.

    Args:
        grey: uint8 image.
        existing_px: (M, 2) points already tracked; their cells get fewer new corners.
        cell_px: grid cell side, pixels.
        per_cell: target number of points per cell.
        fast_threshold: FAST intensity threshold.
        border_px: corners closer than this to the edge are dropped.

    Returns:
        (N, 2) float32 new corner positions.
    """
    height, width = grey.shape
    detector = cv2.FastFeatureDetector_create(threshold=fast_threshold, nonmaxSuppression=True)
    keypoints = detector.detect(grey)
    if not keypoints:
        return np.zeros((0, 2), np.float32)
    points = cv2.KeyPoint_convert(keypoints).reshape(-1, 2).astype(np.float32)
    response = np.array([kp.response for kp in keypoints], np.float32)
    inside = (
        (points[:, 0] >= border_px) & (points[:, 0] < width - border_px)
        & (points[:, 1] >= border_px) & (points[:, 1] < height - border_px)
    )  # fmt: skip
    points, response = points[inside], response[inside]
    if points.shape[0] == 0:
        return points.reshape(0, 2)
    cols = (width + cell_px - 1) // cell_px
    cell = (points[:, 1] // cell_px).astype(np.int64) * cols + (points[:, 0] // cell_px).astype(np.int64)
    budget = np.full((height // cell_px + 1) * cols, per_cell, dtype=np.int64)
    if existing_px.shape[0]:
        e = np.clip(existing_px, 0, [width - 1, height - 1]).astype(np.int64)
        used = np.bincount((e[:, 1] // cell_px) * cols + e[:, 0] // cell_px, minlength=budget.size)
        budget = budget - used[: budget.size]
    # By cell, strongest first within a cell (ties in detection order); then the rank within the cell.
    order = np.lexsort((-response, cell))
    sorted_cells = cell[order]
    first = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.arange(sorted_cells.size) - first
    keep = order[rank < budget[sorted_cells]]
    new = points[keep]
    if existing_px.shape[0] and new.shape[0]:
        # Avoid duplicating a tracked point: drop corners within 3 px of one (rounded-grid lookup, one int64
        # key per 3 px grid square).
        def grid_key(px: np.ndarray) -> np.ndarray:
            square = np.round(px / 3.0).astype(np.int64)
            return square[:, 0] * (1 << 32) + square[:, 1]

        new = new[~np.isin(grid_key(new), grid_key(existing_px))]
    return new.reshape(-1, 2).astype(np.float32)


def track_klt(
    image_from: np.ndarray,
    image_to: np.ndarray,
    points_px: np.ndarray,
    window_px: int,
    levels: int,
    fb_max_px: float,
    predicted_px: np.ndarray | None = None,
    backward_check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Tracks points with pyramidal Lucas-Kanade and a forward-backward consistency check.

    Args:
        image_from, image_to: uint8 grey images (OpenCV builds the pyramids).
        points_px: (N, 2) float32 points in the first image.
        window_px, levels: LK window side and pyramid levels.
        fb_max_px: a track is kept when tracking it back lands within this distance of where it started.
        predicted_px: optional (N, 2) initial guesses in the second image (motion prediction).
        backward_check: track back and check; without it (half the cost) only LK's status and the image
            bounds select the good tracks, and outliers are left to the caller's geometric checks.

    Returns:
        (tracked (N, 2) float32, good (N,) bool).
    """
    n = points_px.shape[0]
    if n == 0:
        return points_px.reshape(0, 2), np.zeros(0, bool)
    p0 = np.ascontiguousarray(points_px, dtype=np.float32).reshape(-1, 1, 2)
    flags = 0
    guess = None
    if predicted_px is not None:
        guess = np.ascontiguousarray(predicted_px, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        image_from, image_to, p0, guess, winSize=(window_px, window_px), maxLevel=levels,
        criteria=_LK_CRITERIA, flags=flags,
    )  # fmt: skip
    good = status.reshape(-1) == 1
    if backward_check:
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(
            image_to, image_from, p1, p0.copy(), winSize=(window_px, window_px), maxLevel=levels,
            criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )  # fmt: skip
        fb = np.linalg.norm(back.reshape(-1, 2) - points_px, axis=1)
        good &= (status_back.reshape(-1) == 1) & (fb < fb_max_px)
    p1 = p1.reshape(-1, 2)
    height, width = image_to.shape[:2]
    good &= (p1[:, 0] >= 0) & (p1[:, 0] <= width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= height - 1)
    return p1, good


def match_stereo(
    image_left: np.ndarray,
    image_right: np.ndarray,
    points_left_px: np.ndarray,
    disparity_guess_px: np.ndarray,
    window_px: int,
    levels: int,
    max_row_error_px: float,
    fb_max_px: float,
    min_disparity_px: float,
    max_disparity_px: float,
    backward_check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Finds each left point in the rectified right image by KLT seeded on its row.

    The match must stay on the same row (``|v_right - v_left| <= max_row_error_px``), track back to the
    left point (when ``backward_check``), and have a disparity ``u_left - u_right`` within [min, max].

    Returns:
        (disparity (N,) float32 pixels, good (N,) bool).
    """
    guess = points_left_px.copy()
    guess[:, 0] -= disparity_guess_px
    right, good = track_klt(
        image_left,
        image_right,
        points_left_px,
        window_px,
        levels,
        fb_max_px,
        predicted_px=guess,
        backward_check=backward_check,
    )
    disparity = points_left_px[:, 0] - right[:, 0]
    good &= np.abs(right[:, 1] - points_left_px[:, 1]) <= max_row_error_px
    good &= (disparity >= min_disparity_px) & (disparity <= max_disparity_px)
    return disparity.astype(np.float32), good


def refine_disparity_ncc(
    image_left: np.ndarray,
    image_right: np.ndarray,
    points_left_px: np.ndarray,
    disparity_px: np.ndarray,
    half_window_px: int = 5,
    search_px: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Refines disparities by a row-constrained zero-mean NCC search with a parabola sub-pixel fit.

    KLT's left-right matches on real rectified pairs (KITTI) come out ~0.1 px short of the disparity the
    temporal tracks imply, which stretches the VO path by ~0.7 %; a zero-mean normalised correlation on the
    rectified row (insensitive to the cameras' gain and offset) removes most of it. Each point's
    ``(2 h + 1)^2`` left patch, centred on its nearest pixel, is compared with right patches at the integer
    disparities within ``search_px`` of the given one; the best score and its two neighbours give the
    sub-pixel disparity. Vectorised over the points (one numpy gather, no per-point loop).

    Args:
        image_left, image_right: uint8 rectified grey images.
        points_left_px: (N, 2) left points.
        disparity_px: (N,) initial disparities (e.g. from KLT).
        half_window_px: patch half side ``h``, pixels.
        search_px: integer search radius around the initial disparity, pixels.

    Returns:
        (disparity (N,) float32 pixels, score (N,) float32 NCC of the best match in [-1, 1]; -1 where the
        best match sits on the edge of the search range or the patch is flat).
    """
    n = points_left_px.shape[0]
    if n == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    height, width = image_left.shape
    h, s = half_window_px, search_px
    u = np.round(points_left_px[:, 0]).astype(np.int64)
    v = np.round(points_left_px[:, 1]).astype(np.int64)
    # Disparity of the nearest-pixel patch: the disparity field is locally constant over a sub-pixel shift.
    d_int = np.round(disparity_px).astype(np.int64)
    offsets = np.arange(-h, h + 1)
    rows = np.clip(v[:, None] + offsets, 0, height - 1)  # (N, P)
    cols_left = np.clip(u[:, None] + offsets, 0, width - 1)
    strip = np.arange(-h - s, h + s + 1)  # right columns around u - d_int covering every candidate
    cols_right = np.clip((u - d_int)[:, None] + strip, 0, width - 1)  # (N, P + 2 s)
    left = image_left[rows[:, :, None], cols_left[:, None, :]].astype(np.float32)  # (N, P, P)
    right = image_right[rows[:, :, None], cols_right[:, None, :]].astype(np.float32)  # (N, P, P + 2 s)
    size, count = 2 * h + 1, 2 * s + 1
    left -= left.mean(axis=(1, 2), keepdims=True)
    left_norm = np.sqrt(np.einsum("npq,npq->n", left, left))
    # Window sums and sums of squares of the right strip from cumulative column sums; candidate k is the
    # window starting at strip column k, i.e. disparity d_int + s - k.
    zero = np.zeros((n, 1), np.float32)
    col_sum = np.concatenate([zero, np.cumsum(right.sum(axis=1), axis=1)], axis=1)
    col_sq = np.concatenate([zero, np.cumsum(np.einsum("npq,npq->nq", right, right), axis=1)], axis=1)
    win_sum = col_sum[:, size : size + count] - col_sum[:, :count]
    win_sq = col_sq[:, size : size + count] - col_sq[:, :count]
    flat_left = left.reshape(n, -1)
    cross = np.stack(
        [np.einsum("ni,ni->n", flat_left, right[:, :, k : k + size].reshape(n, -1)) for k in range(count)],
        axis=1,
    )
    var = np.maximum(win_sq - win_sum * win_sum / (size * size), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        score = cross / (left_norm[:, None] * np.sqrt(var))
    score = np.where(np.isfinite(score), score, -1.0)
    best = score.argmax(axis=1)
    index = np.arange(n)
    interior = (best > 0) & (best < 2 * s)
    b = np.clip(best, 1, 2 * s - 1)
    s0, s1, s2 = score[index, b - 1], score[index, b], score[index, b + 1]
    curvature = s0 - 2.0 * s1 + s2
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curvature < -1e-9, 0.5 * (s0 - s2) / curvature, 0.0)
    # Index k <-> disparity d_int + s - k, so a sub-pixel step +delta in k is -delta in disparity.
    disparity = (d_int + s - b).astype(np.float64) - delta
    best_score = np.where(interior, s1, -1.0)
    return disparity.astype(np.float32), best_score.astype(np.float32)


def triangulate_rectified(
    points_px: np.ndarray,
    disparity_px: np.ndarray,
    K: np.ndarray,
    baseline_m: float,
) -> np.ndarray:
    """3D points (N, 3) in the rectified cam0 optical frame: ``z = fx * B / d``, metres (K: 3x3)."""
    z = K[0, 0] * baseline_m / disparity_px.astype(np.float64)
    x = (points_px[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (points_px[:, 1] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1)

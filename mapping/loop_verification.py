"""Geometric verification of a loop candidate: stereo PnP + RANSAC, then checks that favour precision.

A forest repeats itself, so a bag-of-words candidate is accepted only when the candidate keyframe's stereo
3-D points, matched by descriptor to the query's keypoints, give a pose with many RANSAC inliers, a high
inlier ratio, a small and consistent reprojection error after refinement, inliers spread over the image, and a
plausible relative motion. Everything else is refused with a reason, logged; bad input never reaches OpenCV.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from mapping.frames import invert_transform, make_transform, so3_exp, so3_log
from mapping.place_features import PlaceFeatures

log = logging.getLogger(__name__)

_JACOBIAN_STEP = 1e-6


@dataclass(frozen=True, slots=True)
class VerificationConfig:
    """Thresholds of :func:`verify_loop`; the defaults lean to refusing.

    Attributes:
        max_hamming: largest descriptor distance of a match, bits.
        ratio: Lowe's ratio between a match and the second best.
        ransac_threshold_px: RANSAC inlier reprojection error, pixels.
        ransac_iterations: RANSAC iterations.
        min_inliers: inliers after refinement at least.
        min_inlier_ratio: inliers / descriptor matches at least.
        max_rms_px: RMS reprojection error of the inliers after refinement at most, pixels.
        min_spread_px: standard deviation of the inliers' query pixels along u and along v at least, pixels
            (a cluster on one tree trunk is not a place).
        max_translation_m: distance between the two cameras at most, metres.
        max_rotation_deg: rotation between the two cameras at most, degrees.
    """

    max_hamming: int = 50
    ratio: float = 0.8
    ransac_threshold_px: float = 2.0
    ransac_iterations: int = 300
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3
    max_rms_px: float = 1.2
    min_spread_px: float = 20.0
    max_translation_m: float = 10.0
    max_rotation_deg: float = 60.0


@dataclass(frozen=True, slots=True)
class LoopVerification:
    """The outcome of verifying one candidate.

    Attributes:
        accepted: the candidate is a loop.
        reason: why it was refused, or "accepted".
        T_candidate_query: 4x4 pose of the query camera in the candidate camera's frame (rectified cam0
            optical frames), metres; None when refused before a pose was found.
        covariance: 6x6 covariance of ``T_candidate_query`` in gtsam's Pose3 tangent order (rotation rad,
            translation m), a right perturbation in the query camera frame: ready for a gtsam
            ``BetweenFactorPose3``; from the inliers' reprojection residuals only (the candidate's depth
            errors are not modelled, so treat it as optimistic). None when no pose was found.
        num_matches: descriptor matches to candidate points with depth.
        num_inliers: inliers after refinement.
        rms_px: RMS reprojection error of the inliers, pixels (NaN without a pose).
    """

    accepted: bool
    reason: str
    T_candidate_query: np.ndarray | None = None
    covariance: np.ndarray | None = None
    num_matches: int = 0
    num_inliers: int = 0
    rms_px: float = float("nan")


def _check_input(
    query: PlaceFeatures, candidate: PlaceFeatures, K: np.ndarray, min_points: int
) -> str | None:
    """The reason the input cannot be verified, or None."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        return "bad camera matrix"
    for name, features in (("query", query), ("candidate", candidate)):
        d = np.asarray(features.descriptors)
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
            return f"{name} descriptors are not (N, 32) uint8"
        if len(d) != len(features.keypoints_px) or len(d) != len(features.points_cam_m):
            return f"{name} keypoints, descriptors and points differ in length"
        if len(d) < min_points:
            return f"{name} has {len(d)} features (< {min_points})"
    if not np.isfinite(query.keypoints_px).all():
        return "query keypoints are not finite"
    depth_count = int((candidate.has_depth & (candidate.points_cam_m[:, 2] > 0)).sum())
    if depth_count < min_points:
        return f"candidate has {depth_count} points with stereo depth (< {min_points})"
    return None


def _match(
    query: PlaceFeatures, candidate: PlaceFeatures, config: VerificationConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(query indices, candidate indices) of unique descriptor matches to candidate points with depth."""
    with_depth = np.flatnonzero(candidate.has_depth & (candidate.points_cam_m[:, 2] > 0))
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    pairs = matcher.knnMatch(np.ascontiguousarray(query.descriptors), candidate.descriptors[with_depth], k=2)
    best: dict[int, tuple[int, float]] = {}
    for pair in pairs:
        if not pair or pair[0].distance > config.max_hamming:
            continue
        if len(pair) == 2 and pair[0].distance > config.ratio * pair[1].distance:
            continue
        # One candidate point explains one query keypoint: keep the closest when several claim it.
        train, distance = pair[0].trainIdx, pair[0].distance
        if train not in best or distance < best[train][1]:
            best[train] = (pair[0].queryIdx, distance)
    query_index = np.array([q for q, _ in best.values()], dtype=np.int64)
    candidate_index = with_depth[np.array(list(best.keys()), dtype=np.int64)]
    return query_index, candidate_index


def _residuals(
    T_query_candidate: np.ndarray, points_m: np.ndarray, pixels: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """(N, 2) reprojection residuals, pixels, of candidate-frame points seen by the query camera."""
    p = points_m @ T_query_candidate[:3, :3].T + T_query_candidate[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = np.stack([p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], np.ones(len(p))], axis=1) @ K.T
    residual = projected[:, :2] - pixels
    residual[p[:, 2] <= 0.0] = np.inf
    return residual


def _covariance(
    T_candidate_query: np.ndarray, points_m: np.ndarray, pixels: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Gauss-Newton covariance ``s^2 (J^T J)^-1`` of a right perturbation [rotation, translation]."""
    base = _residuals(invert_transform(T_candidate_query), points_m, pixels, K).ravel()
    jacobian = np.empty((len(base), 6))
    for axis in range(6):
        xi = np.zeros(6)
        xi[axis] = _JACOBIAN_STEP
        perturbed = T_candidate_query @ make_transform(so3_exp(xi[:3]), xi[3:])
        shifted = _residuals(invert_transform(perturbed), points_m, pixels, K).ravel()
        jacobian[:, axis] = (shifted - base) / _JACOBIAN_STEP
    sigma2 = float(base @ base) / max(len(base) - 6, 1)
    return sigma2 * np.linalg.inv(jacobian.T @ jacobian)


def _solve_pnp(
    points_m: np.ndarray, pixels: np.ndarray, K: np.ndarray, config: VerificationConfig
) -> tuple[np.ndarray, np.ndarray] | str:
    """(T_query_candidate after LM refinement on the RANSAC inliers, inlier mask), or a refusal reason."""
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points_m, pixels, K, None,
            iterationsCount=config.ransac_iterations, reprojectionError=config.ransac_threshold_px,
            confidence=0.999, flags=cv2.SOLVEPNP_AP3P,
        )  # fmt: skip
    except cv2.error as error:
        return f"PnP failed: {error.err}"
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        return f"PnP RANSAC found {0 if inliers is None else len(inliers)} inliers (< {config.min_inliers})"
    inliers = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(points_m[inliers], pixels[inliers], K, None, rvec, tvec)
    T_query_candidate = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    error = np.linalg.norm(_residuals(T_query_candidate, points_m, pixels, K), axis=1)
    return T_query_candidate, error <= config.ransac_threshold_px


def _refuse(reason: str, **fields) -> LoopVerification:
    log.info("loop candidate refused: %s", reason)
    return LoopVerification(False, reason, **fields)


def verify_loop(
    query: PlaceFeatures,
    candidate: PlaceFeatures,
    K: np.ndarray,
    config: VerificationConfig = VerificationConfig(),  # noqa: B008 - frozen, so one shared default is safe
) -> LoopVerification:
    """Verifies that a query image sees the candidate keyframe's place, and measures their relative pose.

    Args:
        query: the query image's features (only keypoints and descriptors are used).
        candidate: the candidate keyframe's features with stereo points (rectified cam0 frame).
        K: 3x3 camera matrix of the rectified cam0 both were taken with, pixels.
        config: thresholds.

    Returns:
        The :class:`LoopVerification`; refusals carry their reason (also logged at INFO).
    """
    reason = _check_input(query, candidate, K, config.min_inliers)
    if reason is not None:
        return _refuse(reason)
    K = np.asarray(K, dtype=np.float64)
    query_index, candidate_index = _match(query, candidate, config)
    num_matches = len(query_index)
    if num_matches < config.min_inliers:
        return _refuse(f"{num_matches} descriptor matches (< {config.min_inliers})", num_matches=num_matches)
    points = np.ascontiguousarray(candidate.points_cam_m[candidate_index])
    pixels = np.ascontiguousarray(query.keypoints_px[query_index])
    solved = _solve_pnp(points, pixels, K, config)
    if isinstance(solved, str):
        return _refuse(solved, num_matches=num_matches)
    T_query_candidate, inliers = solved
    T_candidate_query = invert_transform(T_query_candidate)
    residual = _residuals(T_query_candidate, points[inliers], pixels[inliers], K)
    fields = dict(
        T_candidate_query=T_candidate_query,
        covariance=_covariance(T_candidate_query, points[inliers], pixels[inliers], K),
        num_matches=num_matches,
        num_inliers=int(inliers.sum()),
        rms_px=float(np.sqrt(np.mean(residual**2))) if inliers.any() else float("nan"),
    )
    reason = _check_solution(T_candidate_query, pixels[inliers], num_matches, fields["rms_px"], config)
    if reason is not None:
        return _refuse(reason, **fields)
    return LoopVerification(True, "accepted", **fields)


def _check_solution(
    T_candidate_query: np.ndarray,
    inlier_px: np.ndarray,
    num_matches: int,
    rms_px: float,
    config: VerificationConfig,
) -> str | None:
    """The reason a refined pose is not trusted as a loop, or None."""
    num_inliers = len(inlier_px)
    if num_inliers < config.min_inliers:
        return f"{num_inliers} inliers after refinement (< {config.min_inliers})"
    if num_inliers < config.min_inlier_ratio * num_matches:
        return f"inlier ratio {num_inliers / num_matches:.2f} (< {config.min_inlier_ratio})"
    if not rms_px <= config.max_rms_px:
        return f"inlier reprojection RMS {rms_px:.2f} px (> {config.max_rms_px})"
    spread = inlier_px.std(axis=0).min()
    if spread < config.min_spread_px:
        return f"inliers spread {spread:.1f} px (< {config.min_spread_px})"
    translation_m = float(np.linalg.norm(T_candidate_query[:3, 3]))
    if translation_m > config.max_translation_m:
        return f"relative translation {translation_m:.2f} m (> {config.max_translation_m})"
    rotation_deg = float(np.degrees(np.linalg.norm(so3_log(T_candidate_query[:3, :3]))))
    if rotation_deg > config.max_rotation_deg:
        return f"relative rotation {rotation_deg:.1f} deg (> {config.max_rotation_deg})"
    return None

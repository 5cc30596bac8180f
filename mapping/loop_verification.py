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
from mapping.vocabulary import ORB_SCALE_FACTOR

log = logging.getLogger(__name__)

_JACOBIAN_STEP = 1e-6


@dataclass(frozen=True, slots=True)
class VerificationConfig:
    """Thresholds of :func:`verify_loop`; the defaults lean to refusing.

    Attributes:
        max_hamming: largest descriptor distance of a match, bits.
        ratio: Lowe's ratio between a match and the second best.
        ransac_threshold_px: RANSAC's inlier reprojection error, pixels.
        pixel_sigma_px: standard deviation of an ORB feature's position at octave 0, pixels (times 1.2 per
            octave).
        disparity_sigma_px: standard deviation of a stereo disparity, pixels (with ``pixel_sigma_px``, the
            noise model of the refinement).
        inlier_sigmas: a refined match is an inlier within this Mahalanobis reprojection error.
        ransac_iterations: RANSAC iterations.
        min_inliers: inliers after refinement at least.
        min_inlier_ratio: inliers / descriptor matches at least.
        max_rms_sigma: RMS whitened reprojection error of the inliers per axis at most (1 when the noise
            model holds).
        min_spread_px: standard deviation of the inliers' query pixels along u and along v at least, pixels
            (a cluster on one tree trunk is not a place).
        max_translation_m: distance between the two cameras at most, metres.
        max_rotation_deg: rotation between the two cameras at most, degrees.
    """

    max_hamming: int = 50
    ratio: float = 0.8
    ransac_threshold_px: float = 2.0
    pixel_sigma_px: float = 0.5
    disparity_sigma_px: float = 0.5
    inlier_sigmas: float = 2.5
    ransac_iterations: int = 300
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3
    max_rms_sigma: float = 1.2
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
            ``BetweenFactorPose3``; Gauss-Newton on the inliers' reprojection residuals whitened by each
            match's noise (ORB octave, the candidate point's stereo depth), scaled up when the residuals
            spread wider than that model. None when no pose was found.
        num_matches: descriptor matches to candidate points with depth.
        num_inliers: inliers after refinement.
        rms_sigma: RMS whitened reprojection error of the inliers per axis, in standard deviations of the
            noise model (NaN without a pose).
    """

    accepted: bool
    reason: str
    T_candidate_query: np.ndarray | None = None
    covariance: np.ndarray | None = None
    num_matches: int = 0
    num_inliers: int = 0
    rms_sigma: float = float("nan")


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
        shapes = [
            (np.shape(features.keypoints_px), (len(d), 2)),
            (np.shape(features.octaves), (len(d),)),
            (np.shape(features.points_cam_m), (len(d), 3)),
            (np.shape(features.disparity_px), (len(d),)),
        ]
        if any(shape != expected for shape, expected in shapes):
            return f"{name} keypoints, octaves, points or disparities do not match the descriptors' length"
        if len(d) < min_points:
            return f"{name} has {len(d)} features (< {min_points})"
    if not np.isfinite(query.keypoints_px).all():
        return "query keypoints are not finite"
    depth_count = int(candidate.has_depth.sum())
    if depth_count < min_points:
        return f"candidate has {depth_count} points with stereo depth (< {min_points})"
    return None


def _match(
    query: PlaceFeatures, candidate: PlaceFeatures, config: VerificationConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(query indices, candidate indices) of unique descriptor matches to candidate points with depth."""
    with_depth = np.flatnonzero(candidate.has_depth)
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


@dataclass(frozen=True, slots=True)
class _Correspondences:
    """Candidate stereo points matched to query pixels, with their noise.

    Attributes:
        points_m: (M, 3) candidate points in the candidate camera frame, metres.
        point_covariance: (M, 3, 3) their covariance from the stereo triangulation, m^2.
        pixels: (M, 2) the query pixels they match.
        pixel_sigma: (M,) the query pixels' standard deviation (their ORB octave's scale), pixels.
    """

    points_m: np.ndarray
    point_covariance: np.ndarray
    pixels: np.ndarray
    pixel_sigma: np.ndarray

    def subset(self, keep: np.ndarray) -> _Correspondences:
        return _Correspondences(
            self.points_m[keep], self.point_covariance[keep], self.pixels[keep], self.pixel_sigma[keep]
        )


def _stereo_point_covariance(
    points_m: np.ndarray,
    disparity_px: np.ndarray,
    K: np.ndarray,
    pixel_sigma: np.ndarray,
    disparity_sigma: float,
) -> np.ndarray:
    """(M, 3, 3) covariance of rectified-stereo points from their pixel and disparity noise.

    ``z = fx B / d``, ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``: d/du = (z / fx, 0, 0),
    d/dv = (0, z / fy, 0), d/dd = -P / d. Depth noise dominates far points' effect on a loop's translation.
    """
    z = points_m[:, 2]
    d_u = np.zeros_like(points_m)
    d_u[:, 0] = z / K[0, 0]
    d_v = np.zeros_like(points_m)
    d_v[:, 1] = z / K[1, 1]
    d_d = -points_m / disparity_px[:, None]
    outer = lambda a: a[:, :, None] * a[:, None, :]  # noqa: E731
    return pixel_sigma[:, None, None] ** 2 * (outer(d_u) + outer(d_v)) + disparity_sigma**2 * outer(d_d)


def _in_query(T_candidate_query: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    T_query_candidate = invert_transform(T_candidate_query)
    return points_m @ T_query_candidate[:3, :3].T + T_query_candidate[:3, 3]


def _whitening(T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray) -> np.ndarray:
    """(M, 2, 2) matrices W with ``W^T W`` the inverse of each residual's pixel covariance at this pose.

    The covariance is the query pixel's own plus the candidate point's projected through the query camera:
    a point 40 m away weighs what its depth is worth, not what its pixel is.
    """
    R_query_candidate = T_candidate_query[:3, :3].T
    p = _in_query(T_candidate_query, c.points_m)
    z = np.where(p[:, 2] > 1e-6, p[:, 2], np.inf)
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0] = K[0, 0] / z
    J[:, 0, 2] = -K[0, 0] * p[:, 0] / z**2
    J[:, 1, 1] = K[1, 1] / z
    J[:, 1, 2] = -K[1, 1] * p[:, 1] / z**2
    JR = J @ R_query_candidate
    covariance = JR @ c.point_covariance @ JR.transpose(0, 2, 1) + c.pixel_sigma[:, None, None] ** 2 * np.eye(
        2
    )
    return np.linalg.inv(np.linalg.cholesky(covariance))


def _residuals(
    T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray, W: np.ndarray
) -> np.ndarray:
    """(M, 2) whitened reprojection residuals of the candidate points in the query image (unit variance)."""
    p = _in_query(T_candidate_query, c.points_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = np.stack([p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], np.ones(len(p))], axis=1) @ K.T
    residual = np.einsum("mij,mj->mi", W, projected[:, :2] - c.pixels)
    residual[p[:, 2] <= 0.0] = np.inf
    return residual


def _retract(T_candidate_query: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """``T * Exp(xi)`` to first order, ``xi`` = [rotation rad, translation m] in the query camera frame."""
    return T_candidate_query @ make_transform(so3_exp(xi[:3]), xi[3:])


def _linearise(T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray, W: np.ndarray):
    """(residuals (2M,), Jacobian (2M, 6)) of the whitened residuals in the right perturbation."""
    base = _residuals(T_candidate_query, c, K, W).ravel()
    jacobian = np.empty((len(base), 6))
    for axis in range(6):
        xi = np.zeros(6)
        xi[axis] = _JACOBIAN_STEP
        shifted = _residuals(_retract(T_candidate_query, xi), c, K, W).ravel()
        jacobian[:, axis] = (shifted - base) / _JACOBIAN_STEP
    return base, jacobian


def _refine(T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray, iterations: int = 10):
    """Gauss-Newton on the whitened reprojection error (the noise model OpenCV's LM refinement lacks)."""
    W = _whitening(T_candidate_query, c, K)
    for _ in range(iterations):
        residual, jacobian = _linearise(T_candidate_query, c, K, W)
        step = np.linalg.lstsq(jacobian, -residual, rcond=None)[0]
        T_candidate_query = _retract(T_candidate_query, step)
        if np.linalg.norm(step) < 1e-9:
            break
    return T_candidate_query


def _covariance(T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray) -> np.ndarray:
    """Gauss-Newton covariance ``(J^T J)^-1`` of the right perturbation [rotation, translation], scaled up
    by the residuals' spread where it exceeds the noise model."""
    residual, jacobian = _linearise(T_candidate_query, c, K, _whitening(T_candidate_query, c, K))
    scale2 = max(float(residual @ residual) / max(len(residual) - 6, 1), 1.0)
    return scale2 * np.linalg.inv(jacobian.T @ jacobian)


def _whitened_error(T_candidate_query: np.ndarray, c: _Correspondences, K: np.ndarray) -> np.ndarray:
    """(M,) Mahalanobis reprojection error of each correspondence at this pose."""
    return np.linalg.norm(_residuals(T_candidate_query, c, K, _whitening(T_candidate_query, c, K)), axis=1)


def _solve_pnp(
    c: _Correspondences, K: np.ndarray, config: VerificationConfig
) -> tuple[np.ndarray, np.ndarray] | str:
    """(T_candidate_query refined on the inliers, inlier mask), or a refusal reason."""
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            c.points_m, c.pixels, K, None,
            iterationsCount=config.ransac_iterations, reprojectionError=config.ransac_threshold_px,
            confidence=0.999, flags=cv2.SOLVEPNP_AP3P,
        )  # fmt: skip
    except cv2.error as error:
        return f"PnP failed: {error.err}"
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        return f"PnP RANSAC found {0 if inliers is None else len(inliers)} inliers (< {config.min_inliers})"
    T_candidate_query = invert_transform(make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    inlier = np.zeros(len(c.pixels), dtype=bool)
    inlier[inliers.ravel()] = True
    # Twice: the weighted fit admits coarse-octave and far matches RANSAC's fixed pixel threshold left out.
    for _ in range(2):
        T_candidate_query = _refine(T_candidate_query, c.subset(inlier), K)
        inlier = _whitened_error(T_candidate_query, c, K) <= config.inlier_sigmas
        if inlier.sum() < 6:
            return f"{inlier.sum()} inliers after refinement (< 6 for a pose)"
    return T_candidate_query, inlier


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
        query: the query image's features (its keypoints, octaves and descriptors are used).
        candidate: the candidate keyframe's features with stereo points (rectified cam0 frame).
        K: 3x3 camera matrix of the query's rectified cam0, pixels (the candidate's points are projected
            with it; the same rig's in practice).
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
    query_sigma = config.pixel_sigma_px * ORB_SCALE_FACTOR ** query.octaves[query_index].astype(np.float64)
    candidate_sigma = config.pixel_sigma_px * ORB_SCALE_FACTOR ** candidate.octaves[candidate_index]
    points = np.ascontiguousarray(candidate.points_cam_m[candidate_index], dtype=np.float64)
    c = _Correspondences(
        points,
        _stereo_point_covariance(
            points, candidate.disparity_px[candidate_index], K, candidate_sigma, config.disparity_sigma_px
        ),
        np.ascontiguousarray(query.keypoints_px[query_index], dtype=np.float64),
        query_sigma,
    )
    solved = _solve_pnp(c, K, config)
    if isinstance(solved, str):
        return _refuse(solved, num_matches=num_matches)
    T_candidate_query, inliers = solved
    errors = _whitened_error(T_candidate_query, c.subset(inliers), K)
    try:
        covariance = _covariance(T_candidate_query, c.subset(inliers), K)
    except np.linalg.LinAlgError:
        return _refuse("degenerate geometry: the pose is not observable", num_matches=num_matches)
    fields = dict(
        T_candidate_query=T_candidate_query,
        covariance=covariance,
        num_matches=num_matches,
        num_inliers=int(inliers.sum()),
        rms_sigma=float(np.sqrt(np.mean(errors**2 / 2.0))),
    )
    reason = _check_solution(T_candidate_query, c.pixels[inliers], num_matches, fields["rms_sigma"], config)
    if reason is not None:
        return _refuse(reason, **fields)
    return LoopVerification(True, "accepted", **fields)


def _check_solution(
    T_candidate_query: np.ndarray,
    inlier_px: np.ndarray,
    num_matches: int,
    rms_sigma: float,
    config: VerificationConfig,
) -> str | None:
    """The reason a refined pose is not trusted as a loop, or None."""
    num_inliers = len(inlier_px)
    if num_inliers < config.min_inliers:
        return f"{num_inliers} inliers after refinement (< {config.min_inliers})"
    if num_inliers < config.min_inlier_ratio * num_matches:
        return f"inlier ratio {num_inliers / num_matches:.2f} (< {config.min_inlier_ratio})"
    if not rms_sigma <= config.max_rms_sigma:
        return f"inlier reprojection RMS {rms_sigma:.2f} sigma (> {config.max_rms_sigma})"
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

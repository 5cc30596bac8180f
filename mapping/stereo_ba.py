"""Local stereo bundle adjustment (gtsam): the current cam0 pose and the landmarks it sees, refined jointly.

The landmarks' observations in the last few keyframes (left and right image of the rectified pair) and in the
current frame form a small factor graph of ``GenericStereoFactor3D`` (``Cal3_S2Stereo``) factors, or
``GenericProjectionFactorCal3_S2`` where a point has no right match, each with a Huber-robust isotropic pixel
noise. The keyframe poses are held (tight priors: they were already reported to the fusion); the current pose
and every landmark are free, and Levenberg-Marquardt solves for them. Refining the landmarks from several
views removes most of the depth noise and the depth bias (``E[fB/d] > fB/E[d]``) of single-pair triangulation
that otherwise drives VO scale drift.

Frames: poses are ``T_world_cam0`` of the rectified cam0 (optical: x right, y down, z forward); landmarks are
world points, metres; observations are ``[u_left, u_right, v]`` pixels (``u_right`` NaN: left only).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

logger = logging.getLogger(__name__)

_FIXED_SIGMA = 1e-6  # rad, m: the keyframe poses are held


@dataclass
class KeyframeObservations:
    """What one held keyframe saw of the landmarks being refined.

    Attributes:
        T_world_cam0: 4x4 keyframe pose.
        landmark_index: (M,) int indices into the landmark array given to :meth:`LocalStereoBA.solve`.
        observations_px: (M, 3) ``[u_left, u_right (NaN: none), v]``, pixels.
        keyframe_id: a number that stays with this keyframe over successive solves (its frame number), or
            None: its position in the window. With stable ids (this one and the solve's ``landmark_ids``
            and ``current_id``) the factors of one solve are reused by the next.
    """

    T_world_cam0: np.ndarray
    landmark_index: np.ndarray
    observations_px: np.ndarray
    keyframe_id: int | None = None


@dataclass
class BaSolution:
    """The refined current pose and landmarks.

    Attributes:
        T_world_cam0: 4x4 current pose.
        landmarks_world_m: (N, 3) refined landmarks.
        covariance_6x6: marginal covariance of the current pose, [rotation rad, translation m], right
            perturbation (gtsam Pose3 tangent), given the held keyframes.
        error_before, error_after: the graph's robust cost before and after.
        iterations: LM iterations run.
    """

    T_world_cam0: np.ndarray
    landmarks_world_m: np.ndarray
    covariance_6x6: np.ndarray
    error_before: float
    error_after: float
    iterations: int


class LocalStereoBA:
    """Pose-and-structure refinement over a window of held keyframes.

    Args:
        K: 3x3 intrinsics of the rectified pair.
        baseline_m: stereo baseline, metres.
        pixel_sigma_px: standard deviation of one pixel coordinate.
        huber_px: Huber threshold, pixels.
        max_iterations: LM iteration cap.
    """

    def __init__(
        self,
        K: np.ndarray,
        baseline_m: float,
        pixel_sigma_px: float,
        huber_px: float,
        max_iterations: int = 8,
    ) -> None:
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        self._stereo_cal = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, float(baseline_m))
        self._mono_cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
        self._pixel_sigma_px = pixel_sigma_px
        self._huber_k = huber_px / pixel_sigma_px  # on the whitened error
        huber = gtsam.noiseModel.mEstimator.Huber.Create(self._huber_k)
        self._stereo_noise = gtsam.noiseModel.Robust.Create(
            huber, gtsam.noiseModel.Isotropic.Sigma(3, pixel_sigma_px)
        )
        self._mono_noise = gtsam.noiseModel.Robust.Create(
            huber, gtsam.noiseModel.Isotropic.Sigma(2, pixel_sigma_px)
        )
        self._fixed_noise = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
        self._params = gtsam.LevenbergMarquardtParams()
        self._params.setMaxIterations(max_iterations)
        self._params.setRelativeErrorTol(1e-4)
        self._params.setAbsoluteErrorTol(1e-6)
        # Factors of the last solve by (pose key, landmark key, u_left, u_right, v): a keyframe's factors
        # are the same from one solve to the next (and the current frame's become the next keyframe's), so
        # they are built once. A factor is wholly defined by its keys and measurement, so a hit is exact.
        self._factors: dict[tuple, gtsam.NonlinearFactor] = {}
        self._used: dict[tuple, gtsam.NonlinearFactor] = {}

    def _add_observations(self, graph, pose_key: int, landmark_keys: np.ndarray, observations: np.ndarray):
        """Adds a stereo factor per observation with a right match, a projection factor per one without."""
        for j, (ul, ur, v) in zip(landmark_keys.tolist(), observations.tolist(), strict=True):
            matched = not math.isnan(ur)  # a right match
            key = (pose_key, j, ul, ur if matched else None, v)  # (NaN never equals itself)
            factor = self._factors.get(key)
            if factor is None and matched:
                point = gtsam.StereoPoint2(ul, ur, v)
                factor = gtsam.GenericStereoFactor3D(
                    point, self._stereo_noise, pose_key, L(j), self._stereo_cal
                )
            elif factor is None:
                point = np.array([ul, v])
                factor = gtsam.GenericProjectionFactorCal3_S2(
                    point, self._mono_noise, pose_key, L(j), self._mono_cal
                )
            self._used[key] = factor
            graph.add(factor)

    def solve(
        self,
        T_world_cam0_initial: np.ndarray,
        landmarks_world_m: np.ndarray,
        current_observations_px: np.ndarray,
        keyframes: list[KeyframeObservations],
        covariance: bool = True,
        landmark_ids: np.ndarray | None = None,
        current_id: int | None = None,
    ) -> BaSolution:
        """Refines the current pose and the landmarks.

        Args:
            T_world_cam0_initial: 4x4 initial current pose.
            landmarks_world_m: (N, 3) initial landmarks; landmark ``i`` is seen in the current frame at
                ``current_observations_px[i]`` (N, 3).
            current_observations_px: (N, 3) ``[u_left, u_right (NaN: none), v]``.
            keyframes: the held keyframes and what they saw of these landmarks.
            covariance: also compute the pose's marginal covariance (otherwise zeros).
            landmark_ids: (N,) non-negative ids that stay with the landmarks over solves; None: 0..N-1.
            current_id: an id of the current frame distinct from the keyframes' (its frame number, which it
                keeps as a keyframe); None: the number of keyframes.

        Returns:
            The solution; on an optimiser failure (a degenerate graph) the initial values with the error
            logged.
        """
        n = landmarks_world_m.shape[0]
        ids = np.arange(n) if landmark_ids is None else np.asarray(landmark_ids, dtype=np.int64)
        if ids.shape != (n,) or (n and ids.min() < 0):
            raise ValueError(f"landmark_ids must be {n} non-negative ids, got shape {ids.shape}")
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        current = X(len(keyframes) if current_id is None else current_id)
        values.insert(current, gtsam.Pose3(np.asarray(T_world_cam0_initial, dtype=float)))
        self._used = {}
        for i, keyframe in enumerate(keyframes):
            key = X(i if keyframe.keyframe_id is None else keyframe.keyframe_id)
            pose = gtsam.Pose3(np.asarray(keyframe.T_world_cam0, dtype=float))
            values.insert(key, pose)
            graph.add(gtsam.PriorFactorPose3(key, pose, self._fixed_noise))
            self._add_observations(graph, key, ids[keyframe.landmark_index], keyframe.observations_px)
        self._add_observations(graph, current, ids, current_observations_px)
        self._factors = self._used
        for j, point in zip(ids.tolist(), np.asarray(landmarks_world_m, dtype=float), strict=True):
            values.insert(L(j), point)
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, self._params)
            error_before = float(graph.error(values))
            result = optimizer.optimize()
            iterations = int(optimizer.iterations())
        except RuntimeError as error:  # an indeterminate system (too few constraints on some variable)
            logger.warning("local BA failed (%s); keeping the initial estimate", str(error).strip()[:120])
            return BaSolution(
                np.asarray(T_world_cam0_initial, dtype=float).copy(),
                np.array(landmarks_world_m, dtype=float), np.zeros((6, 6)), float("nan"), float("nan"), 0,
            )  # fmt: skip
        T_world_cam0 = result.atPose3(current).matrix()
        landmarks = np.array([result.atPoint3(L(j)) for j in ids.tolist()]).reshape(n, 3)
        cov = np.zeros((6, 6))
        if covariance:
            cov = self._pose_covariance(T_world_cam0, landmarks, current_observations_px, keyframes)
        return BaSolution(
            T_world_cam0, landmarks, 0.5 * (cov + cov.T), error_before,
            float(graph.error(result)), iterations,
        )  # fmt: skip

    def _pose_covariance(self, T_world_cam0, landmarks, current_observations_px, keyframes) -> np.ndarray:
        """The current pose's marginal covariance at the solution, with the keyframes held: the Schur
        complement of the landmarks in the Gauss-Newton information of the graph (the Huber weights and the
        Jacobians of the stereo and projection factors, as gtsam linearises them), in numpy. A landmark's
        direction that no view constrains (one left-only view: its depth) carries no pose information."""
        n = landmarks.shape[0]
        views = [(k.T_world_cam0, k.landmark_index, k.observations_px) for k in keyframes]
        views.append((T_world_cam0, np.arange(n), current_observations_px))
        sizes = [len(rows) for _, rows, _ in views]
        rows = np.concatenate([rows for _, rows, _ in views]).astype(np.int64)
        R = np.repeat(np.array([np.asarray(T, float)[:3, :3] for T, _, _ in views]), sizes, axis=0)
        t = np.repeat(np.array([np.asarray(T, float)[:3, 3] for T, _, _ in views]), sizes, axis=0)
        A, B = self._whitened_jacobians(R, t, landmarks[rows], np.concatenate([o for _, _, o in views]))
        BtB = B.transpose(0, 2, 1) @ B
        H_ll = np.zeros((n, 3, 3))
        start = 0
        for size, (_, view_rows, _) in zip(sizes, views, strict=True):  # a landmark once per view
            H_ll[view_rows] += BtB[start : start + size]
            start += size
        A, B = A[A.shape[0] - n :], B[B.shape[0] - n :]  # the current frame, last: landmark i in row i
        H_pl = A.transpose(0, 2, 1) @ B  # (N, 6, 3)
        # A weak prior (1e-12 of the block's scale) keeps a landmark's unconstrained direction invertible;
        # H_pl has no component along such a direction, so it adds nothing to the pose's information.
        H_ll += (1e-12 * np.trace(H_ll, axis1=1, axis2=2) + 1e-12)[:, None, None] * np.eye(3)
        H_pp = A.reshape(-1, 6).T @ A.reshape(-1, 6)
        information = H_pp - (H_pl @ np.linalg.inv(H_ll) @ H_pl.transpose(0, 2, 1)).sum(axis=0)
        try:
            return np.linalg.inv(0.5 * (information + information.T))
        except np.linalg.LinAlgError:
            return np.full((6, 6), np.nan)

    def _whitened_jacobians(self, R, t, points_world, observations):
        """Huber-weighted, whitened Jacobians of M factors, each of a pose (``R`` (M, 3, 3), ``t`` (M, 3))
        and a world point (M, 3): (A (M, 3, 6) in the pose's tangent [rotation, translation] with the right
        perturbation ``T Exp(xi)``, B (M, 3, 3) in the point); rows ``[u_left, u_right, v]``, the
        ``u_right`` row zero for a left-only observation (``u_right`` NaN)."""
        cal = self._stereo_cal
        fx, fy, cx, cy, baseline = cal.fx(), cal.fy(), cal.px(), cal.py(), cal.baseline()
        p = np.einsum("mji,mj->mi", R, points_world - t)  # camera frame
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        stereo = np.isfinite(observations[:, 1])
        residual = np.stack([fx * x / z + cx, fx * (x - baseline) / z + cx, fy * y / z + cy], axis=1)
        residual -= observations
        residual[~stereo, 1] = 0.0
        J = np.zeros((p.shape[0], 3, 3))  # d(pixels) / d(p_cam)
        J[:, 0, 0] = J[:, 1, 0] = fx / z
        J[:, 0, 2] = -fx * x / z**2
        J[:, 1, 2] = -fx * (x - baseline) / z**2
        J[:, 2, 1] = fy / z
        J[:, 2, 2] = -fy * y / z**2
        J[~stereo, 1, :] = 0.0
        # d(p_cam)/d(xi) = [p_cam]x | -I for the rotation and translation parts, d(p_cam)/d(point) = R^T.
        skew = np.zeros_like(J)
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
        skew -= skew.transpose(0, 2, 1)
        # Robust (Huber) weight on the whitened error norm, as gtsam's Robust noise model applies it.
        error = np.linalg.norm(residual, axis=1) / self._pixel_sigma_px
        weight = np.where(error <= self._huber_k, 1.0, self._huber_k / np.maximum(error, 1e-12))
        J *= (np.sqrt(weight) / self._pixel_sigma_px)[:, None, None]
        return np.concatenate([J @ skew, -J], axis=2), J @ R.transpose(0, 2, 1)


@dataclass
class MotionOnlySolution:
    """The pose refined with the landmarks held.

    Attributes:
        T_world_cam0: 4x4 refined pose.
        covariance_6x6: covariance of the pose given the landmarks, [rotation rad, translation m], right
            perturbation (gtsam Pose3 tangent); optimistic, as the landmarks' own uncertainty is left out.
        error_px: (N,) final reprojection error of each point, pixels.
    """

    T_world_cam0: np.ndarray
    covariance_6x6: np.ndarray
    error_px: np.ndarray


def refine_pose_motion_only(
    T_world_cam0_initial: np.ndarray,
    landmarks_world_m: np.ndarray,
    pixels_px: np.ndarray,
    K: np.ndarray,
    pixel_sigma_px: float,
    huber_px: float,
    iterations: int = 5,
) -> MotionOnlySolution:
    """Gauss-Newton on the left-image reprojection error of held landmarks (6-DoF, Huber-weighted).

    The cheap refinement of a non-keyframe: the landmarks were refined by the last keyframe's local BA, so
    only the pose moves; each step is one 6x6 solve, vectorised over the points with numpy.

    Args:
        T_world_cam0_initial: 4x4 initial pose (e.g. from RANSAC PnP).
        landmarks_world_m: (N, 3) world points.
        pixels_px: (N, 2) their observations in the left image.
        K: 3x3 intrinsics.
        pixel_sigma_px: standard deviation of one pixel coordinate.
        huber_px: Huber threshold on a point's reprojection error, pixels.
        iterations: Gauss-Newton steps.

    Returns:
        The solution; points behind the camera get no weight (error ``inf``).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    T_cw = np.linalg.inv(np.asarray(T_world_cam0_initial, dtype=float))
    points = np.asarray(landmarks_world_m, dtype=float)
    pixels = np.asarray(pixels_px, dtype=float)
    n = points.shape[0]

    def linearise(T):
        p = points @ T[:3, :3].T + T[:3, 3]
        front = p[:, 2] > 1e-3
        z = np.where(front, p[:, 2], 1.0)
        residual = np.stack([fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy], axis=1) - pixels
        error = np.where(front, np.linalg.norm(residual, axis=1), np.inf)
        # d(pixel)/d(p_cam) and d(p_cam)/d(eta) for the left update T_cw <- Exp(eta) T_cw, eta = [w, v].
        J_proj = np.zeros((n, 2, 3))
        J_proj[:, 0, 0] = fx / z
        J_proj[:, 0, 2] = -fx * p[:, 0] / z**2
        J_proj[:, 1, 1] = fy / z
        J_proj[:, 1, 2] = -fy * p[:, 1] / z**2
        J_point = np.zeros((n, 3, 6))
        J_point[:, 0, 1], J_point[:, 0, 2] = p[:, 2], -p[:, 1]  # -[p]x
        J_point[:, 1, 0], J_point[:, 1, 2] = -p[:, 2], p[:, 0]
        J_point[:, 2, 0], J_point[:, 2, 1] = p[:, 1], -p[:, 0]
        J_point[:, :, 3:] = np.eye(3)
        J = J_proj @ J_point  # (N, 2, 6)
        weight = np.where(error <= huber_px, 1.0, huber_px / np.maximum(error, 1e-12))
        weight = np.where(front, weight, 0.0)
        return residual, error, J, weight

    for _ in range(iterations):
        residual, error, J, weight = linearise(T_cw)
        H = np.einsum("n,nki,nkj->ij", weight, J, J)
        g = np.einsum("n,nki,nk->i", weight, J, residual)
        try:
            eta = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        T_cw = gtsam.Pose3.Expmap(eta).matrix() @ T_cw
        if np.linalg.norm(eta) < 1e-8:
            break
    residual, error, J, weight = linearise(T_cw)
    H = np.einsum("n,nki,nkj->ij", weight, J, J) / pixel_sigma_px**2
    try:
        covariance = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        covariance = np.full((6, 6), np.nan)
    # Left perturbation of T_cw by eta is the right perturbation of T_wc by -eta: same covariance.
    return MotionOnlySolution(np.linalg.inv(T_cw), 0.5 * (covariance + covariance.T), error)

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
    """

    T_world_cam0: np.ndarray
    landmark_index: np.ndarray
    observations_px: np.ndarray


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
        huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_px / pixel_sigma_px)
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

    def _add_observations(self, graph, pose_key: int, landmark_index: np.ndarray, observations: np.ndarray):
        stereo = np.isfinite(observations[:, 1])
        rows = zip(landmark_index[stereo].tolist(), observations[stereo].tolist(), strict=True)
        for j, (ul, ur, v) in rows:
            graph.add(
                gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(ul, ur, v), self._stereo_noise, pose_key, L(j), self._stereo_cal
                )
            )
        mono = ~stereo
        for j, (ul, _, v) in zip(landmark_index[mono].tolist(), observations[mono].tolist(), strict=True):
            graph.add(
                gtsam.GenericProjectionFactorCal3_S2(
                    np.array([ul, v]), self._mono_noise, pose_key, L(j), self._mono_cal
                )
            )

    def solve(
        self,
        T_world_cam0_initial: np.ndarray,
        landmarks_world_m: np.ndarray,
        current_observations_px: np.ndarray,
        keyframes: list[KeyframeObservations],
        covariance: bool = True,
    ) -> BaSolution:
        """Refines the current pose and the landmarks.

        Args:
            T_world_cam0_initial: 4x4 initial current pose.
            landmarks_world_m: (N, 3) initial landmarks; landmark ``i`` is seen in the current frame at
                ``current_observations_px[i]`` (N, 3).
            current_observations_px: (N, 3) ``[u_left, u_right (NaN: none), v]``.
            keyframes: the held keyframes and what they saw of these landmarks.
            covariance: also compute the pose's marginal covariance (otherwise zeros).

        Returns:
            The solution; on an optimiser failure (a degenerate graph) the initial values with the error
            logged.
        """
        n = landmarks_world_m.shape[0]
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        current = X(len(keyframes))
        values.insert(current, gtsam.Pose3(np.asarray(T_world_cam0_initial, dtype=float)))
        for i, keyframe in enumerate(keyframes):
            pose = gtsam.Pose3(np.asarray(keyframe.T_world_cam0, dtype=float))
            values.insert(X(i), pose)
            graph.add(gtsam.PriorFactorPose3(X(i), pose, self._fixed_noise))
            self._add_observations(graph, X(i), keyframe.landmark_index, keyframe.observations_px)
        self._add_observations(graph, current, np.arange(n), current_observations_px)
        for j, point in enumerate(np.asarray(landmarks_world_m, dtype=float)):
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
        cov = np.zeros((6, 6))
        if covariance:
            cov = self._pose_covariance(graph, result, current, n, current_observations_px)
        landmarks = np.array([result.atPoint3(L(j)) for j in range(n)]).reshape(n, 3)
        return BaSolution(
            result.atPose3(current).matrix(), landmarks, 0.5 * (cov + cov.T), error_before,
            float(graph.error(result)), iterations,
        )  # fmt: skip

    def _pose_covariance(self, graph, result, current: int, n: int, current_observations_px) -> np.ndarray:
        """The current pose's marginal; where far, barely constrained landmarks make the joint system
        indeterminate, the pose's covariance given the landmarks (optimistic, but positive definite)."""
        try:
            return gtsam.Marginals(graph, result).marginalCovariance(current)
        except RuntimeError:
            logger.debug("joint marginal indeterminate; covariance given the landmarks")
        motion = gtsam.NonlinearFactorGraph()
        self._add_observations(motion, current, np.arange(n), current_observations_px)
        landmark_noise = gtsam.noiseModel.Isotropic.Sigma(3, _FIXED_SIGMA)
        values = gtsam.Values()
        values.insert(current, result.atPose3(current))
        for j in range(n):
            values.insert(L(j), result.atPoint3(L(j)))
            motion.add(gtsam.PriorFactorPoint3(L(j), result.atPoint3(L(j)), landmark_noise))
        try:
            return gtsam.Marginals(motion, values).marginalCovariance(current)
        except RuntimeError:
            return np.full((6, 6), np.nan)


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

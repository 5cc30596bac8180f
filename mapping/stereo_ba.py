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

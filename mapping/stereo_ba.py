"""Local stereo bundle adjustment: the current cam0 pose and the landmarks it sees, refined jointly.

The landmarks' observations in the last few keyframes (left and right image of the rectified pair) and in the
current frame are stereo reprojection residuals ``[u_left, u_right, v]`` (left-only ``[u_left, v]`` where a
point has no right match), each with a Huber-robust isotropic pixel noise: the residuals, Jacobians, robust
cost and pose tangent of gtsam's ``GenericStereoFactor3D`` / ``GenericProjectionFactorCal3_S2`` with
``Pose3`` (rotation, translation; right perturbation ``T Exp(xi)``). The keyframe poses are held (they
were already reported to the fusion); the current pose and every landmark are free, and Levenberg-Marquardt
(gtsam's schedule: lambda from 1e-5, x10 on a rejected step, /10 on an accepted one, relative and absolute
error tolerances) solves for them. Refining the landmarks from several views removes most of the depth noise
and the depth bias (``E[fB/d] > fB/E[d]``) of single-pair triangulation that otherwise drives VO scale drift.

Departure from "use gtsam": with the keyframes held, the problem has one free pose, so every step is the 6x6
Schur complement of the landmarks' 3x3 blocks, solved here vectorised in numpy. The same graph through gtsam's
optimiser cost ~1 ms per iteration in generic elimination for ~100 landmarks (3.4 of the front end's ~16 ms
per 640x480 keyframe); this takes ~0.3 ms. ``tests/mapping/test_stereo_ba.py`` checks the solution and the
covariance against gtsam's LM and Marginals on the same graph.

Frames: poses are ``T_world_cam0`` of the rectified cam0 (optical: x right, y down, z forward); landmarks are
world points, metres; observations are ``[u_left, u_right, v]`` pixels (``u_right`` NaN: left only).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

logger = logging.getLogger(__name__)

_LAMBDA_INITIAL, _LAMBDA_FACTOR, _LAMBDA_MAX = 1e-5, 10.0, 1e5  # gtsam's LevenbergMarquardtParams defaults


@dataclass
class KeyframeObservations:
    """What one held keyframe saw of the landmarks being refined.

    Attributes:
        T_world_cam0: 4x4 keyframe pose.
        landmark_index: (M,) int indices into the landmark array given to :meth:`LocalStereoBA.solve` (each
            at most once).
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
        error_before, error_after: the robust cost before and after (gtsam's graph error).
        iterations: LM iterations run.
    """

    T_world_cam0: np.ndarray
    landmarks_world_m: np.ndarray
    covariance_6x6: np.ndarray
    error_before: float
    error_after: float
    iterations: int


@dataclass
class _Linearisation:
    """The whitened, Huber-weighted system at one estimate (``m`` keyframe observations, ``n`` landmarks)."""

    cost: float
    H_pp: np.ndarray  # (6, 6) current pose
    H_pl: np.ndarray  # (n, 6, 3) current pose x landmark i (the current frame sees landmark i)
    H_ll: np.ndarray  # (n, 3, 3) landmark blocks, all views
    g_p: np.ndarray  # (6,) gradient J^T W r of the pose
    g_l: np.ndarray  # (n, 3) of the landmarks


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
        K = np.asarray(K, dtype=float)
        self._fx, self._fy, self._cx, self._cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self._baseline_m = float(baseline_m)
        self._sigma_px = float(pixel_sigma_px)
        self._huber_k = huber_px / pixel_sigma_px  # on the whitened error norm, as gtsam's Robust model
        self._max_iterations = max_iterations
        self._relative_tolerance, self._absolute_tolerance = 1e-4, 1e-6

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
            The solution; where no step can be solved (a degenerate system) the initial values, logged.
        """
        T = np.asarray(T_world_cam0_initial, dtype=float).copy()
        points = np.array(landmarks_world_m, dtype=float).reshape(-1, 3)
        n = points.shape[0]
        rows = [np.asarray(k.landmark_index, dtype=np.int64) for k in keyframes]
        obs_kf = np.concatenate([k.observations_px for k in keyframes] + [np.zeros((0, 3))])
        rows_kf = np.concatenate(rows + [np.zeros(0, np.int64)])
        sizes = [r.size for r in rows]
        R_kf = np.repeat(
            np.array([k.T_world_cam0[:3, :3] for k in keyframes]).reshape(-1, 3, 3), sizes, axis=0
        )
        t_kf = np.repeat(np.array([k.T_world_cam0[:3, 3] for k in keyframes]).reshape(-1, 3), sizes, axis=0)
        current = np.asarray(current_observations_px, dtype=float)

        point_rows = np.concatenate([rows_kf, np.arange(n)])
        observations = np.concatenate([obs_kf, current])

        def linearise(T: np.ndarray, points: np.ndarray) -> _Linearisation:
            R_all = np.concatenate([R_kf, np.broadcast_to(T[:3, :3], (n, 3, 3))])
            t_all = np.concatenate([t_kf, np.broadcast_to(T[:3, 3], (n, 3))])
            return self._linearise(R_all, t_all, points, point_rows, observations, sizes, n)

        state = linearise(T, points)
        error_before, lam, iterations = state.cost, _LAMBDA_INITIAL, 0
        try:
            while iterations < self._max_iterations:
                iterations += 1
                accepted = False
                while lam <= _LAMBDA_MAX:
                    dx, dl = self._step(state, lam)
                    T_new, points_new = T @ gtsam.Pose3.Expmap(dx).matrix(), points + dl
                    trial = linearise(T_new, points_new)
                    if trial.cost <= state.cost:
                        accepted = True
                        break
                    lam *= _LAMBDA_FACTOR
                if not accepted:
                    break
                decrease = state.cost - trial.cost
                converged = decrease <= max(self._absolute_tolerance, self._relative_tolerance * state.cost)
                T, points, state, lam = T_new, points_new, trial, max(lam / _LAMBDA_FACTOR, 1e-12)
                if converged:
                    break
        except np.linalg.LinAlgError as error:  # an indeterminate system (too few constraints)
            logger.warning("local BA failed (%s); keeping the initial estimate", error)
            T0 = np.asarray(T_world_cam0_initial, dtype=float).copy()
            points0 = np.array(landmarks_world_m, dtype=float)
            return BaSolution(T0, points0, np.zeros((6, 6)), float("nan"), float("nan"), 0)
        cov = self._pose_covariance(state) if covariance else np.zeros((6, 6))
        return BaSolution(T, points, cov, float(error_before), float(state.cost), iterations)

    def _step(self, state: _Linearisation, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """The damped Gauss-Newton step (pose tangent (6,), landmark increments (n, 3)): the landmarks are
        eliminated into the pose's 6x6 system (Schur complement), then back-substituted."""
        H_ll_inv = np.linalg.inv(state.H_ll + lam * np.eye(3))
        HplHinv = state.H_pl @ H_ll_inv  # (n, 6, 3)
        S = state.H_pp + lam * np.eye(6) - (HplHinv @ state.H_pl.transpose(0, 2, 1)).sum(axis=0)
        rhs = -state.g_p + np.einsum("nij,nj->i", HplHinv, state.g_l)
        dx = np.linalg.solve(S, rhs)
        dl = -np.einsum("nij,nj->ni", H_ll_inv, state.g_l + np.einsum("nji,j->ni", state.H_pl, dx))
        return dx, dl

    def _pose_covariance(self, state: _Linearisation) -> np.ndarray:
        """The current pose's marginal covariance at the solution, with the keyframes held: the inverse of
        the Schur complement of the landmarks. A landmark's direction that no view constrains (one left-only
        view: its depth) carries no pose information: a weak prior (1e-12 of the block's scale) keeps that
        block invertible, and H_pl has no component along such a direction."""
        scale = 1e-12 * np.trace(state.H_ll, axis1=1, axis2=2) + 1e-12
        H_ll_inv = np.linalg.inv(state.H_ll + scale[:, None, None] * np.eye(3))
        information = state.H_pp - (state.H_pl @ H_ll_inv @ state.H_pl.transpose(0, 2, 1)).sum(axis=0)
        try:
            cov = np.linalg.inv(0.5 * (information + information.T))
        except np.linalg.LinAlgError:
            return np.full((6, 6), np.nan)
        return 0.5 * (cov + cov.T)

    def _linearise(self, R, t, points, point_rows, observations, sizes, n) -> _Linearisation:
        """Robust cost and weighted normal equations of M observations, each of a pose ``(R (M, 3, 3),
        t (M, 3))`` and landmark ``point_rows`` (M,); the last ``n`` are the current frame's, in landmark
        order, and the first ones the keyframes' (``sizes`` per keyframe). Residual rows
        ``[u_left, u_right, v]``, the ``u_right`` row zero for a left-only observation. A point behind its
        camera gets gtsam's cheirality error (``2 fx`` per coordinate) and no Jacobian."""
        fx, fy, cx, cy, baseline = self._fx, self._fy, self._cx, self._cy, self._baseline_m
        p = np.einsum("mji,mj->mi", R, points[point_rows] - t)  # camera frame
        stereo = np.isfinite(observations[:, 1])
        front = p[:, 2] > 0.0
        x, y, z = p[:, 0], p[:, 1], np.where(front, p[:, 2], 1.0)
        residual = np.stack([fx * x / z + cx, fx * (x - baseline) / z + cx, fy * y / z + cy], axis=1)
        residual -= np.where(np.isnan(observations), 0.0, observations)
        residual[~front] = 2.0 * fx
        residual[~stereo, 1] = 0.0
        error = np.linalg.norm(residual, axis=1) / self._sigma_px
        k = self._huber_k
        cost = float(np.sum(np.where(error <= k, 0.5 * error**2, k * error - 0.5 * k * k)))
        J = np.zeros((p.shape[0], 3, 3))  # d(pixels) / d(p_cam)
        J[:, 0, 0] = J[:, 1, 0] = fx / z
        J[:, 0, 2] = -fx * x / z**2
        J[:, 1, 2] = -fx * (x - baseline) / z**2
        J[:, 2, 1] = fy / z
        J[:, 2, 2] = -fy * y / z**2
        J[~stereo, 1, :] = 0.0
        weight = np.where(error <= k, 1.0, k / np.maximum(error, 1e-12)) * front / self._sigma_px**2
        B = J @ R.transpose(0, 2, 1)  # d(residual) / d(point) = J R^T
        wB = B * weight[:, None, None]
        BtB, Btr = wB.transpose(0, 2, 1) @ B, np.einsum("mki,mk->mi", wB, residual)
        H_ll, g_l = np.zeros((n, 3, 3)), np.zeros((n, 3))
        start = 0
        for size in [*sizes, n]:  # each view sees a landmark at most once: a plain indexed sum
            view = slice(start, start + size)
            H_ll[point_rows[view]] += BtB[view]
            g_l[point_rows[view]] += Btr[view]
            start += size
        # The current frame (last n rows): d(p_cam)/d(xi) = [p_cam]x | -I (rotation, translation).
        c = slice(p.shape[0] - n, p.shape[0])
        skew = np.zeros((n, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -p[c, 2], p[c, 1], -p[c, 0]
        skew -= skew.transpose(0, 2, 1)
        A = np.concatenate([J[c] @ skew, -J[c]], axis=2)  # (n, 3, 6)
        wA = A * weight[c, None, None]
        H_pp = wA.reshape(-1, 6).T @ A.reshape(-1, 6)
        g_p = wA.reshape(-1, 6).T @ residual[c].reshape(-1)
        return _Linearisation(cost, H_pp, wA.transpose(0, 2, 1) @ B[c], H_ll, g_p, g_l)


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

"""Stereo bundle adjustment of the front end's local map: one free pose, or a window of keyframes.

Observations are stereo reprojection residuals ``[u_left, u_right, v]`` of the rectified pair (left-only
``[u_left, v]`` where a point has no right match), each with a Huber-robust isotropic pixel noise: the
residuals, Jacobians, robust cost and pose tangent of gtsam's ``GenericStereoFactor3D`` /
``GenericProjectionFactorCal3_S2`` with ``Pose3`` (rotation, translation; right perturbation ``T Exp(xi)``).
Levenberg-Marquardt on gtsam's schedule (lambda from 1e-5, x10 on a rejected step, /10 on an accepted one,
relative and absolute error tolerances). Refining the landmarks from several views removes most of the depth
noise and the depth bias (``E[fB/d] > fB/E[d]``) of single-pair triangulation that otherwise drives VO scale
drift.

- :class:`LocalStereoBA`: the current pose and the landmarks, the keyframes held; each step is the 6x6
  Schur complement of the landmarks' 3x3 blocks.
- :class:`WindowStereoBA`: several free poses (the window's keyframes but the held gauge, and the current
  frame) and their landmarks jointly; each step eliminates the landmarks into the free poses' reduced camera
  system (as g2o / Ceres solve BA).
- :func:`refine_pose_motion_only`: the pose alone against held landmarks (frames between keyframes).

Departure from "use gtsam": these are solved vectorised in numpy. The same graph through gtsam's optimiser
cost ~1 ms per iteration in generic elimination for ~100 landmarks and one pose (3.4 of the front end's ~16 ms
per 640x480 keyframe); a window of 5 views and ~350 landmarks (~1,100 observations) takes ~2 ms per
iteration here. ``tests/mapping/test_stereo_ba.py`` checks both solvers' solutions and covariances against
gtsam's LM and Marginals on the same graphs.

Frames: poses are ``T_world_cam0`` of the rectified cam0 (optical: x right, y down, z forward); landmarks are
world points, metres; observations are ``[u_left, u_right, v]`` pixels (``u_right`` NaN: left only).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy import sparse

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


class _StereoBundleAdjuster:
    """The stereo reprojection model and the LM schedule that :class:`LocalStereoBA` and
    :class:`WindowStereoBA` share; its constructor's arguments are documented on :class:`LocalStereoBA`.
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

    def _residuals(self, p: np.ndarray, observations: np.ndarray):
        """Stereo reprojection residuals of camera-frame points.

        Args:
            p: (M, 3) points in their observing camera's frame, metres.
            observations: (M, 3) ``[u_left, u_right (NaN: none), v]``, pixels.

        Returns:
            ``(residual (M, 3) pixels, stereo (M,) bool, front (M,) bool, x, y, z (M,) metres)``: residual
            rows ``[u_left, u_right, v]``, the ``u_right`` row zero where ``stereo`` is False (left only); a
            point behind its camera (``front`` False) gets gtsam's cheirality error, ``2 fx`` per coordinate,
            and its ``z`` is replaced by 1 so that Jacobians stay finite (they get no weight).
        """
        fx, fy, cx, cy, baseline = self._fx, self._fy, self._cx, self._cy, self._baseline_m
        stereo = np.isfinite(observations[:, 1])
        front = p[:, 2] > 0.0
        x, y, z = p[:, 0], p[:, 1], np.where(front, p[:, 2], 1.0)
        residual = np.stack([fx * x / z + cx, fx * (x - baseline) / z + cx, fy * y / z + cy], axis=1)
        residual -= np.where(np.isnan(observations), 0.0, observations)
        residual[~front] = 2.0 * fx
        residual[~stereo, 1] = 0.0
        return residual, stereo, front, x, y, z

    def _robust(self, residual: np.ndarray, front: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """Huber cost and IRLS weights of residuals (gtsam's Robust noise model on the whitened norm).

        Args:
            residual: (M, 3) pixel residuals.
            front: (M,) bool, False where the point is behind its camera (weight zero).

        Returns:
            ``(error_px (M,) residual norms in pixels, cost (the graph error), weight (M,) per pixel^2)``.
        """
        error_px = np.linalg.norm(residual, axis=1)
        error = error_px / self._sigma_px
        k = self._huber_k
        cost = float(np.sum(np.where(error <= k, 0.5 * error**2, k * error - 0.5 * k * k)))
        weight = np.where(error <= k, 1.0, k / np.maximum(error, 1e-12)) * front / self._sigma_px**2
        return error_px, cost, weight

    def _levenberg_marquardt(self, estimate, linearise, step, retract):
        """gtsam's LM schedule from ``estimate``.

        Args:
            estimate: the initial variables (any value ``linearise`` and ``retract`` take).
            linearise: ``estimate -> state`` with a ``cost`` attribute.
            step: ``(state, lambda) -> increment``, the damped Gauss-Newton step.
            retract: ``(estimate, increment) -> estimate``.

        Returns:
            ``(estimate, state at it, cost before, iterations run)``.

        Raises:
            np.linalg.LinAlgError: where ``step`` cannot be solved.
        """
        state = linearise(estimate)
        error_before, lam, iterations = state.cost, _LAMBDA_INITIAL, 0
        while iterations < self._max_iterations:
            iterations += 1
            accepted = False
            while lam <= _LAMBDA_MAX:
                trial_estimate = retract(estimate, step(state, lam))
                trial = linearise(trial_estimate)
                if trial.cost <= state.cost:
                    accepted = True
                    break
                lam *= _LAMBDA_FACTOR
            if not accepted:
                break
            decrease = state.cost - trial.cost
            converged = decrease <= max(self._absolute_tolerance, self._relative_tolerance * state.cost)
            estimate, state, lam = trial_estimate, trial, max(lam / _LAMBDA_FACTOR, 1e-12)
            if converged:
                break
        return estimate, state, error_before, iterations


class LocalStereoBA(_StereoBundleAdjuster):
    """Pose-and-structure refinement over a window of held keyframes.

    Args:
        K: 3x3 intrinsics of the rectified pair.
        baseline_m: stereo baseline, metres.
        pixel_sigma_px: standard deviation of one pixel coordinate.
        huber_px: Huber threshold, pixels.
        max_iterations: LM iteration cap.
    """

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

        def retract(estimate, increment):
            (T, points), (dx, dl) = estimate, increment
            return T @ gtsam.Pose3.Expmap(dx).matrix(), points + dl

        try:
            (T, points), state, error_before, iterations = self._levenberg_marquardt(
                (T, points), lambda estimate: linearise(*estimate), self._step, retract
            )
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
        scale = _weak_prior_scale(state.H_ll)
        H_ll_inv = np.linalg.inv(state.H_ll + scale[:, None, None] * np.eye(3))
        information = state.H_pp - (state.H_pl @ H_ll_inv @ state.H_pl.transpose(0, 2, 1)).sum(axis=0)
        return _symmetric_inverse(information)

    def _linearise(self, R, t, points, point_rows, observations, sizes, n) -> _Linearisation:
        """Robust cost and weighted normal equations of M observations, each of a pose ``(R (M, 3, 3),
        t (M, 3))`` and landmark ``point_rows`` (M,); the last ``n`` are the current frame's, in landmark
        order, and the first ones the keyframes' (``sizes`` per keyframe). Residual rows
        ``[u_left, u_right, v]``, the ``u_right`` row zero for a left-only observation. A point behind its
        camera gets gtsam's cheirality error (``2 fx`` per coordinate) and no Jacobian."""
        fx, fy, baseline = self._fx, self._fy, self._baseline_m
        p = np.einsum("mji,mj->mi", R, points[point_rows] - t)  # camera frame
        residual, stereo, front, x, y, z = self._residuals(p, observations)
        _, cost, weight = self._robust(residual, front)
        J = np.zeros((p.shape[0], 3, 3))  # d(pixels) / d(p_cam)
        J[:, 0, 0] = J[:, 1, 0] = fx / z
        J[:, 0, 2] = -fx * x / z**2
        J[:, 1, 2] = -fx * (x - baseline) / z**2
        J[:, 2, 1] = fy / z
        J[:, 2, 2] = -fy * y / z**2
        J[~stereo, 1, :] = 0.0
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
        A = np.concatenate([J[c] @ _skew(p[c]), -J[c]], axis=2)  # (n, 3, 6)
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


@dataclass
class WindowSolution:
    """The refined poses and landmarks of a keyframe window.

    Attributes:
        T_world_cam0: (P, 4, 4) every view's pose (held ones as given).
        landmarks_world_m: (L, 3) refined landmarks.
        covariance: (6 F, 6 F) joint marginal covariance of the F free poses in view order, [rotation rad,
            translation m] per pose, right perturbation (gtsam Pose3 tangent), given the held views; zeros
            when not asked for, NaN when singular.
        error_px: (M,) final reprojection error of each observation (norm of its pixel residual).
        error_before, error_after: the robust cost before and after (gtsam's graph error).
        iterations: LM iterations run.
    """

    T_world_cam0: np.ndarray
    landmarks_world_m: np.ndarray
    covariance: np.ndarray
    error_px: np.ndarray
    error_before: float
    error_after: float
    iterations: int


class WindowStereoBA(_StereoBundleAdjuster):
    """Sliding-window stereo bundle adjustment: several free poses and their landmarks, jointly.

    The graph is the one of :class:`LocalStereoBA` (stereo and left-only reprojection residuals with a
    Huber-robust isotropic pixel noise, gtsam's ``GenericStereoFactor3D`` / ``GenericProjectionFactorCal3_S2``
    costs), with any number of views, each held (the gauge: at least one) or free. Each LM step eliminates
    the landmarks' 3x3 blocks into the free poses' ``6 F x 6 F`` reduced camera system (Schur complement,
    the way g2o / Ceres solve BA), solves it densely and back-substitutes. The per-observation blocks are
    vectorised in numpy and summed per landmark and per pose by sparse indicator products; the pose-landmark
    blocks are held dense (6 F x 3 L), so the elimination is one batched 3x3 product and one small GEMM.
    ``tests/mapping/test_stereo_ba.py`` checks the solution and the covariance against gtsam's LM and
    Marginals on the same graph.

    The constructor takes the arguments of :class:`LocalStereoBA`.
    """

    def solve(
        self,
        T_world_cam0: np.ndarray,
        free: np.ndarray,
        landmarks_world_m: np.ndarray,
        view_index: np.ndarray,
        landmark_index: np.ndarray,
        observations_px: np.ndarray,
        covariance: bool = True,
    ) -> WindowSolution:
        """Refines the free poses and every landmark.

        Args:
            T_world_cam0: (P, 4, 4) initial poses of the views.
            free: (P,) bool, the views to refine; the others are held (at least one must be).
            landmarks_world_m: (L, 3) initial landmarks.
            view_index, landmark_index: (M,) int, the view and the landmark of each observation (a view sees
                a landmark at most once).
            observations_px: (M, 3) ``[u_left, u_right (NaN: none), v]``.
            covariance: also compute the free poses' joint marginal covariance.

        Returns:
            The solution; where no step can be solved (a degenerate system) the initial values, logged.

        Raises:
            ValueError: on inconsistent shapes, an index out of range, or no held view.
        """
        poses = np.array(T_world_cam0, dtype=float).reshape(-1, 4, 4)
        free = np.asarray(free, dtype=bool).reshape(-1)
        points = np.array(landmarks_world_m, dtype=float).reshape(-1, 3)
        views = np.asarray(view_index, dtype=np.int64).reshape(-1)
        rows = np.asarray(landmark_index, dtype=np.int64).reshape(-1)
        observations = np.asarray(observations_px, dtype=float).reshape(-1, 3)
        num_views, num_points, m = poses.shape[0], points.shape[0], views.size
        if free.size != num_views or rows.size != m or observations.shape[0] != m:
            raise ValueError("free, landmark_index and observations_px must match the views and observations")
        if free.all():
            raise ValueError("at least one view must be held (the gauge)")
        if m and (views.min() < 0 or views.max() >= num_views or rows.min() < 0 or rows.max() >= num_points):
            raise ValueError("an observation's view or landmark index is out of range")
        structure = _WindowStructure(free, views, rows, num_points)
        free_views = np.flatnonzero(free)

        def retract(estimate, increment):
            (poses, points), (dx, dl) = estimate, increment
            poses_new = poses.copy()
            for k, view in enumerate(free_views):
                poses_new[view] = poses[view] @ gtsam.Pose3.Expmap(dx[k]).matrix()
            return poses_new, points + dl

        try:
            (poses, points), state, error_before, iterations = self._levenberg_marquardt(
                (poses, points),
                lambda estimate: self._linearise(*estimate, views, rows, observations, structure),
                lambda state, lam: self._step(state, structure, lam),
                retract,
            )
        except np.linalg.LinAlgError as error:  # an indeterminate system (a free view without constraints)
            logger.warning("window BA failed (%s); keeping the initial estimate", error)
            poses0 = np.array(T_world_cam0, dtype=float).reshape(-1, 4, 4)
            points0 = np.array(landmarks_world_m, dtype=float).reshape(-1, 3)
            size = 6 * free_views.size
            return WindowSolution(
                poses0, points0, np.zeros((size, size)), np.full(m, np.inf), np.nan, np.nan, 0
            )
        cov = self._covariance(state, structure) if covariance else np.zeros((6 * free_views.size,) * 2)
        return WindowSolution(
            poses, points, cov, state.error_px, float(error_before), float(state.cost), iterations
        )

    def _linearise(self, poses, points, views, rows, observations, structure) -> _WindowLinearisation:
        """Robust cost and the weighted normal-equation blocks at one estimate (residual rows
        ``[u_left, u_right, v]``, the ``u_right`` row zero for a left-only observation; a point behind its
        camera gets gtsam's cheirality error, ``2 fx`` per coordinate, and no Jacobian)."""
        fx, fy, baseline = self._fx, self._fy, self._baseline_m
        R, t = poses[views, :3, :3], poses[views, :3, 3]
        Rt = R.transpose(0, 2, 1)
        p = (Rt @ (points[rows] - t)[:, :, None])[:, :, 0]  # camera frame
        residual, stereo, front, x, y, z = self._residuals(p, observations)
        error_px, cost, weight = self._robust(residual, front)
        # J = d(pixels)/d(p_cam) has rows j0 = (a, 0, c0), j1 = s (a, 0, c1), j2 = (0, e, c2); the blocks are
        # built from Q = J^T W J and u = J^T W r, element by element (cheaper than stacked 3x3 products):
        # landmark R Q R^T, R u; pose D^T Q D, D^T u with D = d(p_cam)/d(xi) = [[p]x | -I].
        s = stereo.astype(float)
        a, e = fx / z, fy / z
        c0, c1, c2 = -fx * x / z**2, -fx * (x - baseline) / z**2, -fy * y / z**2
        Q = np.zeros((p.shape[0], 3, 3))
        Q[:, 0, 0] = weight * a * a * (1.0 + s)
        Q[:, 0, 2] = Q[:, 2, 0] = weight * a * (c0 + s * c1)
        Q[:, 1, 1] = weight * e * e
        Q[:, 1, 2] = Q[:, 2, 1] = weight * e * c2
        Q[:, 2, 2] = weight * (c0 * c0 + s * c1 * c1 + c2 * c2)
        r0, r1, r2 = residual[:, 0], residual[:, 1], residual[:, 2]
        u = np.stack(
            [weight * a * (r0 + s * r1), weight * e * r2, weight * (c0 * r0 + s * c1 * r1 + c2 * r2)], 1
        )
        RQ = R @ Q
        H_ll = (structure.sum_landmarks @ (RQ @ Rt).reshape(-1, 9)).reshape(-1, 3, 3)
        g_l = structure.sum_landmarks @ (R @ u[:, :, None])[:, :, 0]
        # Observations of free views (rotation, translation tangent).
        f = structure.free_obs
        pf, Qf, uf = p[f], Q[f], u[f]
        P = _skew(pf)
        PQ = P @ Qf
        H_pp_obs = np.empty((pf.shape[0], 6, 6))
        H_pp_obs[:, :3, :3] = -(PQ @ P)
        H_pp_obs[:, :3, 3:] = PQ
        H_pp_obs[:, 3:, :3] = PQ.transpose(0, 2, 1)
        H_pp_obs[:, 3:, 3:] = Qf
        H_pp = (structure.sum_poses @ H_pp_obs.reshape(-1, 36)).reshape(-1, 6, 6)
        u_cross_p = (P @ uf[:, :, None])[:, :, 0]  # p x u = -(u x p)
        g_p = structure.sum_poses @ np.concatenate([-u_cross_p, -uf], axis=1)
        C = RQ[f].transpose(0, 2, 1)  # Q R^T
        H_pl = np.zeros((structure.num_free, points.shape[0], 6, 3))
        H_pl[structure.free_view_of_obs, structure.free_rows] = np.concatenate([-(P @ C), -C], axis=1)
        return _WindowLinearisation(cost, H_pp, H_pl, H_ll, g_p, g_l, error_px)

    def _reduced_system(self, state, structure, lam: float, prior_scale: np.ndarray | None = None):
        """(S (6F, 6F), H_ll^-1 (L, 3, 3), W = H_pl H_ll^-1 (6F, 3L), H_pl (6F, 3L)) of the damped system,
        with H_pl held dense: the landmark elimination is one batched product and one small GEMM."""
        F, L = structure.num_free, state.H_ll.shape[0]
        damping = lam * np.eye(3) if prior_scale is None else prior_scale[:, None, None] * np.eye(3)
        H_ll_inv = _inverse_3x3(state.H_ll + damping)
        W = (state.H_pl @ H_ll_inv[None]).transpose(0, 2, 1, 3).reshape(F * 6, L * 3)
        H_pl = state.H_pl.transpose(0, 2, 1, 3).reshape(F * 6, L * 3)
        S = -(W @ H_pl.T)
        H_pp = state.H_pp + (lam * np.eye(6) if prior_scale is None else 0.0)
        for k in range(F):
            S[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] += H_pp[k]
        return S, H_ll_inv, W, H_pl

    def _step(self, state, structure, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """The damped Gauss-Newton step: (free pose tangents (F, 6), landmark increments (L, 3))."""
        S, H_ll_inv, W, H_pl = self._reduced_system(state, structure, lam)
        rhs = -state.g_p.reshape(-1) + W @ state.g_l.reshape(-1)
        dx = np.linalg.solve(S, rhs)
        coupling = (dx @ H_pl).reshape(-1, 3)
        dl = -(H_ll_inv @ (state.g_l + coupling)[:, :, None])[:, :, 0]
        return dx.reshape(-1, 6), dl

    def _covariance(self, state, structure) -> np.ndarray:
        """Joint marginal covariance of the free poses: the inverse of the reduced camera system at the
        solution. A landmark direction no view constrains (one left-only view: its depth) carries no pose
        information; a weak prior (1e-12 of the block's scale) keeps its block invertible."""
        scale = _weak_prior_scale(state.H_ll)
        S = self._reduced_system(state, structure, 0.0, prior_scale=scale)[0]
        return _symmetric_inverse(S)


@dataclass
class _WindowLinearisation:
    cost: float
    H_pp: np.ndarray  # (F, 6, 6) free pose blocks
    H_pl: np.ndarray  # (F, L, 6, 3) free pose x landmark, dense (zero where a view does not see one)
    H_ll: np.ndarray  # (L, 3, 3)
    g_p: np.ndarray  # (F, 6)
    g_l: np.ndarray  # (L, 3)
    error_px: np.ndarray  # (M,)


class _WindowStructure:
    """Which observation touches which free pose and landmark (constant over the LM iterations), and the
    sparse indicator matrices that sum per-observation blocks into landmarks and free poses."""

    def __init__(self, free: np.ndarray, views: np.ndarray, rows: np.ndarray, num_points: int) -> None:
        free_views = np.flatnonzero(free)
        self.num_free = free_views.size
        slot = np.full(free.size, -1, np.int64)
        slot[free_views] = np.arange(free_views.size)
        self.free_obs = np.flatnonzero(free[views])
        self.free_view_of_obs = slot[views[self.free_obs]]
        self.free_rows = rows[self.free_obs]
        self.sum_landmarks = _indicator(rows, num_points, views.size)
        self.sum_poses = _indicator(self.free_view_of_obs, self.num_free, self.free_obs.size)


def _indicator(target: np.ndarray, rows: int, columns: int) -> sparse.csr_matrix:
    """The (rows, columns) 0/1 matrix that sums column j into row ``target[j]`` (built as CSR directly)."""
    target = np.asarray(target, dtype=np.int64)
    indptr = np.zeros(rows + 1, np.int64)
    np.cumsum(np.bincount(target, minlength=rows), out=indptr[1:])
    return sparse.csr_matrix(
        (np.ones(columns), np.argsort(target, kind="stable"), indptr), shape=(rows, columns)
    )


def _inverse_3x3(A: np.ndarray) -> np.ndarray:
    """Inverses of a stack (N, 3, 3) by the adjugate (numpy's batched inverse costs ~1 us a matrix).

    Raises:
        np.linalg.LinAlgError: when a matrix is singular.
    """
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    co = np.empty_like(A)
    co[:, 0, 0], co[:, 0, 1], co[:, 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    co[:, 1, 0], co[:, 1, 1], co[:, 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    co[:, 2, 0], co[:, 2, 1], co[:, 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    scale = np.abs(A).reshape(-1, 9).max(axis=1) ** 3
    if not np.all(np.abs(det) > 1e-14 * scale):
        raise np.linalg.LinAlgError("singular 3x3 block")
    return co / det[:, None, None]


def _skew(p: np.ndarray) -> np.ndarray:
    """The cross-product matrices ``[p]x`` (N, 3, 3) of a stack of vectors (N, 3)."""
    P = np.zeros((p.shape[0], 3, 3))
    P[:, 0, 1], P[:, 0, 2], P[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    P -= P.transpose(0, 2, 1)
    return P


def _weak_prior_scale(H_ll: np.ndarray) -> np.ndarray:
    """(L,) the weak prior (1e-12 of each landmark block's (L, 3, 3) trace, plus 1e-12) that keeps a block
    with an unconstrained direction invertible for a covariance."""
    return 1e-12 * np.trace(H_ll, axis1=1, axis2=2) + 1e-12


def _symmetric_inverse(information: np.ndarray) -> np.ndarray:
    """The symmetrised inverse of the symmetrised square ``information``; all NaN where it is singular."""
    try:
        cov = np.linalg.inv(0.5 * (information + information.T))
    except np.linalg.LinAlgError:
        return np.full(information.shape, np.nan)
    return 0.5 * (cov + cov.T)

"""Stereo visual odometry front end: keyframe-to-frame motion of cam0 from a rectified stereo pair.

Per frame: FAST corners spread over a grid, KLT tracking (forward-backward checked, seeded by a
constant-velocity prediction), left-right KLT matching on the rectified row, triangulation ``z = f B / d``,
RANSAC PnP of the keyframe's 3D points against the current left image, then a robust (Huber) least-squares
refinement of the pose on the reprojection errors in both current images. A new keyframe is taken when the
tracks thin out or the parallax grows; its points are re-triangulated from the current stereo pair.

Frames: every pose is of cam0's *rectified* optical frame (x right, y down, z forward). For a rig that is
already rectified (KITTI, the simulator) that is cam0 itself; for a raw rig (EuRoC) the rectified cam0 differs
from the raw one by the rectification rotation: :attr:`StereoOdometry.rig` is the rectified rig whose
``cam0.T_body_cam`` places it on the body.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mapping.calibration import StereoRig
from mapping.calibration_io import rectify_rig
from mapping.features import (
    detect_features,
    image_is_usable,
    match_stereo,
    to_grey,
    track_klt,
    triangulate_rectified,
)
from mapping.frames import invert_transform, make_transform
from mapping.messages import StereoFrame

logger = logging.getLogger(__name__)

LOST_COVARIANCE = np.diag([1.0] * 3 + [100.0] * 3)  # rad^2, m^2: "no information" for a fused estimator


class VoStatus(enum.Enum):
    """Quality of one front-end result."""

    OK = "ok"
    FEW_FEATURES = "few_features"
    LOST = "lost"


class VoConfig(BaseModel):
    """Front-end settings (pixels of the rectified images, metres, seconds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cell_px: int = Field(48, ge=8, description="feature grid cell side")
    per_cell: int = Field(4, ge=1, description="target features per grid cell")
    fast_threshold: int = Field(15, ge=1, le=255)
    klt_window_px: int = Field(21, ge=5)
    klt_levels: int = Field(3, ge=0, le=6)
    fb_max_px: float = Field(0.5, gt=0.0, description="forward-backward check distance")
    stereo_window_px: int = Field(15, ge=5)
    stereo_levels: int = Field(3, ge=0, le=6)
    stereo_max_row_error_px: float = Field(1.0, gt=0.0)
    min_disparity_px: float = Field(1.0, gt=0.0)
    max_depth_baselines: float = Field(
        60.0, gt=1.0, description="points farther than this x baseline are dropped"
    )
    pnp_reprojection_px: float = Field(1.5, gt=0.0, description="RANSAC inlier threshold")
    pnp_iterations: int = Field(100, ge=10)
    inlier_px: float = Field(1.5, gt=0.0, description="final inlier threshold after refinement")
    huber_px: float = Field(1.0, gt=0.0)
    pixel_sigma_px: float = Field(0.5, gt=0.0, description="floor of the reprojection noise in covariance")
    min_inliers: int = Field(15, ge=6, description="below this the frame is LOST")
    few_inliers: int = Field(50, ge=6, description="below this the frame is FEW_FEATURES")
    keyframe_min_inliers: int = Field(150, ge=6, description="take a keyframe when fewer inliers remain")
    keyframe_inlier_ratio: float = Field(0.6, gt=0.0, le=1.0, description="... or fewer than this share")
    keyframe_parallax_px: float = Field(12.0, gt=0.0, description="... or the median parallax exceeds this")
    keyframe_max_interval_s: float = Field(2.0, gt=0.0)
    max_prediction_gap_s: float = Field(1.0, gt=0.0, description="no motion prediction over longer gaps")


@dataclass
class VoResult:
    """The front end's answer for one stereo frame.

    Attributes:
        t_ns: frame time, ns.
        T_prev_curr_cam0: 4x4 motion of (rectified) cam0 from the keyframe ``keyframe_t_ns`` to this frame.
        covariance_6x6: covariance of that motion's [rotation rad, translation m] (gtsam Pose3 tangent,
            right perturbation ``T = T_est * Exp(xi)``).
        is_keyframe: this frame became the new keyframe (later results are relative to it).
        status: quality of the estimate.
        num_inliers: PnP inliers after refinement.
        num_tracked: points tracked from the previous frame.
        median_parallax_px: median image displacement of the inliers since the keyframe, pixels.
        keyframe_t_ns: time of the keyframe the motion is relative to.
    """

    t_ns: int
    T_prev_curr_cam0: np.ndarray
    covariance_6x6: np.ndarray
    is_keyframe: bool
    status: VoStatus
    num_inliers: int
    num_tracked: int
    median_parallax_px: float
    keyframe_t_ns: int


@dataclass
class _Keyframe:
    t_ns: int
    T_world_cam0: np.ndarray
    points_cam: np.ndarray  # (N, 3) in the keyframe's cam0
    points_px: np.ndarray  # (N, 2) where they were seen in the keyframe's left image


def _scaled_motion(T: np.ndarray, ratio: float) -> np.ndarray:
    """The motion ``T`` with rotation vector and translation scaled by ``ratio`` (constant velocity)."""
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec() * ratio
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), T[:3, 3] * ratio)


class StereoOdometry:
    """Stereo VO front end.

    Args:
        rig: the stereo calibration; a raw rig is rectified internally (:attr:`rig` is the rectified one).
        config: settings; defaults when None.
    """

    def __init__(self, rig: StereoRig, config: VoConfig | None = None) -> None:
        self.config = config or VoConfig()
        self.rectification = rectify_rig(rig)
        self.rig = self.rectification.rig
        self.raw_rig = rig
        self._K = self.rig.cam0.K
        self._baseline_m = self.rig.baseline_m
        self._T_world_cam0 = np.eye(4)
        self._keyframe: _Keyframe | None = None
        self._track_px = np.zeros((0, 2), np.float32)
        self._prev_pyramid: list[np.ndarray] | None = None
        self._prev_t_ns: int | None = None
        self._T_kf_prev = np.eye(4)
        self._velocity: tuple[np.ndarray, int] | None = None  # (T_prev_curr, dt_ns) of the last good step
        self.counts = {status: 0 for status in VoStatus}

    # ------------------------------------------------------------------------------------------- pose
    @property
    def T_world_cam0(self) -> np.ndarray:
        """Accumulated pose of rectified cam0 (world = first cam0 frame unless :meth:`set_initial_pose`)."""
        return self._T_world_cam0.copy()

    def set_initial_pose(self, T_world_cam0: np.ndarray) -> None:
        """Places the trajectory: the current (or first) frame's cam0 is at ``T_world_cam0``."""
        T_world_cam0 = np.asarray(T_world_cam0, dtype=float)
        if T_world_cam0.shape != (4, 4):
            raise ValueError(f"T_world_cam0 must be 4x4, got {T_world_cam0.shape}")
        if self._keyframe is not None:
            self._keyframe.T_world_cam0 = T_world_cam0 @ invert_transform(self._T_kf_prev)
        self._T_world_cam0 = T_world_cam0.copy()

    # ---------------------------------------------------------------------------------------- process
    def process(self, frame: StereoFrame) -> VoResult:
        """Estimates the motion of cam0 from the current keyframe to ``frame``.

        Bad images (black, saturated, flat, or a failure inside OpenCV) never raise: they give a LOST or
        FEW_FEATURES result with a large covariance, and the next usable frame is tracked from the last
        usable one.

        Raises:
            ValueError: when the images do not have the rig's size.
        """
        cam = self.raw_rig.cam0
        if frame.image_left.shape[:2] != (cam.height_px, cam.width_px):
            raise ValueError(
                f"image shape {frame.image_left.shape[:2]} does not match the rig "
                f"({cam.height_px}, {cam.width_px})"
            )
        left, right = self.rectification.rectify(to_grey(frame.image_left), to_grey(frame.image_right))
        if not (image_is_usable(left) and image_is_usable(right)):
            logger.debug("frame %d: black, saturated or flat image", frame.t_ns)
            return self._unusable(frame.t_ns)
        try:
            result = self._process(frame.t_ns, left, right)
        except cv2.error as error:  # a corrupt image or a degenerate geometry inside OpenCV
            logger.warning("frame %d: OpenCV failed (%s); frame skipped", frame.t_ns, error)
            result = self._unusable(frame.t_ns)
        return result

    def _finish(self, result: VoResult) -> VoResult:
        self.counts[result.status] += 1
        return result

    def _predict(self, t_ns: int) -> np.ndarray:
        """Constant-velocity guess of the motion from the last good frame to ``t_ns``."""
        if self._velocity is None or self._prev_t_ns is None:
            return np.eye(4)
        T, dt_ns = self._velocity
        gap_ns = t_ns - self._prev_t_ns
        if dt_ns <= 0 or gap_ns <= 0 or gap_ns > self.config.max_prediction_gap_s * 1e9:
            return np.eye(4)
        return _scaled_motion(T, gap_ns / dt_ns)

    def _unusable(self, t_ns: int) -> VoResult:
        keyframe_t_ns = self._keyframe.t_ns if self._keyframe is not None else t_ns
        T_kf_curr = self._T_kf_prev @ self._predict(t_ns)
        if self._keyframe is not None:
            self._T_world_cam0 = self._keyframe.T_world_cam0 @ T_kf_curr
        return self._finish(
            VoResult(t_ns, T_kf_curr, LOST_COVARIANCE.copy(), False, VoStatus.LOST, 0, 0, 0.0, keyframe_t_ns)
        )

    def _process(self, t_ns: int, left: np.ndarray, right: np.ndarray) -> VoResult:
        c = self.config
        pyramid_left, pyramid_right = left, right  # OpenCV's Python LK builds its pyramids per call
        if self._keyframe is None:
            return self._start(t_ns, pyramid_left, pyramid_right)
        keyframe = self._keyframe
        T_prev_pred = self._predict(t_ns)
        T_kf_pred = self._T_kf_prev @ T_prev_pred
        points = keyframe.points_cam
        T_pred_kf = invert_transform(T_kf_pred)
        predicted_cam = points @ T_pred_kf[:3, :3].T + T_pred_kf[:3, 3]
        predicted_px = None
        if np.all(predicted_cam[:, 2] > 0.1):
            predicted_px = (predicted_cam @ self._K.T)[:, :2] / predicted_cam[:, 2:3]
        tracked_px, good = track_klt(
            self._prev_pyramid, pyramid_left, self._track_px, c.klt_window_px, c.klt_levels, c.fb_max_px,
            predicted_px=predicted_px,
        )  # fmt: skip
        num_tracked = int(good.sum())
        index = np.flatnonzero(good)
        estimate = None
        if num_tracked >= c.min_inliers:
            estimate = self._estimate(
                points[index], tracked_px[index], T_kf_pred, pyramid_left, pyramid_right
            )
        if estimate is None:
            return self._lose(t_ns, T_kf_pred, num_tracked, pyramid_left, pyramid_right)
        T_kf_curr, covariance, inlier_mask, disparity, stereo_good = estimate
        inliers = index[inlier_mask]
        num_inliers = inliers.size
        parallax = float(np.median(np.linalg.norm(tracked_px[inliers] - keyframe.points_px[inliers], axis=1)))
        status = VoStatus.OK if num_inliers >= c.few_inliers else VoStatus.FEW_FEATURES
        if num_inliers < c.min_inliers:
            return self._lose(t_ns, T_kf_pred, num_tracked, pyramid_left, pyramid_right)
        dt_ns = t_ns - self._prev_t_ns
        self._velocity = (invert_transform(self._T_kf_prev) @ T_kf_curr, dt_ns)
        self._T_world_cam0 = keyframe.T_world_cam0 @ T_kf_curr
        make_keyframe = (
            num_inliers < c.keyframe_min_inliers
            or num_inliers < c.keyframe_inlier_ratio * keyframe.points_cam.shape[0]
            or parallax > c.keyframe_parallax_px
            or (t_ns - keyframe.t_ns) > c.keyframe_max_interval_s * 1e9
        )
        result = VoResult(
            t_ns, T_kf_curr, covariance, make_keyframe, status, int(num_inliers), num_tracked, parallax,
            keyframe.t_ns,
        )  # fmt: skip
        if make_keyframe:
            keep = inlier_mask & stereo_good
            self._new_keyframe(
                t_ns,
                self._T_world_cam0,
                tracked_px[index[keep]],
                disparity[keep],
                pyramid_left,
                pyramid_right,
            )
        else:
            self._track_px = tracked_px[inliers]
            keyframe.points_cam = keyframe.points_cam[inliers]
            keyframe.points_px = keyframe.points_px[inliers]
            self._T_kf_prev = T_kf_curr
        self._prev_pyramid = pyramid_left
        self._prev_t_ns = t_ns
        return self._finish(result)

    # ----------------------------------------------------------------------------------- keyframes
    def _start(self, t_ns: int, pyramid_left, pyramid_right) -> VoResult:
        count = self._new_keyframe(
            t_ns, self._T_world_cam0, np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
            pyramid_left, pyramid_right,
        )  # fmt: skip
        self._prev_pyramid = pyramid_left
        self._prev_t_ns = t_ns
        c = self.config
        status = VoStatus.OK if count >= c.few_inliers else VoStatus.FEW_FEATURES
        if count < c.min_inliers:
            status = VoStatus.LOST
            self._keyframe = None  # try again on the next frame
        return self._finish(
            VoResult(t_ns, np.eye(4), np.zeros((6, 6)), True, status, count, count, 0.0, t_ns)
        )

    def _lose(
        self, t_ns: int, T_kf_pred: np.ndarray, num_tracked: int, pyramid_left, pyramid_right
    ) -> VoResult:
        """Tracking failed: report the prediction with no information and restart from this frame."""
        keyframe_t_ns = self._keyframe.t_ns
        self._T_world_cam0 = self._keyframe.T_world_cam0 @ T_kf_pred
        self._velocity = None
        self._new_keyframe(
            t_ns, self._T_world_cam0, np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
            pyramid_left, pyramid_right,
        )  # fmt: skip
        self._prev_pyramid = pyramid_left
        self._prev_t_ns = t_ns
        return self._finish(
            VoResult(
                t_ns,
                T_kf_pred,
                LOST_COVARIANCE.copy(),
                True,
                VoStatus.LOST,
                0,
                num_tracked,
                0.0,
                keyframe_t_ns,
            )
        )

    def _new_keyframe(
        self, t_ns: int, T_world_cam0: np.ndarray, kept_px: np.ndarray, kept_disparity: np.ndarray,
        pyramid_left, pyramid_right,
    ) -> int:  # fmt: skip
        """Makes the current frame the keyframe: kept stereo points plus new corners matched left-right."""
        c = self.config
        new_px = detect_features(pyramid_left, kept_px, c.cell_px, c.per_cell, c.fast_threshold)
        if new_px.shape[0]:
            if kept_px.shape[0] >= 3:
                _, nearest = cKDTree(kept_px).query(new_px, k=1)
                guess = kept_disparity[nearest]
            else:
                guess = np.full(new_px.shape[0], self._K[0, 0] * self._baseline_m / 10.0, np.float32)
            disparity, good = self._match(pyramid_left, pyramid_right, new_px, guess)
            kept_px = np.concatenate([kept_px, new_px[good]])
            kept_disparity = np.concatenate([kept_disparity, disparity[good]])
        points = triangulate_rectified(kept_px, kept_disparity, self._K, self._baseline_m)
        self._keyframe = _Keyframe(t_ns, T_world_cam0.copy(), points, kept_px.copy())
        self._track_px = kept_px.astype(np.float32)
        self._T_kf_prev = np.eye(4)
        return int(points.shape[0])

    def _match(self, pyramid_left, pyramid_right, points_px, guess_px) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        max_disparity = min(0.5 * self.rig.cam0.width_px, self._K[0, 0] * self._baseline_m / 0.5)
        min_disparity = max(c.min_disparity_px, self._K[0, 0] / c.max_depth_baselines)
        return match_stereo(
            pyramid_left, pyramid_right, points_px, guess_px, c.stereo_window_px, c.stereo_levels,
            c.stereo_max_row_error_px, c.fb_max_px, min_disparity, max_disparity,
        )  # fmt: skip

    # ----------------------------------------------------------------------------------- estimation
    def _estimate(
        self, points_kf: np.ndarray, pixels: np.ndarray, T_kf_pred: np.ndarray, pyramid_left, pyramid_right
    ):
        """RANSAC PnP, left-right matching of the current points, then stereo refinement.

        Returns:
            (T_kf_curr, covariance 6x6, inlier mask, disparity, stereo-good mask) or None on failure.
        """
        c = self.config
        T_pred_kf = invert_transform(T_kf_pred)
        rvec0 = cv2.Rodrigues(T_pred_kf[:3, :3])[0]
        tvec0 = T_pred_kf[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, ransac_inliers = cv2.solvePnPRansac(
            points_kf.astype(np.float64), pixels.astype(np.float64), self._K, None, rvec0, tvec0,
            useExtrinsicGuess=True, iterationsCount=c.pnp_iterations, reprojectionError=c.pnp_reprojection_px,
            confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE,
        )  # fmt: skip
        if not ok or ransac_inliers is None or len(ransac_inliers) < c.min_inliers:
            return None
        R = cv2.Rodrigues(rvec)[0]
        T_curr_kf = make_transform(R, tvec.reshape(3))
        points_curr = points_kf @ R.T + tvec.reshape(3)
        in_front = points_curr[:, 2] > 0.1
        guess = np.where(in_front, self._K[0, 0] * self._baseline_m / np.maximum(points_curr[:, 2], 0.1), 0.0)
        disparity, stereo_good = self._match(pyramid_left, pyramid_right, pixels, guess.astype(np.float32))
        candidates = np.zeros(points_kf.shape[0], bool)
        candidates[ransac_inliers.reshape(-1)] = True
        T_kf_curr, covariance = self._refine(
            invert_transform(T_curr_kf), points_kf[candidates], pixels[candidates],
            disparity[candidates], stereo_good[candidates],
        )  # fmt: skip
        T_curr_kf = invert_transform(T_kf_curr)
        points_curr = points_kf @ T_curr_kf[:3, :3].T + T_curr_kf[:3, 3]
        z = points_curr[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = (points_curr @ self._K.T)[:, :2] / z[:, None]
        error = np.linalg.norm(projected - pixels, axis=1)
        inliers = (z > 0.1) & (error < c.inlier_px)
        return T_kf_curr, covariance, inliers, disparity, stereo_good

    def _refine(self, T0_kf_curr: np.ndarray, points_kf, pixels, disparity, stereo_good):
        """Robust least squares (scipy, Huber) on the reprojection in both current images.

        The pose is ``T_kf_curr = T0 * [R(w) | v]`` with ``x = [w, v]``, so that the covariance of x at the
        solution is the right-perturbation covariance in gtsam's Pose3 tangent order (rotation first).
        """
        c = self.config
        Y = (points_kf - T0_kf_curr[:3, 3]) @ T0_kf_curr[:3, :3]  # points in the initial current frame
        K = self._K
        right_px = pixels[stereo_good].astype(np.float64).copy()
        right_px[:, 0] -= disparity[stereo_good]
        pixels = pixels.astype(np.float64)
        offset = np.array([self._baseline_m, 0.0, 0.0])

        def residuals(x: np.ndarray) -> np.ndarray:
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            p = (Y - x[3:]) @ R  # R^T (Y - v) for every row
            z = np.maximum(p[:, 2], 1e-3)
            left = (
                np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1) - pixels
            )
            q = p[stereo_good] - offset
            zq = np.maximum(q[:, 2], 1e-3)
            right = np.stack([K[0, 0] * q[:, 0] / zq + K[0, 2], K[1, 1] * q[:, 1] / zq + K[1, 2]], axis=1)
            return np.concatenate([left.ravel(), (right - right_px).ravel()])

        solution = least_squares(
            residuals, np.zeros(6), loss="huber", f_scale=c.huber_px, method="trf", x_scale=1.0,
            max_nfev=30, xtol=1e-8, ftol=1e-8,
        )  # fmt: skip
        x = solution.x
        J = solution.jac
        dof = max(J.shape[0] - 6, 1)
        sigma2 = max(2.0 * solution.cost / dof, c.pixel_sigma_px**2)
        try:
            covariance = np.linalg.inv(J.T @ J) * sigma2
        except np.linalg.LinAlgError:
            covariance = LOST_COVARIANCE.copy()
        delta = make_transform(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])
        return T0_kf_curr @ delta, 0.5 * (covariance + covariance.T)

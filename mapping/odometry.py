"""Stereo visual odometry front end: keyframe-to-frame motion of cam0 from a rectified stereo pair.

Per frame: KLT tracking of the landmarks (seeded by a constant-velocity or gyro prediction), RANSAC PnP of
their world positions against the current left image, then a motion-only refinement of the pose against the
landmarks. A new keyframe is taken when the tracks thin out or the parallax grows; there the tracks are
re-found from each landmark's first keyframe in the window (a frame-to-frame KLT chain drifts), matched
left-right on the rectified row (KLT, then a row NCC fit), new FAST corners (spread over a grid) added and
triangulated from the pair (``z = f B / d``), and the local map is adjusted: a sliding-window stereo BA
(:class:`mapping.stereo_ba.WindowStereoBA`) over the last ``ba_window_keyframes`` keyframes (the oldest
held: the gauge), the new keyframe and every landmark two of them saw, jointly. The window is bounded by
dropping its oldest keyframe (held fixed, not marginalised). The moved keyframes and landmarks are what the
next frames track against; each keyframe keeps the pose reported for it, from which later motions are
reported, so the reported motions chain over the reported poses (:attr:`VoResult.T_prev_curr_cam0`).
A window BA that would move a keyframe implausibly far is refused (logged) and the new pose is refined
alone against the held window.

Frames: every pose is of cam0's *rectified* optical frame (x right, y down, z forward). For a rig that is
already rectified (KITTI, the simulator) that is cam0 itself; for a raw rig (EuRoC) the rectified cam0 differs
from the raw one by the rectification rotation: :attr:`StereoOdometry.rig` is the rectified rig whose
``cam0.T_body_cam`` places it on the body.
"""

from __future__ import annotations

import enum
import logging
from collections import Counter, deque
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from mapping.calibration import StereoRig
from mapping.calibration_io import rectify_rig
from mapping.features import (
    detect_features,
    image_is_usable,
    match_stereo,
    refine_disparity_ncc,
    to_grey,
    track_klt,
    triangulate_rectified,
)
from mapping.frames import invert_transform, make_transform
from mapping.messages import StereoFrame
from mapping.stereo_ba import (
    BaSolution,
    KeyframeObservations,
    LocalStereoBA,
    WindowStereoBA,
    refine_pose_motion_only,
)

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

    cell_px: int = Field(48, ge=8, description="feature grid cell side (when max_features is None)")
    max_features: int | None = Field(
        500, ge=20, description="feature budget: sets the grid cell side from the image size and per_cell"
    )
    features_per_megapixel: float | None = Field(
        1100.0, gt=0.0, description="budget from the image area, within [min_features, max_features]"
    )
    min_features: int = Field(300, ge=20, description="floor of the area-scaled budget")
    per_cell: int = Field(4, ge=1, description="target features per grid cell")
    fast_threshold: int = Field(15, ge=1, le=255)
    klt_window_px: int = Field(15, ge=5)
    klt_levels: int = Field(2, ge=0, le=6)
    fb_max_px: float = Field(0.5, gt=0.0, description="forward-backward check distance")
    stereo_window_px: int = Field(11, ge=5)
    stereo_levels: int = Field(2, ge=0, le=6)
    stereo_max_row_error_px: float = Field(1.0, gt=0.0)
    min_disparity_px: float = Field(1.0, gt=0.0)
    max_depth_baselines: float = Field(
        60.0, gt=1.0, description="points farther than this x baseline are dropped (but see far_*)"
    )
    far_depth_baselines: float = Field(
        150.0, gt=1.0, description="depth limit (x baseline) when near points are scarce"
    )
    far_points_below: int = Field(
        150, ge=0, description="a pair with fewer near stereo matches than this also keeps its far ones"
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
    klt_backward_check: bool = Field(False, description="forward-backward check of the temporal tracks")
    stereo_backward_check: bool = Field(False, description="forward-backward check of the right matches")
    stereo_ncc_half_window_px: int = Field(
        5, ge=0, le=15, description="half side of the NCC patch refining each right match; 0: KLT only"
    )
    stereo_ncc_min_score: float = Field(0.5, ge=-1.0, le=1.0, description="NCC below this: no right match")
    stereo_ncc_max_shift_px: float = Field(1.0, gt=0.0, description="NCC moving a match further: rejected")
    recovery_klt_window_px: int = Field(21, ge=5, description="KLT window of the retry after a failed pose")
    recovery_extra_levels: int = Field(2, ge=0, le=4, description="extra pyramid levels of that retry")
    ba_every_frame: bool = Field(
        False, description="local BA (with right matching) on every frame, not only on keyframes"
    )
    motion_only_iterations: int = Field(4, ge=1, le=20, description="Gauss-Newton steps between keyframes")
    ba_window_keyframes: int = Field(4, ge=1, le=20, description="keyframes in the local stereo BA window")
    ba_iterations: int = Field(3, ge=1, le=50, description="Levenberg-Marquardt iteration cap of the BA")
    window_outlier_px: float = Field(
        4.0, gt=0.0, description="a keyframe observation the window BA leaves this far off is dropped"
    )
    anchor_tracks: bool = Field(
        True, description="at a keyframe, re-find tracked landmarks from their first keyframe in the window"
    )
    anchor_max_px: float = Field(2.0, gt=0.0, description="... kept only this close to the chained track")
    anchor_window_px: int = Field(15, ge=5, description="KLT window of that re-finding")
    window_max_correction_m: float = Field(
        0.3, gt=0.0, description="a window BA moving a keyframe further than this is refused (logged)"
    )
    window_max_correction_deg: float = Field(3.0, gt=0.0, description="... or turning one more than this")
    ba_joint: bool = Field(
        True, description="a keyframe's BA also frees the window's keyframe poses (all but the oldest)"
    )


@dataclass
class StereoObservations:
    """What one keyframe saw, for a back end that keeps its own landmarks (rectified cam0 image, pixels).

    Attributes:
        landmark_ids: (M,) int64 ids of the landmarks the keyframe kept and created (stable across results).
        observations_px: (M, 3) ``[u_left, u_right, v]``; ``u_right`` is NaN where no right match was kept.
    """

    landmark_ids: np.ndarray
    observations_px: np.ndarray


@dataclass
class VoResult:
    """The front end's answer for one stereo frame.

    Attributes:
        t_ns: frame time, ns.
        T_prev_curr_cam0: 4x4 motion of (rectified) cam0 from the keyframe ``keyframe_t_ns`` to this frame:
            from the pose reported for that keyframe (its result's pose), which a later window BA may have
            moved; so ``reported keyframe pose @ T_prev_curr_cam0`` is this frame's reported pose.
        covariance_6x6: covariance of that motion's [rotation rad, translation m] (gtsam Pose3 tangent,
            right perturbation ``T = T_est * Exp(xi)``); on a keyframe, of the motion between the window BA's
            estimates of both frames, from their joint marginal.
        is_keyframe: this frame became the new keyframe (later results are relative to it).
        status: quality of the estimate.
        num_inliers: PnP inliers after refinement.
        num_tracked: points tracked from the previous frame.
        median_parallax_px: median image displacement of the inliers since the keyframe, pixels.
        keyframe_t_ns: time of the keyframe the motion is relative to.
        keyframe_observations: on a keyframe result, the landmarks that keyframe holds (ids and rectified
            stereo pixels); None on other results.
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
    keyframe_observations: StereoObservations | None = None


@dataclass
class _Keyframe:
    t_ns: int
    T_world_cam0: np.ndarray  # the current estimate (the window BA moves it)
    landmark_ids: np.ndarray  # (M,) ids of the landmarks it saw
    observations_px: np.ndarray  # (M, 3) [u_left, u_right (NaN: none), v]
    T_world_cam0_reported: np.ndarray  # the pose reported when it was made: later motions start from it
    image: np.ndarray | None = None  # rectified left image (re-anchoring tracks to their first view)


@dataclass
class _WindowUpdate:
    """What a window BA changes, applied once its frame is accepted."""

    poses: np.ndarray  # (K, 4, 4) new estimates of the window's keyframes, oldest first
    landmark_ids: np.ndarray  # (L,) the landmarks it refined
    landmarks_world_m: np.ndarray  # (L, 3)
    keep: list[np.ndarray]  # per keyframe, (M_k,) bool: its observations that stay

    def apply(self, window: deque, landmarks: dict[int, np.ndarray]) -> None:
        for keyframe, T, keep in zip(window, self.poses, self.keep, strict=True):
            keyframe.T_world_cam0 = T
            keyframe.landmark_ids = keyframe.landmark_ids[keep]
            keyframe.observations_px = keyframe.observations_px[keep]
        landmarks.update(zip(self.landmark_ids.tolist(), self.landmarks_world_m, strict=True))


def _largest_correction(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """The largest change between two stacks (K, 4, 4) of poses: (translation m, rotation deg)."""
    if before.shape[0] == 0:
        return 0.0, 0.0
    moved_m = float(np.max(np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1)))
    R_delta = before[:, :3, :3].transpose(0, 2, 1) @ after[:, :3, :3]
    cos = np.clip((np.trace(R_delta, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return moved_m, float(np.degrees(np.max(np.arccos(cos))))


def _scaled_motion(T: np.ndarray, ratio: float) -> np.ndarray:
    """The motion ``T`` with rotation vector and translation scaled by ``ratio`` (constant velocity)."""
    rotvec = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0] * ratio
    return make_transform(cv2.Rodrigues(rotvec)[0], T[:3, 3] * ratio)


class StereoOdometry:
    """Stereo VO front end with a local stereo bundle adjustment over the last keyframes.

    Args:
        rig: the stereo calibration; a raw rig is rectified internally (:attr:`rig` is the rectified one).
        config: settings; defaults when None.
    """

    accepts_rotation_prior = True  # process() takes R_prev_curr_cam0_prior (the Estimator passes the gyro)

    def __init__(self, rig: StereoRig, config: VoConfig | None = None) -> None:
        self.config = config or VoConfig()
        self.rectification = rectify_rig(rig)
        self.rig = self.rectification.rig
        self.raw_rig = rig
        self._K = self.rig.cam0.K
        self._baseline_m = self.rig.baseline_m
        c = self.config
        self._cell_px = c.cell_px
        if c.max_features is not None:
            area_px = self.rig.cam0.width_px * self.rig.cam0.height_px
            # Per-frame cost grows with the feature count: smaller images get a smaller budget (a 640x480
            # frame ~340, KITTI's 1226x370 the full 500), never fewer than min_features.
            budget = float(c.max_features)
            if c.features_per_megapixel is not None:
                budget = min(budget, max(c.min_features, c.features_per_megapixel * area_px * 1e-6))
            self._cell_px = max(8, round(float(np.sqrt(area_px * c.per_cell / budget))))
        self._ba = LocalStereoBA(self._K, self._baseline_m, c.pixel_sigma_px, c.huber_px, c.ba_iterations)
        self._window_ba = WindowStereoBA(
            self._K, self._baseline_m, c.pixel_sigma_px, c.huber_px, c.ba_iterations
        )
        self._T_world_cam0 = np.eye(4)
        self._window: deque[_Keyframe] = deque(maxlen=c.ba_window_keyframes)
        self._landmarks: dict[int, np.ndarray] = {}  # id -> world point, for the landmarks the window saw
        self._next_id = 0
        self._track_ids = np.zeros(0, np.int64)
        self._track_px = np.zeros((0, 2), np.float32)
        self._track_kf_px = np.zeros((0, 2), np.float32)  # where each track was seen in the keyframe
        self._prev_image: np.ndarray | None = None
        self._prev_t_ns: int | None = None
        self._T_kf_prev = np.eye(4)
        self._velocity: tuple[np.ndarray, int] | None = None  # (T_prev_curr, dt_ns) of the last good step
        self.counts = {status: 0 for status in VoStatus}
        self.recoveries = 0  # frames tracked by the wide-search retry after a failed pose
        self.window_refusals = 0  # keyframes whose window BA was refused (a keyframe would move too far)
        self.loss_reasons: Counter = Counter()  # why frames were LOST: "few_tracks", "pnp", "few_inliers"
        self.prior_frames = 0  # frames tracked with a rotation prior
        # Rotation of cam0 from the last tracked frame to now, chained from the priors of the frames since
        # (None: some frame came without a prior, so it is unknown).
        self._R_prev_now: np.ndarray | None = np.eye(3)

    @property
    def _keyframe(self) -> _Keyframe | None:
        return self._window[-1] if self._window else None

    # ------------------------------------------------------------------------------------------- pose
    @property
    def T_world_cam0(self) -> np.ndarray:
        """Accumulated pose of rectified cam0 (world = first cam0 frame unless :meth:`set_initial_pose`)."""
        return self._T_world_cam0.copy()

    def set_initial_pose(self, T_world_cam0: np.ndarray) -> None:
        """Places the trajectory: the current (or first) frame's cam0 is at ``T_world_cam0``.

        The keyframes and landmarks already held move rigidly with it.
        """
        T_world_cam0 = np.asarray(T_world_cam0, dtype=float)
        if T_world_cam0.shape != (4, 4):
            raise ValueError(f"T_world_cam0 must be 4x4, got {T_world_cam0.shape}")
        correction = T_world_cam0 @ invert_transform(self._T_world_cam0)
        for keyframe in self._window:
            keyframe.T_world_cam0 = correction @ keyframe.T_world_cam0
            keyframe.T_world_cam0_reported = correction @ keyframe.T_world_cam0_reported
        for landmark_id, point in self._landmarks.items():
            self._landmarks[landmark_id] = correction[:3, :3] @ point + correction[:3, 3]
        self._T_world_cam0 = T_world_cam0.copy()

    # ---------------------------------------------------------------------------------------- process
    def process(self, frame: StereoFrame, R_prev_curr_cam0_prior: np.ndarray | None = None) -> VoResult:
        """Estimates the motion of cam0 from the current keyframe to ``frame``.

        A rotation prior (e.g. the gyro integrated since the previous frame) replaces the constant-velocity
        guess of the rotation: it seeds the KLT search (landmarks projected at the predicted pose, so a fast
        yaw or a braking pitch does not move the image past the search window) and the PnP. Without it the
        front end predicts on constant velocity, as before.

        Args:
            frame: the stereo pair.
            R_prev_curr_cam0_prior: optional 3x3 rotation of (rectified) cam0 from the previous frame given
                to :meth:`process` to this one (``R_prev_curr``: maps current-frame coordinates to the
                previous frame's). A non-finite or non-rotation matrix is ignored (logged).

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
        self._chain_prior(R_prev_curr_cam0_prior)
        if R_prev_curr_cam0_prior is not None:
            self.prior_frames += 1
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

    def _reported_motion(self, T_world_curr: np.ndarray) -> np.ndarray:
        """Motion from the pose reported for the current keyframe to ``T_world_curr``: chained over the
        results it gives :attr:`T_world_cam0`, whatever the window BA did to the keyframe since."""
        return invert_transform(self._keyframe.T_world_cam0_reported) @ T_world_curr

    def _finish(self, result: VoResult) -> VoResult:
        self.counts[result.status] += 1
        keyframe = self._keyframe
        if result.is_keyframe and keyframe is not None and keyframe.t_ns == result.t_ns:
            result.keyframe_observations = StereoObservations(
                keyframe.landmark_ids.copy(), keyframe.observations_px.copy()
            )
        return result

    def _chain_prior(self, R_prior: np.ndarray | None) -> None:
        if self._R_prev_now is None:
            return
        if R_prior is None:
            self._R_prev_now = None
            return
        R = np.asarray(R_prior, dtype=float)
        if (
            R.shape != (3, 3)
            or not np.all(np.isfinite(R))
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
            or np.linalg.det(R) < 0.0
        ):
            logger.warning("rotation prior %s is not a rotation matrix; ignored", R.tolist())
            self._R_prev_now = None
            return
        self._R_prev_now = self._R_prev_now @ R

    def _tracked_from(self, t_ns: int, left: np.ndarray) -> None:
        """This frame is the one the next frame is tracked from."""
        self._prev_image = left
        self._prev_t_ns = t_ns
        self._R_prev_now = np.eye(3)

    def _predict(self, t_ns: int) -> np.ndarray:
        """Guess of the motion from the last good frame to ``t_ns``: constant velocity, with the rotation
        from the prior when every frame since came with one."""
        T = np.eye(4)
        if self._velocity is not None and self._prev_t_ns is not None:
            T_velocity, dt_ns = self._velocity
            gap_ns = t_ns - self._prev_t_ns
            if dt_ns > 0 and 0 < gap_ns <= self.config.max_prediction_gap_s * 1e9:
                T = _scaled_motion(T_velocity, gap_ns / dt_ns)
        if self._R_prev_now is not None and self._prev_t_ns is not None:
            T = T.copy()
            T[:3, :3] = self._R_prev_now
        return T

    def _unusable(self, t_ns: int) -> VoResult:
        keyframe_t_ns = self._keyframe.t_ns if self._keyframe is not None else t_ns
        T_kf_curr = self._T_kf_prev @ self._predict(t_ns)
        if self._keyframe is not None:
            self._T_world_cam0 = self._keyframe.T_world_cam0 @ T_kf_curr
            T_kf_curr = self._reported_motion(self._T_world_cam0)
        return self._finish(
            VoResult(t_ns, T_kf_curr, LOST_COVARIANCE.copy(), False, VoStatus.LOST, 0, 0, 0.0, keyframe_t_ns)
        )

    def _process(self, t_ns: int, left: np.ndarray, right: np.ndarray) -> VoResult:
        c = self.config
        if self._keyframe is None:
            return self._start(t_ns, left, right)
        keyframe = self._keyframe
        T_kf_pred = self._T_kf_prev @ self._predict(t_ns)
        T_world_pred = keyframe.T_world_cam0 @ T_kf_pred
        points_world = np.array([self._landmarks[i] for i in self._track_ids.tolist()]).reshape(-1, 3)
        T_pred_world = invert_transform(T_world_pred)
        predicted_cam = points_world @ T_pred_world[:3, :3].T + T_pred_world[:3, 3]
        # Landmarks projected at the predicted pose (near and far ones alike); one behind the camera
        # starts from where it was.
        in_front = predicted_cam[:, 2] > 0.1
        predicted_px = self._track_px.astype(float)
        predicted_px[in_front] = (predicted_cam[in_front] @ self._K.T)[:, :2] / predicted_cam[in_front, 2:3]
        tracked_px, good = track_klt(
            self._prev_image, left, self._track_px, c.klt_window_px, c.klt_levels, c.fb_max_px,
            predicted_px=predicted_px, backward_check=c.klt_backward_check,
        )  # fmt: skip
        num_tracked = int(good.sum())
        index = np.flatnonzero(good)
        pnp = None
        if num_tracked >= c.min_inliers:
            pnp = self._pnp(points_world[index], tracked_px[index], T_world_pred)
        if pnp is None:
            # A sharp manoeuvre (take-off pitch, a gust) moves the image past the constant-motion guess:
            # track again with a wider search and no prior, check both ways, and solve PnP with no guess.
            tracked_px, good = track_klt(
                self._prev_image, left, self._track_px, c.recovery_klt_window_px,
                c.klt_levels + c.recovery_extra_levels, c.fb_max_px, backward_check=True,
            )  # fmt: skip
            num_tracked = int(good.sum())
            index = np.flatnonzero(good)
            if num_tracked >= c.min_inliers:
                pnp = self._pnp(points_world[index], tracked_px[index], None)
            if pnp is None:
                reason = "few_tracks" if num_tracked < c.min_inliers else "pnp"
                return self._lose(t_ns, T_kf_pred, num_tracked, left, right, reason)
            self.recoveries += 1
            logger.debug("frame %d: tracked again after a failed pose (wide search)", t_ns)
        T_world_pnp, ransac_mask = pnp
        index = index[ransac_mask]
        parallax = float(np.median(np.linalg.norm(tracked_px[index] - self._track_kf_px[index], axis=1)))
        make_keyframe = (
            index.size < c.keyframe_min_inliers
            or index.size < c.keyframe_inlier_ratio * keyframe.landmark_ids.size
            or parallax > c.keyframe_parallax_px
            or (t_ns - keyframe.t_ns) > c.keyframe_max_interval_s * 1e9
        )
        pixels = tracked_px[index]
        ids = self._track_ids[index]
        if make_keyframe and c.anchor_tracks:
            pixels = self._anchor_tracks(left, ids, pixels)
        if make_keyframe or c.ba_every_frame:
            refined = self._stereo_refine(
                left, right, T_world_pnp, ids, points_world[index], pixels, make_keyframe
            )
            T_world_curr, covariance, inlier, current_obs, new_px, new_disparity = refined
        else:
            # Between keyframes the landmarks stay as the last keyframe's BA left them: only the pose moves,
            # from its left-image reprojections (no right matching, no BA).
            motion = refine_pose_motion_only(
                T_world_pnp, points_world[index], pixels, self._K, c.pixel_sigma_px, c.huber_px,
                c.motion_only_iterations,
            )  # fmt: skip
            T_world_curr, covariance = motion.T_world_cam0, motion.covariance_6x6
            inlier = motion.error_px < c.inlier_px
        num_inliers = int(inlier.sum())
        if num_inliers < c.min_inliers:
            return self._lose(t_ns, T_kf_pred, num_tracked, left, right, "few_inliers")
        status = VoStatus.OK if num_inliers >= c.few_inliers else VoStatus.FEW_FEATURES
        # The keyframe may have moved in the window BA: the velocity is from the previous frame's pose
        # relative to the keyframe's new estimate; the reported motion starts from the pose reported for it.
        T_kf_curr = invert_transform(keyframe.T_world_cam0) @ T_world_curr
        self._velocity = (invert_transform(self._T_kf_prev) @ T_kf_curr, t_ns - self._prev_t_ns)
        self._T_world_cam0 = T_world_curr
        result = VoResult(
            t_ns, self._reported_motion(T_world_curr), self._covariance(covariance), make_keyframe, status,
            num_inliers, num_tracked, parallax, keyframe.t_ns,
        )  # fmt: skip
        if make_keyframe:
            self._new_keyframe(t_ns, ids[inlier], current_obs[inlier], new_px, new_disparity, left)
        else:
            self._track_ids = ids[inlier]
            self._track_px = pixels[inlier]
            self._track_kf_px = self._track_kf_px[index][inlier]
            self._T_kf_prev = T_kf_curr
        self._tracked_from(t_ns, left)
        return self._finish(result)

    def _anchor_tracks(self, left: np.ndarray, ids: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """The tracked pixels of a new keyframe, re-found from each landmark's first view in the window.

        A KLT track chained frame to frame drifts by a fraction of a pixel per frame; the keyframes' views of
        one landmark then disagree, and a BA over several keyframes fits the drift. Tracking each landmark
        again from the oldest keyframe image in the window that saw it (seeded by the chained position, one
        pyramid level: a short search) ties every view to one appearance. Where that fails or lands more
        than ``anchor_max_px`` from the chained position (appearance changed too much), the chain is kept.
        """
        c = self.config
        pixels = pixels.copy()
        remaining = np.ones(ids.size, bool)
        for keyframe in list(self._window)[:-1]:  # the last keyframe: the chain from it is short already
            if keyframe.image is None or not remaining.any():
                continue
            order = np.argsort(keyframe.landmark_ids)
            sorted_ids = keyframe.landmark_ids[order]
            position = np.clip(np.searchsorted(sorted_ids, ids), 0, max(sorted_ids.size - 1, 0))
            seen = remaining & (sorted_ids.size > 0) & (sorted_ids[position] == ids)
            if not seen.any():
                continue
            index = np.flatnonzero(seen)
            anchor_px = keyframe.observations_px[order[position[index]]][:, [0, 2]].astype(np.float32)
            found, good = track_klt(
                keyframe.image, left, anchor_px, c.anchor_window_px, 1, c.fb_max_px,
                predicted_px=pixels[index], backward_check=False,
            )  # fmt: skip
            good &= np.linalg.norm(found - pixels[index], axis=1) < c.anchor_max_px
            pixels[index[good]] = found[good]
            remaining[index] = False
        return pixels

    def _stereo_refine(self, left, right, T_world_pnp, ids, points_world, pixels, make_keyframe):
        """Right matches (of the tracked points, and of new corners on a keyframe, in one call), then the
        local stereo BA: (T_world_cam0, covariance, inlier mask, current observations, new corners and
        their disparities). The refined inlier landmarks are stored."""
        c = self.config
        new_px = np.zeros((0, 2), np.float32)
        if make_keyframe:
            new_px = detect_features(left, pixels, self._cell_px, c.per_cell, c.fast_threshold)
        T_pnp_world = invert_transform(T_world_pnp)
        z = (points_world @ T_pnp_world[2, :3]) + T_pnp_world[2, 3]
        guess = self._K[0, 0] * self._baseline_m / np.maximum(z, 0.1)
        if new_px.shape[0]:
            _, nearest = cKDTree(pixels).query(new_px, k=1)
            guess = np.concatenate([guess, guess[nearest]])
        all_px = np.concatenate([pixels, new_px]).astype(np.float32)
        disparity, stereo_good = self._match(left, right, all_px, guess.astype(np.float32))
        observations = np.stack([all_px[:, 0], all_px[:, 0] - disparity, all_px[:, 1]], axis=1).astype(float)
        observations[~stereo_good, 1] = np.nan
        n = pixels.shape[0]
        current_obs = observations[:n]
        window_update = None
        if make_keyframe and c.ba_joint:
            solution, window_update = self._refine_window(T_world_pnp, ids, current_obs)
        if window_update is None:
            solution = self._refine(
                T_world_pnp, ids, current_obs, covariance=make_keyframe or c.ba_every_frame
            )
        # Inliers of the refined pose in the current left image.
        refined = solution.landmarks_world_m
        T_curr_world = invert_transform(solution.T_world_cam0)
        points_curr = refined @ T_curr_world[:3, :3].T + T_curr_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = (points_curr @ self._K.T)[:, :2] / points_curr[:, 2:3]
        error = np.linalg.norm(projected - pixels, axis=1)
        inlier = (points_curr[:, 2] > 0.1) & (error < c.inlier_px)
        if int(inlier.sum()) >= c.min_inliers:
            if window_update is not None:
                window_update.apply(self._window, self._landmarks)
            for landmark_id, point, ok in zip(ids.tolist(), refined, inlier.tolist(), strict=True):
                if ok:
                    self._landmarks[landmark_id] = point
        keep_new = stereo_good[n:]
        return (
            solution.T_world_cam0, solution.covariance_6x6, inlier, current_obs, new_px[keep_new],
            disparity[n:][keep_new],
        )  # fmt: skip

    # ----------------------------------------------------------------------------------- keyframes
    def _start(self, t_ns: int, left: np.ndarray, right: np.ndarray) -> VoResult:
        count = self._first_keyframe(t_ns, left, right)
        self._tracked_from(t_ns, left)
        c = self.config
        status = VoStatus.OK if count >= c.few_inliers else VoStatus.FEW_FEATURES
        if count < c.min_inliers:
            status = VoStatus.LOST
            self._window.clear()  # try again on the next frame
            self._landmarks.clear()
        return self._finish(
            VoResult(t_ns, np.eye(4), np.zeros((6, 6)), True, status, count, count, 0.0, t_ns)
        )

    def _lose(self, t_ns: int, T_kf_pred: np.ndarray, num_tracked: int, left, right, reason: str) -> VoResult:
        """Tracking failed: report the prediction with no information and restart from this frame.

        ``reason``: "few_tracks" (KLT kept fewer than ``min_inliers``), "pnp" (RANSAC PnP found no pose),
        "few_inliers" (too few inliers after the refinement); counted in :attr:`loss_reasons`.
        """
        self.loss_reasons[reason] += 1
        logger.info(
            "frame %d lost (%s): %d of %d tracks kept, %d landmarks in the keyframe",
            t_ns, reason, num_tracked, self._track_ids.size, self._keyframe.landmark_ids.size,
        )  # fmt: skip
        keyframe_t_ns = self._keyframe.t_ns
        self._T_world_cam0 = self._keyframe.T_world_cam0 @ T_kf_pred
        T_kf_pred = self._reported_motion(self._T_world_cam0)
        self._velocity = None
        self._window.clear()
        self._landmarks.clear()
        self._first_keyframe(t_ns, left, right)
        self._tracked_from(t_ns, left)
        return self._finish(
            VoResult(
                t_ns, T_kf_pred, LOST_COVARIANCE.copy(), True, VoStatus.LOST, 0, num_tracked, 0.0,
                keyframe_t_ns,
            )
        )  # fmt: skip

    def _first_keyframe(self, t_ns: int, left: np.ndarray, right: np.ndarray) -> int:
        c = self.config
        none = np.zeros((0, 2), np.float32)
        new_px = detect_features(left, none, self._cell_px, c.per_cell, c.fast_threshold)
        guess = np.full(new_px.shape[0], self._K[0, 0] * self._baseline_m / 10.0, np.float32)
        disparity, good = self._match(left, right, new_px, guess)
        no_ids, no_obs = np.zeros(0, np.int64), np.zeros((0, 3))
        return self._new_keyframe(t_ns, no_ids, no_obs, new_px[good], disparity[good], left)

    def _new_keyframe(
        self,
        t_ns: int,
        kept_ids: np.ndarray,
        kept_obs: np.ndarray,
        new_px: np.ndarray,
        new_disparity: np.ndarray,
        image: np.ndarray,
    ) -> int:
        """Makes the current frame (at :attr:`T_world_cam0`) the keyframe: kept landmarks plus new ones."""
        points_cam = triangulate_rectified(new_px, new_disparity, self._K, self._baseline_m)
        T = self._T_world_cam0
        new_ids = np.arange(self._next_id, self._next_id + new_px.shape[0], dtype=np.int64)
        self._next_id += new_px.shape[0]
        for landmark_id, point in zip(new_ids.tolist(), points_cam @ T[:3, :3].T + T[:3, 3], strict=True):
            self._landmarks[landmark_id] = point
        new_obs = np.stack([new_px[:, 0], new_px[:, 0] - new_disparity, new_px[:, 1]], axis=1).astype(float)
        ids = np.concatenate([kept_ids, new_ids])
        observations = np.concatenate([kept_obs, new_obs.reshape(-1, 3)])
        self._window.append(_Keyframe(t_ns, T.copy(), ids, observations, T.copy(), image))
        seen = set()
        for keyframe in self._window:
            seen.update(keyframe.landmark_ids.tolist())
        for landmark_id in [i for i in self._landmarks if i not in seen]:
            del self._landmarks[landmark_id]
        self._track_ids = ids
        self._track_px = observations[:, [0, 2]].astype(np.float32)
        self._track_kf_px = self._track_px.copy()
        self._T_kf_prev = np.eye(4)
        return int(ids.size)

    def _match(self, left, right, points_px, guess_px) -> tuple[np.ndarray, np.ndarray]:
        """Right matches: (disparity, good). Points beyond ``max_depth_baselines`` are dropped, unless fewer
        than ``far_points_below`` nearer ones match: then the ``far_depth_baselines`` limit holds. A low
        flight among trees with a short baseline sees most of its texture farther than 60 x 0.12 m = 7.2 m,
        and without the far points too few remain to track a turn (their depth is poor, but they hold the
        rotation, and the BA weighs them by their pixels). The pair is matched once, to the far limit, and
        the near selection taken from it (the same as matching to the near limit)."""
        c = self.config
        near_disparity = max(c.min_disparity_px, self._K[0, 0] / c.max_depth_baselines)
        far_disparity = min(near_disparity, max(c.min_disparity_px, self._K[0, 0] / c.far_depth_baselines))
        disparity, good, searched = self._match_within(left, right, points_px, guess_px, far_disparity)
        near = good & (disparity >= near_disparity) & (searched >= near_disparity)
        if int(near.sum()) < c.far_points_below:
            return disparity, good
        return disparity, near

    def _match_within(self, left, right, points_px, guess_px, min_disparity):
        """(disparity, good, KLT's disparity before the NCC refinement) within [min_disparity, max]."""
        c = self.config
        max_disparity = min(0.5 * self.rig.cam0.width_px, self._K[0, 0] * self._baseline_m / 0.5)
        disparity, good = match_stereo(
            left, right, points_px, guess_px, c.stereo_window_px, c.stereo_levels,
            c.stereo_max_row_error_px, c.fb_max_px, min_disparity, max_disparity,
            backward_check=c.stereo_backward_check,
        )  # fmt: skip
        searched = disparity.copy()
        if c.stereo_ncc_half_window_px == 0 or not good.any():
            return disparity, good, searched
        # KLT's disparities are biased short on real pairs; a row NCC fit removes it (see the function).
        index = np.flatnonzero(good)
        refined, score = refine_disparity_ncc(
            left, right, points_px[index], disparity[index], c.stereo_ncc_half_window_px
        )
        shift = np.abs(refined - disparity[index])
        keep = (score >= c.stereo_ncc_min_score) & (shift <= c.stereo_ncc_max_shift_px)
        keep &= (refined >= min_disparity) & (refined <= max_disparity)
        disparity[index] = refined
        good[index[~keep]] = False
        return disparity, good, searched

    # ----------------------------------------------------------------------------------- estimation
    def _pnp(self, points_world: np.ndarray, pixels: np.ndarray, T_world_pred: np.ndarray | None):
        """RANSAC PnP of world landmarks in the current left image: (T_world_cam0, inlier mask) or None.

        ``T_world_pred`` seeds the refinement; None: no prior (EPnP on the inliers, more iterations).
        """
        c = self.config
        guess = T_world_pred is not None
        T_pred_world = invert_transform(T_world_pred) if guess else np.eye(4)
        rvec0 = cv2.Rodrigues(T_pred_world[:3, :3])[0]
        tvec0 = T_pred_world[:3, 3].reshape(3, 1).copy()
        iterations = c.pnp_iterations if guess else 3 * c.pnp_iterations
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points_world.astype(np.float64), pixels.astype(np.float64), self._K, None, rvec0, tvec0,
            useExtrinsicGuess=guess, iterationsCount=iterations, reprojectionError=c.pnp_reprojection_px,
            confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE if guess else cv2.SOLVEPNP_EPNP,
        )  # fmt: skip
        if not ok or inliers is None or len(inliers) < c.min_inliers:
            return None
        mask = np.zeros(points_world.shape[0], bool)
        mask[inliers.reshape(-1)] = True
        T_curr_world = make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        return invert_transform(T_curr_world), mask

    def _refine(
        self, T_world_initial: np.ndarray, landmark_ids: np.ndarray, current_obs: np.ndarray, covariance: bool
    ):
        """Local stereo BA of the current pose and the tracked landmarks over the keyframe window."""
        position = {landmark_id: k for k, landmark_id in enumerate(landmark_ids.tolist())}
        keyframes = []
        for keyframe in self._window:
            rows = [r for r, i in enumerate(keyframe.landmark_ids.tolist()) if i in position]
            if not rows:
                continue
            rows = np.array(rows)
            local = np.array([position[i] for i in keyframe.landmark_ids[rows].tolist()])
            observed = keyframe.observations_px[rows]
            keyframes.append(KeyframeObservations(keyframe.T_world_cam0, local, observed))
        landmarks = np.array([self._landmarks[i] for i in landmark_ids.tolist()]).reshape(-1, 3)
        return self._ba.solve(T_world_initial, landmarks, current_obs, keyframes, covariance=covariance)

    def _refine_window(self, T_world_initial: np.ndarray, landmark_ids: np.ndarray, current_obs: np.ndarray):
        """Joint stereo BA of the keyframe window and the current frame (about to become a keyframe).

        The oldest keyframe is held (the gauge); the other keyframes, the current pose and every landmark seen
        in at least two of these views are refined together. Returns (solution of the current frame, as
        :meth:`_refine` gives it, with the covariance of the motion from the last keyframe, the update of the
        window to apply once the frame is accepted); (None, None) when the solution is refused.
        """
        window = list(self._window)
        num_views = len(window) + 1
        ids_per_view = [keyframe.landmark_ids for keyframe in window] + [landmark_ids]
        obs_per_view = [keyframe.observations_px for keyframe in window] + [current_obs]
        all_ids = np.concatenate(ids_per_view)
        views = np.repeat(np.arange(num_views), [ids.size for ids in ids_per_view])
        observations = np.concatenate(obs_per_view)
        unique_ids, rows, counts = np.unique(all_ids, return_inverse=True, return_counts=True)
        # A landmark seen once constrains no pose: left out (it keeps its value).
        used = counts[rows] >= 2
        kept_ids = unique_ids[counts >= 2]
        remap = np.cumsum(counts >= 2) - 1
        points = np.array([self._landmarks[i] for i in kept_ids.tolist()]).reshape(-1, 3)
        poses = np.array([keyframe.T_world_cam0 for keyframe in window] + [T_world_initial])
        free = np.arange(num_views) > 0
        solution = self._window_ba.solve(
            poses, free, points, views[used], remap[rows[used]], observations[used], covariance=True
        )
        # A keyframe the solution moves far (wrong matches winning, a degenerate window) would move the
        # map under the next frames: refused, and the current pose refined alone against the held window.
        c = self.config
        moved_m, turned_deg = _largest_correction(poses[1:-1], solution.T_world_cam0[1:-1])
        if moved_m > c.window_max_correction_m or turned_deg > c.window_max_correction_deg:
            self.window_refusals += 1
            logger.warning(
                "window BA refused: it would move a keyframe by %.3f m / %.2f deg (limits %.3f m / %.2f deg)",
                moved_m, turned_deg, c.window_max_correction_m, c.window_max_correction_deg,
            )  # fmt: skip
            return None, None
        T_world_curr = solution.T_world_cam0[-1]
        # Covariance of the motion from the last keyframe: T_kf^-1 T_curr with T = T_est Exp(xi) on both.
        cov = solution.covariance
        if num_views == 2:  # the last keyframe is the held one
            covariance = cov[-6:, -6:]
        else:
            T_kf_curr = invert_transform(solution.T_world_cam0[-2]) @ T_world_curr
            jacobian = np.hstack([-gtsam.Pose3(invert_transform(T_kf_curr)).AdjointMap(), np.eye(6)])
            covariance = jacobian @ cov[-12:, -12:] @ jacobian.T
        position = np.searchsorted(kept_ids, landmark_ids)
        landmarks = solution.landmarks_world_m[position]
        current = BaSolution(T_world_curr, landmarks, covariance, solution.error_before, solution.error_after,
                             solution.iterations)  # fmt: skip
        # Observations the solution leaves far off (a wrong match) are dropped from the keyframes' records.
        error_px = np.full(views.size, 0.0)
        error_px[used] = solution.error_px
        outlier = error_px > self.config.window_outlier_px
        keep = [~outlier[views == k] for k in range(len(window))]
        update = _WindowUpdate(solution.T_world_cam0[:-1], kept_ids, solution.landmarks_world_m, keep)
        return current, update

    def _covariance(self, covariance: np.ndarray) -> np.ndarray:
        """The BA's marginal covariance, or no information when it is not positive definite."""
        if not np.all(np.isfinite(covariance)) or np.min(np.linalg.eigvalsh(covariance)) <= 0.0:
            return LOST_COVARIANCE.copy()
        return covariance

"""VO results synthesised from ground truth plus noise: a stand-in front end for tests and benches.

It produces :class:`mapping.odometry.VoResult` exactly as the real front end's interface does (motion of cam0
from the latest keyframe, its covariance, keyframe flags, status), so the smoother and the estimator can be
checked against ground truth without rendering images. Noise per result is drawn from the covariance it
reports (rotation sigma plus a translation sigma proportional to the distance from the keyframe), so the
reported covariance is honest. Dropouts (windows of simulated time) report LOST and restart on a new keyframe,
as the real front end does.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from mapping.calibration import StereoRig
from mapping.frames import invert_transform
from mapping.odometry import LOST_COVARIANCE, VoResult, VoStatus


class SyntheticVo:
    """Front end that reads the true pose at each frame time.

    Args:
        rig: the stereo rig (``cam0.T_body_cam``).
        truth: ``t_ns -> T_world_body`` (4x4) of the true trajectory.
        rng: seeded generator.
        rotation_sigma_rad: per-result rotation noise sigma.
        translation_sigma_per_m: translation noise sigma per metre from the keyframe.
        min_translation_sigma_m: floor of the translation sigma.
        keyframe_interval_s, keyframe_distance_m: a keyframe after this long or this far.
        dropouts_s: (start_s, end_s) windows where VO is LOST.
    """

    def __init__(
        self,
        rig: StereoRig,
        truth: Callable[[int], np.ndarray],
        rng: np.random.Generator,
        rotation_sigma_rad: float = 1e-3,
        translation_sigma_per_m: float = 0.005,
        min_translation_sigma_m: float = 0.003,
        keyframe_interval_s: float = 1.0,
        keyframe_distance_m: float = 2.0,
        dropouts_s: list[tuple[float, float]] | None = None,
    ) -> None:
        self.rig = rig
        self.truth = truth
        self.rng = rng
        self.rotation_sigma_rad = rotation_sigma_rad
        self.translation_sigma_per_m = translation_sigma_per_m
        self.min_translation_sigma_m = min_translation_sigma_m
        self.keyframe_interval_s = keyframe_interval_s
        self.keyframe_distance_m = keyframe_distance_m
        self.dropouts_s = dropouts_s or []
        self._keyframe: tuple[int, np.ndarray] | None = None  # (t_ns, true T_world_cam0)

    def _in_dropout(self, t_ns: int) -> bool:
        return any(start <= t_ns * 1e-9 < end for start, end in self.dropouts_s)

    def process(self, frame) -> VoResult:
        """One result for a frame (anything with ``t_ns``: a StereoFrame, or the time itself wrapped)."""
        t_ns = int(frame.t_ns)
        T_world_cam = self.truth(t_ns) @ self.rig.cam0.T_body_cam
        if self._in_dropout(t_ns):
            keyframe_t_ns = self._keyframe[0] if self._keyframe else t_ns
            self._keyframe = None
            return VoResult(
                t_ns, np.eye(4), LOST_COVARIANCE.copy(), True, VoStatus.LOST, 0, 0, 0.0, keyframe_t_ns
            )
        if self._keyframe is None:
            self._keyframe = (t_ns, T_world_cam)
            return VoResult(t_ns, np.eye(4), np.zeros((6, 6)), True, VoStatus.OK, 300, 300, 0.0, t_ns)
        kf_t_ns, T_world_kf = self._keyframe
        T_true = invert_transform(T_world_kf) @ T_world_cam
        distance_m = float(np.linalg.norm(T_true[:3, 3]))
        sigma_t = max(self.min_translation_sigma_m, self.translation_sigma_per_m * distance_m)
        sigmas = np.array([self.rotation_sigma_rad] * 3 + [sigma_t] * 3)
        xi = self.rng.normal(0.0, sigmas)
        T_noisy = (gtsam.Pose3(T_true) * gtsam.Pose3.Expmap(xi)).matrix()
        is_keyframe = (
            t_ns - kf_t_ns
        ) * 1e-9 >= self.keyframe_interval_s or distance_m >= self.keyframe_distance_m
        result = VoResult(
            t_ns, T_noisy, np.diag(sigmas**2), is_keyframe, VoStatus.OK, 200, 250, 10.0, kf_t_ns
        )
        if is_keyframe:
            # Later results are relative to this keyframe's true pose: the noise drawn on keyframe-to-keyframe
            # motions is independent, and chaining them is the drift.
            self._keyframe = (t_ns, T_world_cam)
        return result

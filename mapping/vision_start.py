"""Vision-only output while a moving start waits for the visual-inertial alignment.

From a moving start the IMU cannot be used until :func:`mapping.vi_alignment.align_visual_inertial` has
found the gyro bias, gravity and velocity from the first ~1.5 s of VO. Meanwhile the estimate is VO alone,
chained keyframe to keyframe and moved to the body (``T_body = T_body_cam0 T_cam0 T_cam0_body``), in the
odometry world fixed at the first frame: origin at the first body position, axes from a first gravity
guess. The smoother then starts its graph at the first keyframe of this window, in the same world, so the
estimate never jumps; the aligned gravity vector is expressed in that world.

A VO loss restarts the window (poses across a loss are not one rigid chain to align). A refused alignment
(bad input: a wrong extrinsic, a time offset, non-metric VO) is logged with its reason and tried again
``retry_s`` later on the latest window, ``max_attempts`` times in all; then the estimate stays vision-only.
A window that cannot be judged (too little rotation) is waited out without counting as an attempt.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from mapping.frames import invert_transform
from mapping.imu_preintegration import ImuNoise
from mapping.messages import ImuSample, NavState, NavStatus
from mapping.vi_alignment import AlignmentConfig, AlignmentResult, align_visual_inertial, estimate_gyro_bias

logger = logging.getLogger(__name__)

# VO-only covariance of the output: positions and rotations to a few millimetres and milliradians over a
# window of ~1.5 s, velocity from a finite difference.
_VISION_ONLY_SIGMAS = np.array([0.01] * 3 + [0.005] * 3 + [0.1] * 3)


def _status_name(status) -> str:
    return getattr(status, "name", str(status)).upper()


class VisionOnlyStart:
    """Chains VO results into body poses and keeps the window the alignment needs.

    Args:
        T_world_body0: the body pose at the first result (the odometry world's anchor).
        T_body_cam0: extrinsics of the front end's (rectified) cam0.
        imu_noise: IMU noise densities (the alignment's weights).
        config: the alignment's settings and checks.
        retry_s: time between two attempts.
        max_attempts: refusals before the estimate stays vision-only.
    """

    def __init__(
        self,
        T_world_body0: np.ndarray,
        T_body_cam0: np.ndarray,
        imu_noise: ImuNoise,
        config: AlignmentConfig | None = None,
        retry_s: float = 0.5,
        max_attempts: int = 6,
    ) -> None:
        self.imu_noise = imu_noise
        self.config = config or AlignmentConfig()
        self.retry_s = retry_s
        self.max_attempts = max_attempts
        self.attempts = 0  # judged windows (accepted or refused)
        self.refusals = 0
        self.reason = "moving start: VO alone until the visual-inertial alignment"
        self._next_attempt_ns: int | None = None
        self.gyro_bias_radps = np.zeros(3)  # from the rotations alone, once the window allows it
        self.T_body_cam0 = np.asarray(T_body_cam0, dtype=float)
        self._T_cam0_body = invert_transform(self.T_body_cam0)
        self._T_world_body0 = np.asarray(T_world_body0, dtype=float)
        self._keyframe_pose: dict[int, np.ndarray] = {}
        self.results: list = []  # the VO results of the current window, in order
        self.poses: list[tuple[int, np.ndarray]] = []  # (t_ns, T_world_body) of its usable results
        self.restarts = 0
        self._last: NavState | None = None

    @property
    def window_start_ns(self) -> int | None:
        return self.results[0].t_ns if self.results else None

    @property
    def span_s(self) -> float:
        return 0.0 if len(self.poses) < 2 else (self.poses[-1][0] - self.poses[0][0]) * 1e-9

    def _body_pose(self, result) -> np.ndarray | None:
        if not self._keyframe_pose:
            return self._T_world_body0.copy()
        base = self._keyframe_pose.get(result.keyframe_t_ns)
        T = np.asarray(result.T_prev_curr_cam0, dtype=float)
        if base is None or not np.all(np.isfinite(T)):
            return None
        return base @ self.T_body_cam0 @ T @ self._T_cam0_body

    def add(self, result) -> NavState:
        """Takes one VO result; returns the vision-only state at its time (status degraded)."""
        t_ns = int(result.t_ns)
        lost = _status_name(result.status) == "LOST"
        T_world_body = self._body_pose(result)
        if T_world_body is None:  # a result relative to a keyframe this start never saw
            T_world_body = self._last.T_world_body if self._last is not None else self._T_world_body0
            lost = True
        if lost:
            # The chain breaks here: the alignment window starts again (at this frame when the front end
            # restarted from it).
            if self.results:
                self.restarts += 1
            self.results.clear()
            self.poses.clear()
        if result.is_keyframe:
            self._keyframe_pose = {t_ns: T_world_body}  # later results are relative to it alone
        if not lost or result.is_keyframe:
            self.results.append(result)
            self.poses.append((t_ns, T_world_body))
        velocity = np.zeros(3)
        if self._last is not None and t_ns > self._last.t_ns:
            velocity = (T_world_body[:3, 3] - self._last.position_world_m) / ((t_ns - self._last.t_ns) * 1e-9)
        state = NavState(
            t_ns=t_ns,
            T_world_body=T_world_body,
            velocity_world_mps=velocity,
            covariance=np.diag(_VISION_ONLY_SIGMAS**2),
            gyro_bias_radps=self.gyro_bias_radps,
            status=NavStatus.DEGRADED,
        )
        self._last = state
        return state

    def pose_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns (N,), T_world_body (N, 4, 4)) of the window."""
        if not self.poses:
            return np.zeros(0, np.int64), np.zeros((0, 4, 4))
        return (
            np.array([t for t, _ in self.poses], dtype=np.int64),
            np.array([T for _, T in self.poses]),
        )

    @property
    def gave_up(self) -> bool:
        return self.refusals >= self.max_attempts

    def update_gyro_bias(self, imu_samples: Iterable[ImuSample]) -> None:
        """Re-estimates the gyro bias from the window's rotations (a seed for the front end's gyro)."""
        t_ns, T_world_body = self.pose_arrays()
        samples = list(imu_samples)
        if len(samples) < 2 or len(t_ns) < 4:
            return
        bias = estimate_gyro_bias(
            t_ns, T_world_body, np.array([s.t_ns for s in samples], dtype=np.int64),
            np.array([s.angular_velocity_body_radps for s in samples]),
            np.array([s.specific_force_body_mps2 for s in samples]), self.imu_noise,
            self.config.min_interval_s,
        )  # fmt: skip
        if bias is not None and np.linalg.norm(bias) <= self.config.max_gyro_bias_radps:
            self.gyro_bias_radps = bias
            if self._last is not None:
                self._last.gyro_bias_radps = bias

    def try_align(self, now_ns: int, imu_samples: Iterable[ImuSample]) -> AlignmentResult | None:
        """Aligns the latest ``config.window_s`` of poses when due; None when not (yet, or any more)."""
        due = self._next_attempt_ns is None or now_ns >= self._next_attempt_ns
        if self.gave_up or not due or self.span_s < self.config.window_s - 1e-3:
            return None
        t_ns, T_world_body = self.pose_arrays()
        first = int(np.searchsorted(t_ns, t_ns[-1] - int(self.config.window_s * 1e9)))
        if (t_ns[-1] - t_ns[first]) * 1e-9 < 0.9 * self.config.window_s:  # frames missing in the window
            return None
        self._next_attempt_ns = now_ns + int(self.retry_s * 1e9)
        samples = list(imu_samples)
        imu_t = np.array([s.t_ns for s in samples], dtype=np.int64)
        gyro = np.array([s.angular_velocity_body_radps for s in samples]).reshape(-1, 3)
        accel = np.array([s.specific_force_body_mps2 for s in samples]).reshape(-1, 3)
        alignment = align_visual_inertial(
            t_ns[first:], T_world_body[first:], imu_t, gyro, accel, self.imu_noise, self.config
        )
        if alignment.accepted:
            self.attempts += 1
            self.reason = ""
        elif not alignment.observable:
            self.reason = f"visual-inertial alignment waits: {alignment.reason}"
            logger.info(self.reason)
        else:
            self.attempts += 1
            self.refusals += 1
            self.reason = f"visual-inertial alignment refused: {alignment.reason}"
            logger.warning(
                "%s (attempt %d of %d)%s", self.reason, self.refusals, self.max_attempts,
                "; the estimate stays vision-only" if self.gave_up else "",
            )  # fmt: skip
        return alignment

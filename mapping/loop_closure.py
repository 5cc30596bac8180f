"""Loop closure: place recognition over VO keyframes, geometric verification, a pose graph off the thread.

At each VO keyframe the estimator hands :meth:`LoopCloser.add_keyframe` the stereo pair and the odometry
pose (the smooth "odom" frame). A worker thread (the caller's thread with ``threaded=False``) then

1. rectifies the pair and extracts its place features (ORB + stereo points, ~35 ms: too much for the
   estimator's thread),
2. adds the keyframe to the pose graph (:class:`~mapping.pose_graph_worker.PoseGraphWorker`, iSAM2 on its own
   thread) with the odometry since the previous keyframe,
3. asks the keyframe map for the most similar keyframes, leaving out the recent ones, and verifies the best
   with :func:`~mapping.loop_verification.verify_loop`,
4. gates each verified match: its relative pose must agree with the current estimate within the drift the
   odometry may have gathered since the candidate (a wrong place of a self-similar forest is usually metres
   off), and a second verified match from another query keyframe must agree with it (both loops predict the
   same motion between the two query keyframes as the odometry does). Only then are the loops submitted;
   everything refused is counted and logged with its reason,
5. on each new pose-graph snapshot re-anchors the keyframe map and sets the target ``T_map_odom``: the
   correction at the newest optimised keyframe.

Frames: the pose graph works in a "graph" frame that is the odometry world at the first keyframe and bends
with the loops; ``T_map_graph`` is the identity unless a relocalisation against a prior map (its fixed
keyframes) moved it. ``T_map_odom = T_map_graph T_graph_body(newest) T_odom_body(newest)^-1``.

Failures degrade to VIO: a pose graph that stops, refuses its input or misses its deadline ends the
corrections (the last ``T_map_odom`` is kept, so nothing jumps) with the reason logged and in
:attr:`LoopCloser.failure`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.errors import EstimationError
from mapping.frames import invert_transform, so3_log
from mapping.keyframe_map import KeyframeMap, MapKeyframe
from mapping.loop_verification import VerificationConfig, verify_loop
from mapping.place_features import PlaceFeatures, extract_place_features

log = logging.getLogger(__name__)


class LoopClosureConfig(BaseModel):
    """Settings of loop closure and relocalisation in :class:`mapping.estimator.Estimator`.

    Off by default: on the simulated return-home surveys (``bench/loop_closure_sim.py``) the VIO drifts about
    0.1 % of the path, less than what the forward 0.12 m stereo pins a revisit to (0.1-0.25 m), so loops
    bring the end point closer but not the trajectory; and each keyframe costs ~35-100 ms of features and
    verification on the loop-closure thread. Worth it where VIO drifts further (long flights without GPS).

    Attributes:
        enabled: look for loops at every VO keyframe (and relocalise against a prior map).
    """

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(False, description="look for loops at VO keyframes and relocalise on a prior map")
    threaded: bool = Field(True, description="features, queries and verification on a worker thread")
    keyframe_spacing_m: float = Field(1.0, ge=0.0, description="a VO keyframe joins after this much motion")
    keyframe_angle_deg: float = Field(15.0, ge=0.0, description="... or this much turn since the last one")
    num_features: int = Field(1000, ge=50, description="ORB features per keyframe image")
    max_candidates: int = Field(3, ge=1, description="candidates verified per keyframe")
    exclude_recent_s: float = Field(10.0, ge=0.0, description="keyframes this recent are not loop candidates")
    min_score: float = Field(0.0, ge=0.0, le=1.0, description="bag-of-words score a candidate needs")
    drift_floor_m: float = Field(1.0, gt=0.0, description="gate: a loop may move the estimate this far ...")
    drift_fraction: float = Field(0.1, ge=0.0, description="... plus this fraction of the path since")
    drift_floor_deg: float = Field(5.0, gt=0.0, description="gate on the rotation: floor, degrees ...")
    drift_deg_per_m: float = Field(0.1, ge=0.0, description="... plus this per metre of path since")
    max_loop_sigma_m: float = Field(
        0.15, gt=0.0, description="a verified pose this uncertain (largest translation sigma) is refused ..."
    )
    max_loop_sigma_deg: float = Field(2.0, gt=0.0, description="... and this uncertain in rotation")
    support_window: int = Field(8, ge=1, description="query keyframes a loop waits for its confirmation")
    agree_floor_m: float = Field(0.3, gt=0.0, description="two loops agree within this ...")
    agree_fraction: float = Field(0.05, ge=0.0, description="... plus this fraction of the paths between")
    agree_deg: float = Field(3.0, gt=0.0, description="two loops agree within this rotation, degrees")
    odometry_sigma_floor_m: float = Field(0.02, gt=0.0, description="odometry sigma floor per keyframe")
    odometry_sigma_fraction: float = Field(0.01, ge=0.0, description="... plus this fraction of the step")
    odometry_sigma_floor_rad: float = Field(0.002, gt=0.0, description="odometry rotation sigma floor ...")
    odometry_sigma_rad_per_m: float = Field(0.0005, ge=0.0, description="... plus this per metre of step")
    lost_sigma_m: float = Field(1.0, gt=0.0, description="added odometry sigma across a VO loss, metres")
    lost_sigma_rad: float = Field(0.05, gt=0.0, description="added odometry sigma across a VO loss, rad")
    max_correction_speed_mps: float = Field(
        0.5, gt=0.0, description="the output's correction moves at most this fast (no jump when a loop lands)"
    )
    max_correction_rate_radps: float = Field(0.05, gt=0.0, description="... and turns at most this fast")
    loop_sigma_scale: float = Field(
        3.0, ge=1.0, description="verified loops' sigmas times this (matches of one place are correlated)"
    )
    queue_size: int = Field(16, ge=1, description="keyframes waiting for the worker at most (then dropped)")
    pose_graph_timeout_s: float = Field(1.0, gt=0.0, description="deadline of a pose-graph call")


@dataclass(frozen=True)
class _Job:
    keyframe_id: int
    t_ns: int
    image_left: np.ndarray
    image_right: np.ndarray
    T_odom_body: np.ndarray
    odometry_covariance: np.ndarray  # summed since the start, [rotation, translation] (dropped jobs add up)
    path_m: float  # odometry path length since the start
    T_map_body: np.ndarray | None  # the caller's map pose (GPS in use): stored as is, no loops


@dataclass(frozen=True)
class _Match:
    """A verified match of query keyframe ``query_id`` against ``candidate_id`` waiting for support."""

    query_id: int
    candidate_id: int
    T_candidate_query: np.ndarray  # body frames
    covariance: np.ndarray
    fixed: bool  # the candidate is a prior map's keyframe: a relocalisation
    num_inliers: int = 0

    @property
    def sigma_m(self) -> float:
        """The largest standard deviation of the relative translation, metres."""
        return float(np.sqrt(np.linalg.eigvalsh(self.covariance[3:, 3:]).max()))

    @property
    def sigma_deg(self) -> float:
        """The largest standard deviation of the relative rotation, degrees."""
        return float(np.degrees(np.sqrt(np.linalg.eigvalsh(self.covariance[:3, :3]).max())))


@dataclass(frozen=True)
class LoopEvent:
    """One verified match, accepted or refused by the gates, for logs and benches.

    Attributes:
        query_id, candidate_id: the keyframes.
        T_candidate_query: 4x4 verified pose of the query body in the candidate body, metres.
        accepted: submitted to the pose graph (or used to relocalise).
        reason: why not, or "accepted".
        relocalisation: the candidate is a prior map's keyframe.
        num_inliers: the verification's inliers.
        sigma_m, sigma_deg: the largest standard deviations of its translation and rotation (as submitted).
    """

    query_id: int
    candidate_id: int
    T_candidate_query: np.ndarray
    accepted: bool
    reason: str
    relocalisation: bool
    num_inliers: int = 0
    sigma_m: float = float("nan")
    sigma_deg: float = float("nan")


def _pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of ``T_a^-1 T_b``."""
    E = invert_transform(T_a) @ T_b
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def _body_loop(T_body_cam0: np.ndarray, T_cam_cam: np.ndarray, covariance_cam: np.ndarray):
    """A cam0-to-cam0 relative pose and its [rotation, translation] covariance moved to the body frames."""
    from mapping.smoother import body_motion_from_cam0  # gtsam's adjoint; the smoother already imports it

    pose, covariance = body_motion_from_cam0(T_body_cam0, T_cam_cam, covariance_cam)
    return pose.matrix(), 0.5 * (covariance + covariance.T)


class LoopCloser:
    """Loop closure and relocalisation over the keyframes of one flight.

    Args:
        keyframe_map: the live map (the prior map's keyframes in it as fixed); written only by this object.
        config: settings.
        rectify: ``(left, right) -> (left, right)`` rectification of the raw pair (None: already rectified).
    """

    def __init__(
        self,
        keyframe_map: KeyframeMap,
        config: LoopClosureConfig,
        rectify: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        from mapping.pose_graph import PoseGraph  # gtsam only when loop closure is used
        from mapping.pose_graph_worker import PoseGraphWorker

        self.config = config
        self.map = keyframe_map
        self._rectify = rectify
        self._verification = VerificationConfig()
        self._lock = threading.Lock()
        self._counts: Counter = Counter()
        self.events: list[LoopEvent] = []
        self.failure: str | None = None
        self._relocalised = False
        self._T_map_graph = np.eye(4)
        self._T_graph_odom = np.eye(4)
        self._T_map_odom = np.eye(4)
        self._revision = 0
        self._odom: dict[int, tuple[np.ndarray, np.ndarray, float, int]] = {}  # id -> (T, cov sum, path, t)
        self._graph_poses: dict[int, np.ndarray] = {}  # live id -> T_graph_body of the latest snapshot
        self._live_ids: list[int] = []
        self._pending: deque[_Match] = deque()
        self._outliers: set[int] = set()
        self._graph = PoseGraphWorker(PoseGraph(loop_iterations=2), queue_size=256)
        self._jobs: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._busy = 0
        self._idle = threading.Condition(self._lock)
        self._thread = None
        if config.threaded:
            self._thread = threading.Thread(target=self._run, name="loop-closure", daemon=True)
            self._thread.start()

    # ---- the estimator's thread -------------------------------------------------------------------------

    def add_keyframe(
        self,
        keyframe_id: int,
        t_ns: int,
        image_left: np.ndarray,
        image_right: np.ndarray,
        T_odom_body: np.ndarray,
        odometry_covariance: np.ndarray,
        path_m: float,
        T_map_body: np.ndarray | None = None,
    ) -> bool:
        """Hands over one keyframe; returns False when it was dropped (worker behind: counted, logged).

        Args:
            keyframe_id: unique, increasing.
            t_ns: its time.
            image_left, image_right: the stereo pair as the camera gave it (rectified here when needed).
            T_odom_body: 4x4 odometry pose of the body, metres.
            odometry_covariance: 6x6 [rotation, translation] covariance of the odometry summed from the
                start (the difference of two keyframes' sums is the covariance between them).
            path_m: odometry path length from the start, metres.
            T_map_body: the map pose to store as is (GPS in use: the EKF's), or None: the keyframe joins the
                pose graph and the loop search.
        """
        job = _Job(
            keyframe_id, t_ns, image_left, image_right, np.array(T_odom_body, float),
            np.array(odometry_covariance, float), float(path_m),
            None if T_map_body is None else np.array(T_map_body, float),
        )  # fmt: skip
        if not self.config.threaded:
            self._process(job)
            return True
        with self._lock:
            self._busy += 1
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            with self._lock:
                self._busy -= 1
            self._count("keyframes_dropped")
            log.warning("loop closure behind: keyframe %d dropped", keyframe_id)
            return False
        return True

    @property
    def T_map_odom(self) -> np.ndarray:
        """The latest target correction (4x4), the odometry world in the map frame."""
        with self._lock:
            return self._T_map_odom.copy()

    @property
    def relocalised(self) -> bool:
        with self._lock:
            return self._relocalised

    def counters(self) -> dict[str, int]:
        """Keyframes, candidates, loops and relocalisations accepted and refused, failures, by name."""
        with self._lock:
            return dict(self._counts)

    def _count(self, name: str, n: int = 1, replace: bool = False) -> None:
        with self._lock:  # the worker counts while the estimator's thread may read
            self._counts[name] = n if replace else self._counts[name] + n

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Waits until the handed keyframes are processed and the pose graph's answer to them is applied (the
        keyframe map is then final, e.g. to save it); False past ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while self._busy > 0:
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None or not self._thread.is_alive():
                    return False
                self._idle.wait(left)
        if self.config.threaded and self.failure is None and self._live_ids:
            # The worker took the snapshot that was out when it finished its last keyframe; the optimisation
            # of that keyframe comes after. The worker is idle and only this thread hands it work.
            try:
                self._graph.wait_for_revision(
                    self._revision + 1, min(0.5, max(0.0, deadline - time.monotonic()))
                )
            except EstimationError:
                pass  # nothing newer was coming
            self._take_snapshot(wait=False)
        return True

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ends the worker threads (queued keyframes are dropped)."""
        if self._thread is not None and self._thread.is_alive():
            try:
                self._jobs.put(None, timeout=timeout_s)
            except queue.Full:
                log.warning("loop closure queue full at stop()")
            self._thread.join(timeout_s)
        try:
            self._graph.stop(timeout_s)
        except EstimationError as error:
            log.warning("pose graph did not stop: %s", error)

    # ---- the worker -------------------------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                self._process(job)
            except Exception as error:  # a bug here must not take the estimator down: degrade to VIO
                log.exception("loop closure failed at keyframe %d", job.keyframe_id)
                self._fail(f"loop closure crashed: {error}")
            finally:
                with self._idle:
                    self._busy -= 1
                    self._idle.notify_all()

    def _fail(self, reason: str) -> None:
        if self.failure is None:
            log.warning("loop closure off, flying on VIO (last correction kept): %s", reason)
            self.failure = reason
            self._count("failures")

    def _process(self, job: _Job) -> None:
        left, right = job.image_left, job.image_right
        if self._rectify is not None:
            left, right = self._rectify(left, right)
        features = extract_place_features(
            left, right, self.map.K_rectified, self.map.baseline_m, num_features=self.config.num_features
        )
        self._count("keyframes")
        if job.T_map_body is not None or self.failure is not None:
            T_map_body = job.T_map_body if job.T_map_body is not None else self._T_map_odom @ job.T_odom_body
            self.map.add(MapKeyframe(job.keyframe_id, job.t_ns, T_map_body, features))
            return
        self._add_to_graph(job)
        if self.failure is None:
            for match in self._verified_matches(job, features):
                self._gate(job, match)
        T_map_body = self._T_map_graph @ self._T_graph_odom @ job.T_odom_body
        self.map.add(MapKeyframe(job.keyframe_id, job.t_ns, T_map_body, features))
        self._live_ids.append(job.keyframe_id)
        if self.failure is None:
            self._take_snapshot(wait=not self.config.threaded)

    def _add_to_graph(self, job: _Job) -> None:
        c = self.config
        previous = self._live_ids[-1] if self._live_ids else None
        self._odom[job.keyframe_id] = (job.T_odom_body, job.odometry_covariance, job.path_m, job.t_ns)
        try:
            if previous is None:
                prior = np.diag([1e-6] * 3 + [1e-4] * 3)
                self._graph.submit_first(job.keyframe_id, job.T_odom_body, prior, c.pose_graph_timeout_s)
                return
            T_prev, cov_prev, path_prev, _ = self._odom[previous]
            T_from_to = invert_transform(T_prev) @ job.T_odom_body
            step_m = float(np.linalg.norm(T_from_to[:3, 3]))
            sigma_m = c.odometry_sigma_floor_m + c.odometry_sigma_fraction * step_m
            sigma_rad = c.odometry_sigma_floor_rad + c.odometry_sigma_rad_per_m * step_m
            # VIO drifts systematically (a scale or yaw error), not as a random walk of VO's own sigma: the
            # floor keeps the odometry loose enough for a verified loop to bend it (else the robust kernel
            # would call true loops outliers).
            floor = np.diag([sigma_rad**2] * 3 + [sigma_m**2] * 3)
            covariance = job.odometry_covariance - cov_prev
            # A difference of sums may lose definiteness to rounding: its non-negative part plus the floor.
            eigenvalues, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
            covariance = (vectors * np.maximum(eigenvalues, 0.0)) @ vectors.T + floor
            self._graph.submit_odometry(
                previous, job.keyframe_id, T_from_to, covariance, c.pose_graph_timeout_s
            )
        except EstimationError as error:  # queue full past its deadline, worker stopped, input refused
            self._fail(f"pose graph refused keyframe {job.keyframe_id}: {error}")

    def _verified_matches(self, job: _Job, features: PlaceFeatures) -> list[_Match]:
        c = self.config
        recent = {k for k in self._live_ids if job.t_ns - self._odom[k][3] < c.exclude_recent_s * 1e9}
        found = self.map.candidates(features, c.max_candidates, exclude=recent, min_score=c.min_score)
        matches = []
        for candidate in found:
            keyframe = self.map.get(candidate.keyframe_id)
            verified = verify_loop(features, keyframe.features, self.map.K_rectified, self._verification)
            self._count("candidates_verified")
            if not verified.accepted:
                self._count("candidates_refused")
                continue
            T, covariance = _body_loop(self.map.T_body_cam0, verified.T_candidate_query, verified.covariance)
            covariance = covariance * c.loop_sigma_scale**2
            matches.append(
                _Match(
                    job.keyframe_id, keyframe.keyframe_id, T, covariance, keyframe.fixed, verified.num_inliers
                )
            )
        return matches

    def _graph_pose(self, keyframe_id: int) -> np.ndarray:
        """The current graph-frame estimate of a live keyframe."""
        if keyframe_id in self._graph_poses:
            return self._graph_poses[keyframe_id]
        return self._T_graph_odom @ self._odom[keyframe_id][0]

    def _map_pose(self, keyframe_id: int) -> np.ndarray:
        """The map-frame pose of a candidate: a prior map's fixed pose, or the live graph estimate."""
        keyframe = self.map.get(keyframe_id)
        if keyframe.fixed:
            return keyframe.T_map_body
        return self._T_map_graph @ self._graph_pose(keyframe_id)

    def _record(self, match: _Match, accepted: bool, reason: str) -> None:
        self.events.append(
            LoopEvent(
                match.query_id,
                match.candidate_id,
                match.T_candidate_query,
                accepted,
                reason,
                match.fixed,
                match.num_inliers,
                match.sigma_m,
                match.sigma_deg,
            )  # fmt: skip
        )
        kind = "relocalisations" if match.fixed else "loops"
        self._count(f"{kind}_{'accepted' if accepted else 'refused'}")
        if not accepted:
            log.info(
                "%s %d -> %d refused: %s",
                "relocalisation" if match.fixed else "loop", match.query_id, match.candidate_id, reason,
            )  # fmt: skip

    def _gate(self, job: _Job, match: _Match) -> None:
        c = self.config
        if match.sigma_m > c.max_loop_sigma_m or match.sigma_deg > c.max_loop_sigma_deg:
            # Far stereo points give a loop pose good to a metre: too vague to correct a drift of that size,
            # and a precise-looking wrong pose is what bends a map.
            self._record(
                match, False,
                f"too uncertain: sigma {match.sigma_m:.2f} m / {match.sigma_deg:.1f} deg "
                f"(> {c.max_loop_sigma_m} m / {c.max_loop_sigma_deg} deg)",
            )  # fmt: skip
            return
        if match.fixed and self._relocalised:
            # Relocalised once: the map frame is the prior's; later matches are not needed to hold it.
            self._record(match, False, "relocalised already")
            return
        if not match.fixed:
            predicted = invert_transform(self._graph_pose(match.candidate_id)) @ self._graph_pose(
                match.query_id
            )
            path_m = job.path_m - self._odom[match.candidate_id][2]
            error_m, error_deg = _pose_difference(predicted, match.T_candidate_query)
            limit_m = c.drift_floor_m + c.drift_fraction * path_m
            limit_deg = c.drift_floor_deg + c.drift_deg_per_m * path_m
            if error_m > limit_m or error_deg > limit_deg:
                self._record(
                    match, False,
                    f"disagrees with the odometry by {error_m:.2f} m / {error_deg:.1f} deg "
                    f"(> {limit_m:.2f} m / {limit_deg:.1f} deg after {path_m:.0f} m of path)",
                )  # fmt: skip
                return
        support = next((p for p in reversed(self._pending) if self._agree(p, match)), None)
        if support is None:
            self._pending.append(match)
            while self._pending and self._expired(self._pending[0]):  # waited past the window
                expired = self._pending.popleft()
                self._record(expired, False, "no second match agreed within the window")
            return
        if match.fixed:
            self._relocalise(match)
            self._pending = deque(p for p in self._pending if not p.fixed)
            return
        for loop in (support, match):
            if loop in self._pending:
                self._pending.remove(loop)
            self._submit_loop(loop)
        # Other waiting matches that agree with this loop go in too.
        for waiting in [p for p in self._pending if not p.fixed and self._agree(p, match)]:
            self._pending.remove(waiting)
            self._submit_loop(waiting)

    def _expired(self, match: _Match) -> bool:
        """The match has waited more than ``support_window`` query keyframes."""
        ids = self._live_ids
        if match.query_id not in ids:
            return False
        return len(ids) - ids.index(match.query_id) > self.config.support_window

    def _agree(self, a: _Match, b: _Match) -> bool:
        """Two matches from different query keyframes to different candidates predict the same motion between
        the query keyframes as the odometry does (through the candidates' relative pose in the map),
        whatever the current correction."""
        # Two views of one candidate agree with each other whatever the candidate's pose: the support must
        # come from another candidate keyframe (it checks the map's layout, not only the query's motion).
        if a.query_id == b.query_id or a.candidate_id == b.candidate_id or a.fixed != b.fixed:
            return False
        c = self.config
        T_ca_cb = invert_transform(self._map_pose(a.candidate_id)) @ self._map_pose(b.candidate_id)
        T_qa_qb_loops = invert_transform(a.T_candidate_query) @ T_ca_cb @ b.T_candidate_query
        T_qa_qb_odom = invert_transform(self._odom[a.query_id][0]) @ self._odom[b.query_id][0]
        path_q = abs(self._odom[b.query_id][2] - self._odom[a.query_id][2])
        path_c = float(np.linalg.norm(T_ca_cb[:3, 3]))
        error_m, error_deg = _pose_difference(T_qa_qb_odom, T_qa_qb_loops)
        return error_m <= c.agree_floor_m + c.agree_fraction * (path_q + path_c) and error_deg <= c.agree_deg

    def _submit_loop(self, match: _Match) -> None:
        try:
            self._graph.submit_loop(
                match.candidate_id, match.query_id, match.T_candidate_query, match.covariance,
                self.config.pose_graph_timeout_s,
            )  # fmt: skip
        except EstimationError as error:
            self._fail(f"pose graph refused a loop: {error}")
            return
        self._record(match, True, "accepted")

    def _relocalise(self, match: _Match) -> None:
        T_map_query = self.map.get(match.candidate_id).T_map_body @ match.T_candidate_query
        T_map_graph = T_map_query @ invert_transform(self._graph_pose(match.query_id))
        with self._lock:
            self._T_map_graph = T_map_graph
            self._T_map_odom = T_map_graph @ self._T_graph_odom
            self._relocalised = True
        self._record(match, True, "accepted")
        self.map.re_anchor({k: T_map_graph @ self._graph_pose(k) for k in self._live_ids})
        log.info("relocalised against prior keyframe %d", match.candidate_id)

    def _take_snapshot(self, wait: bool) -> None:
        try:
            if wait:
                snapshot = self._graph.wait_for_revision(self._revision + 1, self.config.pose_graph_timeout_s)
            else:
                snapshot = self._graph.latest()
        except EstimationError as error:
            self._fail(f"pose graph missed its deadline: {error}")
            return
        if snapshot.revision <= self._revision:
            return
        self._revision = snapshot.revision
        # Loops the robust kernel treats as outliers now (a later snapshot may take them back).
        outliers = {check.index for check in snapshot.loop_checks if check.refused}
        for index in outliers - self._outliers:
            check = snapshot.loop_checks[index]
            log.info("loop %d -> %d down-weighted by the pose graph", check.key_to, check.key_from)
        self._outliers = outliers
        self._count("loops_down_weighted", len(outliers), replace=True)
        poses = {k: T for k, T in snapshot.poses_world_body.items() if k in self._odom}
        if not poses:
            return
        newest = max(poses, key=lambda k: self._odom[k][3])
        self._graph_poses.update(poses)
        T_graph_odom = poses[newest] @ invert_transform(self._odom[newest][0])
        with self._lock:
            self._T_graph_odom = T_graph_odom
            self._T_map_odom = self._T_map_graph @ T_graph_odom
        self.map.re_anchor({k: self._T_map_graph @ T for k, T in poses.items() if k in self.map})

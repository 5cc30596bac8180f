"""The pose graph run off the estimator's thread: a worker with a bounded queue that publishes snapshots.

The estimator submits keyframes, verified loops and GPS positions and goes on; the worker applies them in
order, optimises with iSAM2 and publishes the corrected ``T_world_body`` of every keyframe as a
:class:`PoseGraphSnapshot` with a revision number (through a callback and :meth:`PoseGraphWorker.latest`).
Input is validated on the caller's thread, so a bad measurement is refused where it was made.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mapping.errors import EstimationError
from mapping.pose_graph import (
    LoopCheck,
    PoseGraph,
    PoseGraphInputError,
    check_covariance,
    check_gps,
    check_transform,
)

log = logging.getLogger(__name__)


class PoseGraphTimeoutError(EstimationError, TimeoutError):
    """The pose-graph worker did not take or finish work before its deadline."""


@dataclass(frozen=True)
class PoseGraphSnapshot:
    """The corrected poses after one optimisation.

    Attributes:
        revision: increases by one per published optimisation (0: nothing optimised yet).
        poses_world_body: keyframe key -> 4x4 ``T_world_body`` (world ENU, metres).
        loop_checks: how each accepted loop fits (``refused`` ones were down-weighted as outliers).
        failed_updates: how many updates gtsam refused so far (each kept the previous estimate).
    """

    revision: int
    poses_world_body: dict[int, np.ndarray] = field(default_factory=dict)
    loop_checks: tuple[LoopCheck, ...] = ()
    failed_updates: int = 0


_STOP = object()


class PoseGraphWorker:
    """A thread that owns a :class:`PoseGraph`; every call of it returns within its deadline.

    Args:
        pose_graph: the graph to own (no other thread may touch it afterwards); a default one if None.
        on_update: called on the worker thread with each new snapshot; keep it short.
        queue_size: the most items waiting; a full queue makes ``submit_*`` wait up to ``timeout_s``.
    """

    def __init__(
        self,
        pose_graph: PoseGraph | None = None,
        on_update: Callable[[PoseGraphSnapshot], None] | None = None,
        queue_size: int = 256,
    ) -> None:
        self._graph = pose_graph if pose_graph is not None else PoseGraph()
        self._on_update = on_update
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._known_keys: set[int] = set(self._graph.keys)  # keys submitted so far, for refusing loops early
        self._batch_keys: set[int] = set()  # new keyframes of the update being made (worker thread)
        self._lock = threading.Lock()
        self._published = threading.Condition(self._lock)
        self._snapshot = PoseGraphSnapshot(revision=0)
        self._failed = 0
        self._thread = threading.Thread(target=self._run, name="pose-graph", daemon=True)
        self._thread.start()

    # ---- submitting (caller's thread) ---------------------------------------------------------------

    def submit_first(
        self, key: int, T_world_body: np.ndarray, covariance: np.ndarray, timeout_s: float = 1.0
    ):
        """Queue the first keyframe with its prior (see :meth:`PoseGraph.add_first`)."""
        args = (key, *_measurement(T_world_body, covariance, "T_world_body"))
        self._submit("first", args, timeout_s, "submit_first()", new_key=key)

    def submit_odometry(
        self,
        key_from: int,
        key_to: int,
        T_from_to: np.ndarray,
        covariance: np.ndarray,
        timeout_s: float = 1.0,
    ) -> None:
        """Queue a new keyframe with its odometry (see :meth:`PoseGraph.add_odometry`)."""
        args = (key_from, key_to, *_measurement(T_from_to, covariance, "T_from_to"))
        self._submit("odometry", args, timeout_s, "submit_odometry()", needs=(key_from,), new_key=key_to)

    def submit_loop(
        self,
        key_from: int,
        key_to: int,
        T_from_to: np.ndarray,
        covariance: np.ndarray,
        timeout_s: float = 1.0,
    ) -> None:
        """Queue a verified loop between submitted keyframes (see :meth:`PoseGraph.add_loop`)."""
        args = (key_from, key_to, *_measurement(T_from_to, covariance, "T_from_to"))
        self._submit("loop", args, timeout_s, "submit_loop()", needs=(key_from, key_to))

    def submit_gps(
        self, key: int, position_world_m: np.ndarray, sigma_m: float | np.ndarray, timeout_s: float = 1.0
    ) -> None:
        """Queue a GPS position prior on a submitted keyframe (see :meth:`PoseGraph.add_gps`)."""
        args = (key, *check_gps(position_world_m, sigma_m))
        self._submit("gps", args, timeout_s, "submit_gps()", needs=(key,))

    def _submit(
        self, kind: str, args: tuple, timeout_s: float, origin: str, needs: tuple[int, ...] = (),
        new_key: int | None = None,
    ) -> None:  # fmt: skip
        """Refuse an item naming a keyframe not submitted (or a keyframe again), then queue it. A new key is
        known from before it is queued, so a failed update that drops it can forget it again."""
        with self._lock:
            for key in needs:
                if key not in self._known_keys:
                    raise PoseGraphInputError(f"unknown keyframe {key}", origin=origin)
            if new_key is not None:
                if kind == "first" and self._known_keys:
                    raise PoseGraphInputError("the graph has a first keyframe already", origin=origin)
                if new_key in self._known_keys:
                    raise PoseGraphInputError(f"keyframe {new_key} was submitted already", origin=origin)
                self._known_keys.add(new_key)
        try:
            self._put((kind, args), timeout_s)
        except BaseException:
            with self._lock:
                self._known_keys.discard(new_key)
            raise

    # ---- reading (any thread) -----------------------------------------------------------------------

    def latest(self) -> PoseGraphSnapshot:
        """The newest published snapshot (revision 0 before the first optimisation)."""
        with self._lock:
            return self._snapshot

    def wait_for_revision(self, revision: int, timeout_s: float) -> PoseGraphSnapshot:
        """The first snapshot with at least ``revision``; raises PoseGraphTimeoutError past ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._published:
            while self._snapshot.revision < revision:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    raise PoseGraphTimeoutError(
                        f"no pose-graph revision {revision} within {timeout_s} s",
                        origin="wait_for_revision()",
                    )
                self._published.wait(left)
            return self._snapshot

    def stop(self, timeout_s: float = 2.0) -> None:
        """Finish the queued work and end the thread; raises PoseGraphTimeoutError if it does not in time."""
        if self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=timeout_s)
            except queue.Full:
                raise PoseGraphTimeoutError("pose-graph queue full at stop()", origin="stop()") from None
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise PoseGraphTimeoutError(
                    f"pose-graph worker still running after {timeout_s} s", origin="stop()"
                )

    # ---- worker thread ------------------------------------------------------------------------------

    def _put(self, item, timeout_s: float) -> None:
        if not self._thread.is_alive():
            raise EstimationError("the pose-graph worker has stopped", origin="submit")
        try:
            self._queue.put(item, timeout=timeout_s)
        except queue.Full:
            raise PoseGraphTimeoutError(f"pose-graph queue full for {timeout_s} s", origin="submit") from None

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            self._apply(item)
            # Backlogged items go into the same iSAM2 update: one optimisation per batch keeps up with bursts.
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    self._optimise()
                    return
                self._apply(item)
            self._optimise()

    def _apply(self, item) -> None:
        kind, args = item
        adders = {
            "first": self._graph.add_first,
            "odometry": self._graph.add_odometry,
            "loop": self._graph.add_loop,
            "gps": self._graph.add_gps,
        }
        try:
            adders[kind](*args)
        except (PoseGraphInputError, RuntimeError) as error:  # e.g. a keyframe dropped with a failed batch
            log.warning("pose-graph %s refused: %s", kind, error)
        if kind in ("first", "odometry"):
            self._batch_keys.add(args[0] if kind == "first" else args[1])

    def _optimise(self) -> None:
        try:
            ok = self._graph.update()
        except Exception:  # PoseGraph.update handles gtsam's errors; anything else must not end the thread
            log.exception("pose-graph update crashed; previous estimate kept")
            ok = False
        self._failed += 0 if ok else 1
        # A failed update drops its batch's keyframes: forget them, so they can be submitted again (and
        # what names them is refused on the caller's thread, not lost on this one).
        dropped, self._batch_keys = self._batch_keys - self._graph.keys, set()
        snapshot = PoseGraphSnapshot(
            revision=self._snapshot.revision + 1,
            poses_world_body=self._graph.poses_world_body(),
            loop_checks=tuple(self._graph.loop_checks()),
            failed_updates=self._failed,
        )
        with self._published:
            self._known_keys -= dropped
            self._snapshot = snapshot
            self._published.notify_all()
        if self._on_update is not None:
            try:
                self._on_update(snapshot)
            except Exception:  # a subscriber's bug must not stop loop closure
                log.exception("pose-graph on_update callback failed")


def _measurement(T: np.ndarray, covariance: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A transform and its 6x6 covariance, checked on the caller's thread (a bad one raises there)."""
    return check_transform(T, name).matrix(), check_covariance(covariance, 6, "covariance")

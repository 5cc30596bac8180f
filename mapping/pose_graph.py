"""The loop-closure back end: a gtsam pose graph over keyframe poses, optimised incrementally with iSAM2.

Keyframe poses are ``T_world_body`` (world ENU, body FLU, metres). Odometry and loop constraints are relative
poses ``T_from_to`` (frame of keyframe ``to`` in the frame of keyframe ``from``) with 6x6 covariances in
gtsam's Pose3 tangent order: rotation first (rad², about the body axes of ``to``), then translation (m²).
Loops carry a robust kernel so that a wrong loop that passed verification is down-weighted rather than
bending the map; :meth:`PoseGraph.loop_checks` says which loops the kernel refused, so the caller can log
them.

A failed update (a gtsam exception, an indeterminant system) is logged, its factors are dropped and the
previous estimate is kept: the corrected poses never jump because of a bad batch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np

from mapping.errors import EstimationError
from mapping.frames import is_rigid_transform

log = logging.getLogger(__name__)

Kernel = Literal["cauchy", "huber", "geman_mcclure", "none"]

#: A loop whose whitened residual exceeds 10 sigma (chi2 100) is called refused. Not the chi2(6) 99.9 %
#: bound (22.5): a redescending kernel leaves true loops a little beyond it (up to ~25 on the simulated
#: survey), while wrong loops sit at chi2 1e4-1e6, so 100 separates them with margin on both sides.
LOOP_CHI2_THRESHOLD = 100.0


class PoseGraphInputError(EstimationError, ValueError):
    """A measurement, covariance or keyframe key given to the pose graph is unusable."""


def make_kernel(kernel: Kernel, k: float) -> gtsam.noiseModel.mEstimator.Base | None:
    """The gtsam M-estimator named ``kernel`` with threshold ``k`` (in whitened units, i.e. sigmas)."""
    if kernel == "none":
        return None
    factories = {
        "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
        "huber": gtsam.noiseModel.mEstimator.Huber,
        "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
    }
    if kernel not in factories:
        raise PoseGraphInputError(f"unknown robust kernel {kernel!r}", origin="make_kernel()")
    return factories[kernel].Create(k)


def robust_noise(base: gtsam.noiseModel.Base, kernel: Kernel, k: float) -> gtsam.noiseModel.Base:
    """``base`` wrapped in the robust kernel (or ``base`` itself for ``"none"``)."""
    estimator = make_kernel(kernel, k)
    return base if estimator is None else gtsam.noiseModel.Robust.Create(estimator, base)


def check_transform(T: np.ndarray, name: str) -> gtsam.Pose3:
    """A finite rigid 4x4 transform as a gtsam Pose3; raises PoseGraphInputError naming ``name`` otherwise."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PoseGraphInputError(f"{name} must be a finite 4x4 transform", origin=name)
    if not is_rigid_transform(T):
        raise PoseGraphInputError(f"{name} is not a rigid transform (rotation not orthonormal)", origin=name)
    return gtsam.Pose3(T)


def check_covariance(covariance: np.ndarray, dim: int, name: str) -> np.ndarray:
    """A finite, symmetric, positive-definite ``dim`` x ``dim`` covariance; raises PoseGraphInputError."""
    covariance = np.asarray(covariance, dtype=float)
    if covariance.shape != (dim, dim) or not np.all(np.isfinite(covariance)):
        raise PoseGraphInputError(f"{name} must be a finite {dim}x{dim} covariance", origin=name)
    if not np.allclose(covariance, covariance.T, rtol=1e-9, atol=1e-12):
        raise PoseGraphInputError(f"{name} is not symmetric", origin=name)
    try:
        np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        raise PoseGraphInputError(f"{name} is not positive definite", origin=name) from None
    return covariance


def check_gps(position_world_m: np.ndarray, sigma_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A GPS position (3 finite values, m) and its sigmas (one or three, finite, > 0, m) as two 3-vectors."""
    position = np.asarray(position_world_m, dtype=float)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise PoseGraphInputError("position_world_m must be 3 finite values", origin="gps")
    sigmas = np.asarray(sigma_m, dtype=float)
    if sigmas.shape not in ((), (3,)) or not np.all(np.isfinite(sigmas)) or np.any(sigmas <= 0):
        raise PoseGraphInputError("sigma_m must be one or three finite positive values", origin="gps")
    return position, np.broadcast_to(sigmas, (3,)).copy()


@dataclass(frozen=True)
class LoopCheck:
    """How a loop constraint fits the current estimate.

    Attributes:
        index: the loop's number, in the order :meth:`PoseGraph.add_loop` accepted it.
        key_from, key_to: the keyframes it joins.
        chi2: squared whitened residual under the loop's own covariance (no kernel), unitless.
        weight: the robust kernel's weight at that residual (1 = fully trusted, ~0 = ignored).
        refused: ``chi2`` beyond the threshold: the kernel treats the loop as an outlier.
    """

    index: int
    key_from: int
    key_to: int
    chi2: float
    weight: float
    refused: bool


@dataclass
class _Loop:
    key_from: int
    key_to: int
    plain: gtsam.BetweenFactorPose3  # the same constraint without the kernel, to measure its residual
    estimator: gtsam.noiseModel.mEstimator.Base | None


class PoseGraph:
    """A keyframe pose graph in world ENU, kept optimised with gtsam iSAM2.

    Add keyframes (:meth:`add_first`, :meth:`add_odometry`), loops (:meth:`add_loop`) and GPS positions
    (:meth:`add_gps`); they wait until :meth:`update` hands them to iSAM2 as one batch. Not thread-safe: one
    owner (see :class:`mapping.pose_graph_worker.PoseGraphWorker`).

    Args:
        kernel: the robust kernel on loop constraints.
        kernel_k: its threshold in sigmas of the whitened residual.
        relinearize_threshold: iSAM2's relinearisation threshold on the tangent delta (rad / m).
        loop_iterations: extra iSAM2 iterations after a batch that holds a loop, so a large correction
            converges in the same update instead of over the next keyframes.
    """

    def __init__(
        self,
        kernel: Kernel = "geman_mcclure",
        kernel_k: float = 3.0,
        relinearize_threshold: float = 0.01,
        loop_iterations: int = 0,
    ) -> None:
        self.kernel: Kernel = kernel
        self.kernel_k = kernel_k
        make_kernel(kernel, kernel_k)  # refuse a bad name now rather than at the first loop
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(relinearize_threshold)
        self._params.relinearizeSkip = 1
        self._loop_iterations = loop_iterations
        self._isam = gtsam.ISAM2(self._params)
        self._graph = gtsam.NonlinearFactorGraph()  # every factor iSAM2 accepted, for rebuilds and batch LM
        self._estimate = gtsam.Values()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_loops: list[_Loop] = []
        self._loops: list[_Loop] = []
        self._keys: set[int] = set()

    # ---- building -------------------------------------------------------------------------------------

    @property
    def keys(self) -> frozenset[int]:
        """Keyframes added so far, pending or optimised."""
        return frozenset(self._keys)

    def add_first(self, key: int, T_world_body: np.ndarray, covariance: np.ndarray) -> None:
        """Start the graph at keyframe ``key`` with a prior on its pose (the gauge: world ENU origin).

        Args:
            key: keyframe id (non-negative int).
            T_world_body: 4x4 pose in world ENU, metres.
            covariance: 6x6 prior covariance, rotation (rad²) then translation (m²).
        """
        if self._keys:
            raise PoseGraphInputError("the graph has a first keyframe already", origin="add_first()")
        pose = check_transform(T_world_body, "T_world_body")
        noise = gtsam.noiseModel.Gaussian.Covariance(check_covariance(covariance, 6, "covariance"))
        self._pending_graph.add(gtsam.PriorFactorPose3(key, pose, noise))
        self._pending_values.insert(key, pose)
        self._keys.add(key)

    def add_odometry(self, key_from: int, key_to: int, T_from_to: np.ndarray, covariance: np.ndarray) -> None:
        """Add keyframe ``key_to`` after ``key_from`` with its odometry (between) constraint.

        Args:
            key_from: a keyframe already in the graph.
            key_to: the new keyframe.
            T_from_to: 4x4 pose of ``key_to`` in the body frame of ``key_from`` (metres).
            covariance: 6x6, rotation (rad²) then translation (m²).
        """
        self._require_key(key_from, "add_odometry()")
        if key_to in self._keys:
            raise PoseGraphInputError(f"keyframe {key_to} is already in the graph", origin="add_odometry()")
        measured = check_transform(T_from_to, "T_from_to")
        noise = gtsam.noiseModel.Gaussian.Covariance(check_covariance(covariance, 6, "covariance"))
        self._pending_graph.add(gtsam.BetweenFactorPose3(key_from, key_to, measured, noise))
        self._pending_values.insert(key_to, self._guess(key_from).compose(measured))
        self._keys.add(key_to)

    def add_loop(self, key_from: int, key_to: int, T_from_to: np.ndarray, covariance: np.ndarray) -> int:
        """Add a verified loop constraint between two known keyframes, under the robust kernel.

        Args:
            key_from, key_to: keyframes already in the graph.
            T_from_to: 4x4 pose of ``key_to`` in the body frame of ``key_from`` (metres).
            covariance: 6x6, rotation (rad²) then translation (m²).

        Returns:
            The loop's index, as :meth:`loop_checks` reports it.
        """
        for key in (key_from, key_to):
            self._require_key(key, "add_loop()")
        if key_from == key_to:
            raise PoseGraphInputError("a loop must join two different keyframes", origin="add_loop()")
        measured = check_transform(T_from_to, "T_from_to")
        base = gtsam.noiseModel.Gaussian.Covariance(check_covariance(covariance, 6, "covariance"))
        self._pending_graph.add(
            gtsam.BetweenFactorPose3(
                key_from, key_to, measured, robust_noise(base, self.kernel, self.kernel_k)
            )
        )
        plain = gtsam.BetweenFactorPose3(key_from, key_to, measured, base)
        self._pending_loops.append(_Loop(key_from, key_to, plain, make_kernel(self.kernel, self.kernel_k)))
        return len(self._loops) + len(self._pending_loops) - 1

    def add_gps(self, key: int, position_world_m: np.ndarray, sigma_m: float | np.ndarray) -> None:
        """Add a GPS position prior on keyframe ``key`` (the body origin, world ENU, metres).

        Args:
            key: a keyframe already in the graph.
            position_world_m: ENU position, metres.
            sigma_m: standard deviation, metres: one for all axes or (east, north, up).
        """
        self._require_key(key, "add_gps()")
        position, sigmas = check_gps(position_world_m, sigma_m)
        self._pending_graph.add(gtsam.GPSFactor(key, position, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))

    # ---- optimising -----------------------------------------------------------------------------------

    def update(self) -> bool:
        """Hand the pending factors to iSAM2 and refresh the estimate.

        Returns:
            True when the estimate was updated (or nothing was pending); False when gtsam failed: the failure
            is logged, the batch's factors and keyframes are dropped and the previous estimate is kept.
        """
        if self._pending_graph.size() == 0 and self._pending_values.size() == 0:
            return True
        has_loop = bool(self._pending_loops)
        try:
            self._isam.update(self._pending_graph, self._pending_values)
            for _ in range(self._loop_iterations if has_loop else 0):
                self._isam.update()
            estimate = self._isam.calculateEstimate()
            if not _values_finite(estimate):
                raise RuntimeError("iSAM2 returned a non-finite estimate")
        except RuntimeError as error:  # gtsam raises IndeterminantLinearSystemException etc. as RuntimeError
            log.warning("pose-graph update refused, previous estimate kept: %s", str(error).strip())
            self._drop_pending()
            self._rebuild()
            return False
        self._graph.push_back(self._pending_graph)
        self._estimate = estimate
        self._loops.extend(self._pending_loops)
        self._clear_pending()
        return True

    def optimize_batch(self, max_iterations: int = 100) -> gtsam.Values:
        """Levenberg-Marquardt over every accepted factor from the current estimate, for checking iSAM2."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        return gtsam.LevenbergMarquardtOptimizer(self._graph, self._estimate, params).optimize()

    # ---- reading --------------------------------------------------------------------------------------

    @property
    def values(self) -> gtsam.Values:
        """The current optimised estimate (gtsam Values of Pose3 by keyframe key)."""
        return self._estimate

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """Every factor accepted so far (loops with their kernel)."""
        return self._graph

    def poses_world_body(self) -> dict[int, np.ndarray]:
        """The optimised ``T_world_body`` (4x4, world ENU, metres) of each keyframe updated so far."""
        keys, poses = _pose_array(self._estimate)
        return dict(zip(keys, poses, strict=True))

    def loop_checks(self, chi2_threshold: float = LOOP_CHI2_THRESHOLD) -> list[LoopCheck]:
        """How each accepted loop fits the current estimate; ``refused`` where chi2 exceeds the threshold."""
        checks = []
        for index, loop in enumerate(self._loops):
            chi2 = 2.0 * loop.plain.error(self._estimate)
            weight = 1.0 if loop.estimator is None else float(loop.estimator.weight(np.sqrt(chi2)))
            checks.append(LoopCheck(index, loop.key_from, loop.key_to, chi2, weight, chi2 > chi2_threshold))
        return checks

    # ---- internals ------------------------------------------------------------------------------------

    def _require_key(self, key: int, origin: str) -> None:
        if key not in self._keys:
            raise PoseGraphInputError(f"unknown keyframe {key}", origin=origin)

    def _guess(self, key: int) -> gtsam.Pose3:
        if self._pending_values.exists(key):
            return self._pending_values.atPose3(key)
        return self._estimate.atPose3(key)

    def _clear_pending(self) -> None:
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_loops = []

    def _drop_pending(self) -> None:
        for key in self._pending_values.keys():
            self._keys.discard(key)
        self._clear_pending()

    def _rebuild(self) -> None:
        """A fresh iSAM2 on the accepted factors, linearised at the kept estimate: a failed update may have
        left the old one half-modified."""
        self._isam = gtsam.ISAM2(self._params)
        if self._graph.size():
            self._isam.update(self._graph, self._estimate)


def _pose_array(values: gtsam.Values) -> tuple[list[int], np.ndarray]:
    """Keys (ascending) and their poses as an N x 4 x 4 array, read in one C++ call: a Python loop over
    ``atPose3`` cost ~8 ms at 1,000 keyframes, most of an update."""
    rows = gtsam.utilities.extractPose3(values)  # per pose: R row-major (9), then t (3)
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
    poses[:, :3, 3] = rows[:, 9:]
    poses[:, 3, 3] = 1.0
    return [int(k) for k in values.keys()], poses


def _values_finite(values: gtsam.Values) -> bool:
    return bool(np.all(np.isfinite(gtsam.utilities.extractPose3(values))))

"""Whole-graph tools around the pose graph: g2o files, batch LM, iSAM2 replay, wrong loops, simulated surveys.

These check :mod:`mapping.pose_graph` against published graphs (2D ``Pose2`` and 3D ``Pose3`` g2o files, the
TORO-style ``sphere2500`` of the gtsam wheel) and measure how robust kernels cope with wrong loops. Graphs are
gtsam ``NonlinearFactorGraph`` objects as ``gtsam.readG2o`` returns them: consecutive keys are odometry, any
other between factor is a loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from mapping.errors import DataError
from mapping.evaluation import umeyama_alignment
from mapping.pose_graph import Kernel, PoseGraph, robust_noise


@dataclass
class BatchResult:
    """A batch optimisation: the optimum, its error, the iterations and the wall time (s)."""

    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    time_s: float


def read_g2o(path: Path, is_3d: bool) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Read a g2o (or TORO ``EDGE3``) file; an initial guess chained from odometry where it has no vertices.

    Raises:
        DataError: the file is missing or holds no between factors.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"pose-graph file {path} is missing", origin=str(path))
    graph, initial = gtsam.readG2o(str(path), is_3d)
    if graph.size() == 0:
        raise DataError(f"pose-graph file {path} holds no edges", origin=str(path))
    if initial.size() == 0:
        initial = chain_odometry(graph, is_3d)
    return graph, initial


def _between_factors(graph: gtsam.NonlinearFactorGraph):
    for index in range(graph.size()):
        factor = graph.at(index)
        if factor is not None and len(factor.keys()) == 2 and hasattr(factor, "measured"):
            yield index, factor


def is_odometry(factor) -> bool:
    """Consecutive keys: the odometry chain, as the g2o files order it."""
    key_a, key_b = factor.keys()
    return abs(int(key_b) - int(key_a)) == 1


def chain_odometry(graph: gtsam.NonlinearFactorGraph, is_3d: bool) -> gtsam.Values:
    """Poses composed along the odometry factors from the identity at the lowest key (dead reckoning)."""
    steps = {int(f.keys()[0]): f.measured() for _, f in _between_factors(graph) if _is_forward_step(f)}
    first = min(steps)
    values = gtsam.Values()
    pose = gtsam.Pose3() if is_3d else gtsam.Pose2()
    values.insert(first, pose)
    key = first
    while key in steps:
        pose = pose.compose(steps[key])
        key += 1
        values.insert(key, pose)
    return values


def _is_forward_step(factor) -> bool:
    key_a, key_b = factor.keys()
    return int(key_b) == int(key_a) + 1


def anchored(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is_3d: bool
) -> gtsam.NonlinearFactorGraph:
    """``graph`` with a tight prior on its first pose at the initial guess: the gauge g2o files leave open."""
    out = gtsam.NonlinearFactorGraph(graph)
    first = min(initial.keys())
    if is_3d:
        out.add(
            gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
        )
    else:
        out.add(
            gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
        )
    return out


def optimize_lm(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 100
) -> BatchResult:
    """Levenberg-Marquardt to convergence (gtsam defaults) from ``initial``."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    tic = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = optimizer.optimize()
    elapsed = time.perf_counter() - tic
    return BatchResult(values, graph.error(initial), graph.error(values), optimizer.iterations(), elapsed)


def replay_isam2(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, relinearize_threshold: float = 0.01
) -> tuple[gtsam.Values, list[float]]:
    """Feed ``graph`` to iSAM2 one key at a time, as keyframes arrive in flight.

    Each key is added with the factors whose highest key it is, its initial value composed from the current
    estimate of the previous key (not the file's guess, which a robot would not have).

    Returns:
        The final estimate and the wall time (s) of every update.
    """
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    by_key: dict[int, list[int]] = {}
    for index in range(graph.size()):
        by_key.setdefault(max(int(k) for k in graph.at(index).keys()), []).append(index)
    steps = {int(f.keys()[0]): f.measured() for _, f in _between_factors(graph) if _is_forward_step(f)}
    is_3d = _has_pose3(initial)
    times = []
    estimate = gtsam.Values()
    for key in sorted(int(k) for k in initial.keys()):
        new_values = gtsam.Values()
        if key - 1 in steps and estimate.exists(key - 1):
            previous = estimate.atPose3(key - 1) if is_3d else estimate.atPose2(key - 1)
            new_values.insert(key, previous.compose(steps[key - 1]))
        else:
            new_values.insert(key, initial.atPose3(key) if is_3d else initial.atPose2(key))
        new_factors = gtsam.NonlinearFactorGraph()
        for index in by_key.get(key, []):
            new_factors.add(graph.at(index))
        tic = time.perf_counter()
        isam.update(new_factors, new_values)
        estimate = isam.calculateEstimate()
        times.append(time.perf_counter() - tic)
    return estimate, times


def _has_pose3(values: gtsam.Values) -> bool:
    try:
        values.atPose3(min(values.keys()))
    except RuntimeError:
        return False
    return True


def robustify_loops(
    graph: gtsam.NonlinearFactorGraph, kernel: Kernel, k: float
) -> gtsam.NonlinearFactorGraph:
    """A copy of ``graph`` whose loop factors (non-consecutive keys) carry the robust kernel."""
    out = gtsam.NonlinearFactorGraph()
    for index in range(graph.size()):
        factor = graph.at(index)
        if hasattr(factor, "measured") and len(factor.keys()) == 2 and not is_odometry(factor):
            key_a, key_b = factor.keys()
            factor = type(factor)(
                key_a, key_b, factor.measured(), robust_noise(factor.noiseModel(), kernel, k)
            )
        out.add(factor)
    return out


def add_wrong_loops(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, fraction: float, rng: np.random.Generator
) -> tuple[gtsam.NonlinearFactorGraph, list[tuple[int, int]]]:
    """``graph`` plus ``fraction`` x its loop count of wrong loops: random pairs, random relative poses.

    Each wrong loop takes the noise model of a true loop of the graph, so only its residual gives it away.

    Returns:
        The new graph and the key pairs of the wrong loops.
    """
    loops = [f for _, f in _between_factors(graph) if not is_odometry(f)]
    keys = np.array(sorted(int(k) for k in initial.keys()))
    is_3d = _has_pose3(initial)
    out = gtsam.NonlinearFactorGraph(graph)
    pairs = []
    for _ in range(round(fraction * len(loops))):
        key_a, key_b = (int(k) for k in rng.choice(keys, size=2, replace=False))
        noise = loops[int(rng.integers(len(loops)))].noiseModel()
        if is_3d:
            measured = gtsam.Pose3(
                gtsam.Rot3.Expmap(rng.uniform(-np.pi, np.pi, 3) / np.sqrt(3)), rng.uniform(-10, 10, 3)
            )
            out.add(gtsam.BetweenFactorPose3(key_a, key_b, measured, noise))
        else:
            measured = gtsam.Pose2(*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi))
            out.add(gtsam.BetweenFactorPose2(key_a, key_b, measured, noise))
        pairs.append((key_a, key_b))
    return out, pairs


def positions(values: gtsam.Values) -> np.ndarray:
    """Positions (N x 2 or N x 3, metres) of the poses in ``values``, in key order."""
    # One C++ call each, in ascending key order: per pose R (9) then t (3), or x, y, theta.
    if _has_pose3(values):
        return gtsam.utilities.extractPose3(values)[:, 9:]
    return gtsam.utilities.extractPose2(values)[:, :2]


def position_rmse(values: gtsam.Values, reference: gtsam.Values) -> float:
    """RMS position difference (m) between two estimates of the same keys in the same (anchored) gauge."""
    return float(np.sqrt(np.mean(np.sum((positions(values) - positions(reference)) ** 2, axis=1))))


@dataclass
class SimulatedSurvey:
    """A lawnmower survey flown twice over the same lines, as keyframes with noisy odometry and true loops.

    Attributes:
        truth: true ``T_world_body`` of every keyframe (4x4, world ENU, metres), key order.
        odometry: (key_from, key_to, T_from_to) measured with noise.
        loops: (key_from, key_to, T_from_to) measured with noise, between passes over the same place.
        odometry_covariance, loop_covariance: 6x6, rotation (rad²) then translation (m²).
    """

    truth: list[np.ndarray]
    odometry: list[tuple[int, int, np.ndarray]]
    loops: list[tuple[int, int, np.ndarray]]
    odometry_covariance: np.ndarray
    loop_covariance: np.ndarray


def simulate_survey(
    n_keyframes: int = 400, seed: int = 0, spacing_m: float = 2.0, loop_every: int = 10
) -> SimulatedSurvey:
    """Keyframes every ``spacing_m`` along 100 m survey lines 10 m apart at 30 m AGL, flown in two passes.

    The second pass re-flies the first's lines; every ``loop_every``-th keyframe of it closes a loop with the
    nearest keyframe of the first pass. Odometry noise (1 mrad, 2 cm per step) makes ~metres of drift.
    """
    rng = np.random.default_rng(seed)
    per_line = int(100 / spacing_m)
    truth = []
    half = n_keyframes // 2
    for index in range(n_keyframes):
        i = index % half
        line, along = divmod(i, per_line)
        forward = line % 2 == 0
        x = along * spacing_m if forward else 100 - along * spacing_m
        yaw = 0.0 if forward else np.pi
        T = np.eye(4)
        T[:3, :3] = gtsam.Rot3.Yaw(yaw).matrix()
        T[:3, 3] = [x, 10.0 * line, 30.0]
        truth.append(T)
    sigma_rot, sigma_t = 1e-3, 0.02
    odometry_cov = np.diag([sigma_rot**2] * 3 + [sigma_t**2] * 3)
    loop_cov = np.diag([0.005**2] * 3 + [0.05**2] * 3)
    odometry = [
        (k, k + 1, _noisy_between(truth[k], truth[k + 1], odometry_cov, rng)) for k in range(n_keyframes - 1)
    ]
    loops = []
    for key in range(half, n_keyframes, loop_every):
        match = key - half
        loops.append((match, key, _noisy_between(truth[match], truth[key], loop_cov, rng)))
    return SimulatedSurvey(truth, odometry, loops, odometry_cov, loop_cov)


def _noisy_between(T_world_a: np.ndarray, T_world_b: np.ndarray, covariance: np.ndarray, rng) -> np.ndarray:
    """T_a_b perturbed on the right by a tangent sample of ``covariance`` (gtsam Pose3 order)."""
    T_a_b = np.linalg.inv(T_world_a) @ T_world_b
    xi = rng.multivariate_normal(np.zeros(6), covariance)
    return (gtsam.Pose3(T_a_b) * gtsam.Pose3.Expmap(xi)).matrix()


def fly_survey(
    pose_graph: PoseGraph, survey: SimulatedSurvey, wrong_fraction: float = 0.0, seed: int = 0
) -> list[tuple[int, int]]:
    """Feed ``survey`` to ``pose_graph`` keyframe by keyframe, updating after each keyframe and each loop.

    ``wrong_fraction`` x the true loop count of wrong loops (random earlier keyframe, random relative pose,
    the true loops' covariance) are mixed in at random keyframes of the second pass.

    Returns:
        The key pairs of the wrong loops.
    """
    rng = np.random.default_rng(seed)
    n = len(survey.truth)
    loops = {key_to: (key_from, key_to, T) for key_from, key_to, T in survey.loops}
    n_wrong = round(wrong_fraction * len(survey.loops))
    wrong_at = set(int(k) for k in rng.choice(np.arange(n // 2, n), size=n_wrong, replace=False))
    wrong = []
    pose_graph.add_first(0, survey.truth[0], np.eye(6) * 1e-10)
    pose_graph.update()
    for key_from, key_to, T in survey.odometry:
        pose_graph.add_odometry(key_from, key_to, T, survey.odometry_covariance)
        pose_graph.update()
        batch = [loops[key_to]] if key_to in loops else []
        if key_to in wrong_at:
            batch.append(_wrong_loop(key_to, rng))
            wrong.append(batch[-1][:2])
        for loop in batch:
            pose_graph.add_loop(*loop, survey.loop_covariance)
            pose_graph.update()
    return wrong


def _wrong_loop(key_to: int, rng: np.random.Generator) -> tuple[int, int, np.ndarray]:
    key_from = int(rng.integers(0, key_to - 1))
    T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-1, 1, 3)), rng.uniform(-20, 20, 3)).matrix()
    return key_from, key_to, T


def truth_values(survey: SimulatedSurvey) -> gtsam.Values:
    """The survey's true poses as gtsam Values."""
    values = gtsam.Values()
    for key, T in enumerate(survey.truth):
        values.insert(key, gtsam.Pose3(T))
    return values


def aligned_position_rmse(values: gtsam.Values, reference: gtsam.Values) -> float:
    """RMS position difference (m) after the rigid (Umeyama, no scale) fit of ``values`` on ``reference``."""
    source, target = positions(values), positions(reference)
    if source.shape[1] == 2:
        source, target = (np.column_stack([p, np.zeros(len(p))]) for p in (source, target))
    T = umeyama_alignment(source, target)
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((moved - target) ** 2, axis=1))))

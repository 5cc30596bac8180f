"""Trajectory evaluation: absolute trajectory error (ATE), relative pose error (RPE), end-point drift.

Pure maths on arrays (no I/O, no plotting), after evo's ``core``: trajectories are matched by timestamp,
aligned (SE3 by Umeyama's method, or by the first pose), and compared. Positions are metres, angles radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping.frames import invert_transform, make_transform, so3_log
from mapping.messages import NavState


@dataclass(frozen=True)
class TrajectoryError:
    """Statistics of one error series (metres or radians).

    Attributes:
        rmse, mean, median, max: of the per-pose errors.
        count: number of poses (or pairs) compared.
    """

    rmse: float
    mean: float
    median: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> TrajectoryError:
        errors = np.asarray(errors, dtype=float)
        if errors.size == 0:
            raise ValueError("no poses to compare")
        return cls(
            float(np.sqrt(np.mean(errors**2))), float(errors.mean()), float(np.median(errors)),
            float(errors.max()), int(errors.size),
        )  # fmt: skip


def associate(
    t_est_ns: np.ndarray, t_ref_ns: np.ndarray, max_difference_ns: int = 10_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_est, i_ref) of the nearest-in-time pairs, each within ``max_difference_ns``."""
    t_est_ns = np.asarray(t_est_ns, dtype=np.int64)
    t_ref_ns = np.asarray(t_ref_ns, dtype=np.int64)
    if t_ref_ns.size == 0 or t_est_ns.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(t_ref_ns, kind="stable")
    sorted_ref = t_ref_ns[order]
    right = np.clip(np.searchsorted(sorted_ref, t_est_ns), 0, sorted_ref.size - 1)
    left = np.clip(right - 1, 0, sorted_ref.size - 1)
    pick = np.where(np.abs(sorted_ref[left] - t_est_ns) <= np.abs(sorted_ref[right] - t_est_ns), left, right)
    keep = np.abs(sorted_ref[pick] - t_est_ns) <= max_difference_ns
    return np.flatnonzero(keep), order[pick[keep]]


def umeyama_alignment(source_xyz: np.ndarray, target_xyz: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """The similarity (or rigid) transform ``T`` minimising ``sum |target - T(source)|^2`` (Umeyama 1991).

    Args:
        source_xyz, target_xyz: (N, 3) corresponding points, N >= 3 (not all collinear for a unique answer).
        with_scale: also estimate a scale (Sim3); the returned 4x4 then has ``s R`` in its top-left block.

    Returns:
        4x4 ``T_target_source``.
    """
    source = np.asarray(source_xyz, dtype=float)
    target = np.asarray(target_xyz, dtype=float)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or source.shape[0] < 2:
        raise ValueError(f"need two (N>=2, 3) arrays, got {source.shape} and {target.shape}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cs, ct = source - mu_s, target - mu_t
    covariance = ct.T @ cs / source.shape[0]
    U, D, Vt = np.linalg.svd(covariance)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(cs**2, axis=1))) if with_scale else 1.0
    T = make_transform(scale * R, mu_t - scale * R @ mu_s)
    return T


def errors_in_map_frame(
    map_t_ns: np.ndarray,
    map_xyz: np.ndarray,
    t_ns: np.ndarray,
    xyz: np.ndarray,
    truth_t_ns: np.ndarray,
    truth_xyz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Position errors of a run in another run's (the map's) frame: (matched ``t_ns``, errors in metres).

    The ground truth is moved into the map frame by the rigid alignment of the map run's own estimate onto it
    (so the map's drift is part of the error), then compared with the run's positions at the nearest truth
    times. ``*_xyz`` are (N, 3) positions, metres.
    """
    i, j = associate(map_t_ns, truth_t_ns)
    T_map_truth = invert_transform(umeyama_alignment(np.asarray(map_xyz)[i], np.asarray(truth_xyz)[j]))
    i, j = associate(t_ns, truth_t_ns)
    truth_in_map = np.asarray(truth_xyz)[j] @ T_map_truth[:3, :3].T + T_map_truth[:3, 3]
    return np.asarray(t_ns)[i], np.linalg.norm(np.asarray(xyz)[i] - truth_in_map, axis=1)


def _poses(states: Sequence[NavState] | np.ndarray) -> np.ndarray:
    if isinstance(states, np.ndarray):
        return states.reshape(-1, 4, 4)
    return np.array([state.T_world_body for state in states], dtype=float).reshape(-1, 4, 4)


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error.

    Attributes:
        translation_m: statistics of the position errors after alignment.
        rotation_rad: statistics of the orientation errors after alignment.
        T_ref_est: the alignment applied to the estimate.
        errors_m: (N,) per-pose position errors.
    """

    translation_m: TrajectoryError
    rotation_rad: TrajectoryError
    T_ref_est: np.ndarray
    errors_m: np.ndarray


def absolute_trajectory_error(
    estimate: Sequence[NavState] | np.ndarray,
    reference: Sequence[NavState] | np.ndarray,
    alignment: str = "se3",
) -> AteResult:
    """ATE of already associated pose lists (same length, same order).

    Args:
        estimate, reference: NavStates or (N, 4, 4) ``T_world_body`` arrays.
        alignment: ``"se3"`` (Umeyama, rigid), ``"sim3"`` (with scale), ``"first"`` (estimate's first pose
            moved onto the reference's first pose), or ``"none"``.
    """
    est, ref = _poses(estimate), _poses(reference)
    if est.shape != ref.shape:
        raise ValueError(f"estimate has {est.shape[0]} poses and reference {ref.shape[0]}: associate first")
    if est.shape[0] == 0:
        raise ValueError("no poses to compare")
    if alignment in ("se3", "sim3"):
        if est.shape[0] < 3:
            raise ValueError("SE3 alignment needs at least 3 poses")
        T = umeyama_alignment(est[:, :3, 3], ref[:, :3, 3], with_scale=alignment == "sim3")
    elif alignment == "first":
        T = ref[0] @ invert_transform(est[0])
    elif alignment == "none":
        T = np.eye(4)
    else:
        raise ValueError(f"alignment must be 'se3', 'sim3', 'first' or 'none', got {alignment!r}")
    aligned_xyz = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    errors = np.linalg.norm(aligned_xyz - ref[:, :3, 3], axis=1)
    R_align = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    rotation_errors = np.array(
        [np.linalg.norm(so3_log(r[:3, :3].T @ R_align @ e[:3, :3])) for e, r in zip(est, ref, strict=True)]
    )
    return AteResult(TrajectoryError.of(errors), TrajectoryError.of(rotation_errors), T, errors)


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pose pairs ``delta`` apart.

    Attributes:
        translation_m: statistics of the translation part of the relative errors.
        rotation_rad: statistics of the rotation angle of the relative errors.
    """

    translation_m: TrajectoryError
    rotation_rad: TrajectoryError


def relative_pose_error(
    estimate: Sequence[NavState] | np.ndarray,
    reference: Sequence[NavState] | np.ndarray,
    delta: int = 1,
) -> RpeResult:
    """RPE between poses ``i`` and ``i + delta`` (associated lists): ``inv(inv(Ri) Rj) (inv(Ei) Ej)``."""
    est, ref = _poses(estimate), _poses(reference)
    if est.shape != ref.shape:
        raise ValueError(f"estimate has {est.shape[0]} poses and reference {ref.shape[0]}: associate first")
    if delta < 1 or est.shape[0] <= delta:
        raise ValueError(f"need more than delta={delta} poses, got {est.shape[0]}")
    translation, rotation = [], []
    for i in range(est.shape[0] - delta):
        E = invert_transform(est[i]) @ est[i + delta]
        R = invert_transform(ref[i]) @ ref[i + delta]
        error = invert_transform(R) @ E
        translation.append(np.linalg.norm(error[:3, 3]))
        rotation.append(np.linalg.norm(so3_log(error[:3, :3])))
    return RpeResult(TrajectoryError.of(np.array(translation)), TrajectoryError.of(np.array(rotation)))


def path_length_m(poses: Sequence[NavState] | np.ndarray) -> float:
    """Length of the polyline through the positions, metres."""
    xyz = _poses(poses)[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1)))


def end_point_drift_percent(
    estimate: Sequence[NavState] | np.ndarray, reference: Sequence[NavState] | np.ndarray
) -> float:
    """End-point translation error as % of the reference path length, after aligning the first poses."""
    est, ref = _poses(estimate), _poses(reference)
    length = path_length_m(ref)
    if length <= 0.0:
        raise ValueError("the reference path has zero length")
    T = ref[0] @ invert_transform(est[0])
    end = T[:3, :3] @ est[-1, :3, 3] + T[:3, 3]
    return float(100.0 * np.linalg.norm(end - ref[-1, :3, 3]) / length)


@dataclass(frozen=True)
class TimeOffsetAte:
    """The SE3-aligned position ATE with the reference's clock shifted to fit best.

    Attributes:
        offset_s: the shift: the reference sample stamped ``t + offset_s`` is compared with the estimate at
            ``t`` (positive: the reference's stamps run late).
        translation_m: statistics of the position errors at that shift.
    """

    offset_s: float
    translation_m: TrajectoryError


def time_offset_ate(
    estimate: Sequence[NavState],
    reference: Sequence[NavState],
    max_offset_s: float = 0.02,
    step_s: float = 0.0005,
) -> TimeOffsetAte:
    """The ATE (SE3 alignment of positions) at the shift of the reference's clock, within
    ``+-max_offset_s`` in ``step_s`` steps, that gives the least rmse; reference positions are interpolated
    linearly at the shifted times (estimate poses outside the reference's span at a shift are left out).

    A reference recorded on its own clock (a motion-capture or laser tracker's positions) may run a few
    milliseconds off the sensors': at 0.5 m/s, 5 ms is 2.5 mm of error, as much as a good estimator's on a
    short clip. The fitted shift says how much of an ATE is that, for every system compared alike.
    """
    t_est = np.array([s.t_ns for s in estimate], dtype=np.int64)
    t_ref = np.array([s.t_ns for s in reference], dtype=np.int64)
    order = np.argsort(t_ref)
    t_ref, xyz_ref = t_ref[order], _poses(reference)[order, :3, 3]
    xyz_est = _poses(estimate)[:, :3, 3]
    best: TimeOffsetAte | None = None
    for offset_s in np.arange(-max_offset_s, max_offset_s + step_s / 2, step_s):
        t = t_est + int(round(offset_s * 1e9))
        inside = (t >= t_ref[0]) & (t <= t_ref[-1])
        if inside.sum() < 3:
            continue
        truth = np.stack([np.interp(t[inside], t_ref, xyz_ref[:, k]) for k in range(3)], axis=1)
        T = umeyama_alignment(xyz_est[inside], truth)
        errors = np.linalg.norm(xyz_est[inside] @ T[:3, :3].T + T[:3, 3] - truth, axis=1)
        result = TimeOffsetAte(float(offset_s), TrajectoryError.of(errors))
        if best is None or result.translation_m.rmse < best.translation_m.rmse:
            best = result
    if best is None:
        raise ValueError("fewer than 3 poses within the reference's time span at every shift")
    return best


@dataclass(frozen=True)
class Evaluation:
    """Everything :func:`evaluate` measures for one run."""

    matched: int
    path_length_m: float
    ate_se3: AteResult
    ate_first: AteResult
    rpe: RpeResult
    drift_percent: float


def evaluate(
    estimate: Sequence[NavState], reference: Sequence[NavState], max_difference_ns: int = 10_000_000
) -> Evaluation:
    """Associates by time, then computes ATE (SE3 and first-pose aligned), RPE (delta 1) and drift %."""
    i_est, i_ref = associate(
        np.array([s.t_ns for s in estimate]), np.array([s.t_ns for s in reference]), max_difference_ns
    )
    if i_est.size < 3:
        raise ValueError(f"only {i_est.size} poses matched in time (need 3)")
    est = _poses(estimate)[i_est]
    ref = _poses(reference)[i_ref]
    return Evaluation(
        matched=int(i_est.size),
        path_length_m=path_length_m(ref),
        ate_se3=absolute_trajectory_error(est, ref, "se3"),
        ate_first=absolute_trajectory_error(est, ref, "first"),
        rpe=relative_pose_error(est, ref, 1),
        drift_percent=end_point_drift_percent(est, ref),
    )

"""Visual-inertial alignment in motion: gyro bias, gravity, velocities and scale from VO poses and the IMU.

The way VINS-Mono and ORB-SLAM3 start without a static period. Given the body poses of the first ~1-2 s of
stereo VO (metric, in any world frame) and the IMU samples over them:

1. **Time offset and gyro bias** (rotation consistency): for every interval ``i -> j`` the gyro's
   preintegrated rotation must equal VO's, ``R_i^T R_j = dR_ij(b_g)``. Gauss-Newton on ``b_g`` (gtsam's
   first-order bias correction), repeated over a grid of camera-IMU time offsets; the offset with the
   smallest residual is the estimate (a check, not a correction: beyond ``max_time_offset_s`` the
   alignment is refused).
2. **Extrinsic rotation check** (hand-eye): the body rotation that best maps the VO rotations onto the
   gyro's, solved with the gyro bias; far from identity the alignment is refused (a wrong ``T_body_cam``).
3. **Gravity, velocities, scale** (linear): ``s (p_j - p_i) = v_i dt + g dt^2 / 2 + R_i dp_ij`` and
   ``v_j = v_i + g dt + R_i dv_ij`` over every interval, least squares in ``(v_0..v_n, g, s)``, weighted by
   the preintegration covariance. Stereo is metric: ``s`` is a check (~1), ``|g|`` another.
4. **Refinement** with ``|g|`` fixed (two tangent-plane unknowns, re-normalised, as VINS-Mono's
   ``RefineGravity``), scale 1, and optionally the accelerometer bias (first-order, with a prior).

The IMU maths is gtsam's (``PreintegratedCombinedMeasurements`` with zero gravity, ``predict`` for the bias
corrections); this module only sets up the least-squares problems. Frames: ``T_world_body`` takes body
(IMU) coordinates to the VO world; gravity and velocities come out in that world.

An alignment that fails a check comes back with ``accepted=False`` and a ``reason``; the caller stays
vision-only and says so (:class:`mapping.smoother.VisualInertialSmoother`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.imu_preintegration import (
    GRAVITY_MPS2,
    ImuNoise,
    make_bias,
    make_combined_params,
    preintegrate_arrays,
)

logger = logging.getLogger(__name__)


class AlignmentConfig(BaseModel):
    """Settings and acceptance checks of :func:`align_visual_inertial` (seconds, metres, radians).

    Attributes:
        window_s: VO span the alignment waits for.
        min_interval_s: poses closer than this to the previous one used are skipped (short intervals carry
            more VO noise than motion).
        max_interval_s: a longer gap between two poses (a frame rate that dropped, frames lost) makes the
            window unusable: the alignment waits for one without it.
        min_rotation_rad: the window must turn at least this much in total (gyro bias and the extrinsic
            check are not observable without rotation).
        max_time_offset_s, time_offset_step_s: grid of camera-IMU offsets searched.
        time_offset_tolerance_s: an offset estimated beyond this is refused (the rig's clocks disagree).
        max_rotation_rms_rad: rotation-consistency residual (per interval, after the gyro bias) allowed.
        max_extrinsic_error_rad: hand-eye rotation allowed between the rig's extrinsics and the data's.
        scale_tolerance: ``|s - 1|`` allowed (stereo VO is metric).
        gravity_tolerance_mps2: ``| |g| - 9.81 |`` allowed in the free linear solution.
        max_gyro_bias_radps: a larger gyro bias is refused (a wrong frame or a broken gyro).
        estimate_accel_bias: solve the accelerometer bias in the refinement.
        accel_bias_prior_mps2: its prior sigma (it is weakly observable over a short window).
        vo_position_sigma_m: VO position noise added to the IMU's in the weights.
    """

    model_config = ConfigDict(extra="forbid")

    window_s: float = Field(1.5, gt=0.0)
    min_interval_s: float = Field(0.09, ge=0.0)
    max_interval_s: float = Field(0.3, gt=0.0)
    min_rotation_rad: float = Field(0.2, ge=0.0)
    max_time_offset_s: float = Field(0.03, ge=0.0)
    time_offset_step_s: float = Field(0.0025, gt=0.0)
    time_offset_tolerance_s: float = Field(0.0075, ge=0.0)
    max_rotation_rms_rad: float = Field(0.004, gt=0.0)
    max_extrinsic_error_rad: float = Field(0.035, gt=0.0)
    scale_tolerance: float = Field(0.1, gt=0.0)
    gravity_tolerance_mps2: float = Field(1.0, gt=0.0)
    max_gyro_bias_radps: float = Field(0.2, gt=0.0)
    estimate_accel_bias: bool = True
    accel_bias_prior_mps2: float = Field(0.2, gt=0.0)
    vo_position_sigma_m: float = Field(0.003, gt=0.0)


@dataclass
class AlignmentResult:
    """What :func:`align_visual_inertial` found (world = the VO poses' world, body = IMU frame).

    Attributes:
        accepted: every check passed; when False, ``reason`` says which did not.
        reason: empty when accepted.
        observable: False when the window could not be judged (too few poses, too little rotation): not
            a sign of bad input, only of a window to wait out.
        t_ns: (N,) times of the poses used, ns.
        velocities_world_mps: (N, 3) body velocities at those times.
        gravity_world_mps2: gravity vector in the world (``|g| = 9.81`` after refinement).
        gyro_bias_radps, accel_bias_mps2: IMU biases (body frame).
        scale: free scale of the linear solution (~1 for metric stereo).
        gravity_norm_free_mps2: ``|g|`` of the free linear solution.
        rotation_rms_rad: rotation-consistency residual per interval after the gyro bias.
        time_offset_s: camera-IMU offset with the smallest rotation residual (IMU time = frame time + it).
        extrinsic_error_rad: angle of the hand-eye correction to the rig's body-camera rotation.
        position_rms_m: position residual of the refined solution per interval.
    """

    accepted: bool
    reason: str
    t_ns: np.ndarray
    velocities_world_mps: np.ndarray
    gravity_world_mps2: np.ndarray
    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    scale: float = float("nan")
    gravity_norm_free_mps2: float = float("nan")
    rotation_rms_rad: float = float("nan")
    time_offset_s: float = 0.0
    extrinsic_error_rad: float = 0.0
    position_rms_m: float = float("nan")
    observable: bool = True
    details: dict[str, float] = field(default_factory=dict)

    def bias(self) -> gtsam.imuBias.ConstantBias:
        return make_bias(self.gyro_bias_radps, self.accel_bias_mps2)


# ------------------------------------------------------------------------------------------- helpers
def select_poses(t_ns: np.ndarray, min_interval_s: float) -> np.ndarray:
    """Indices of the poses kept: the first, then each at least ``min_interval_s`` after the last kept."""
    keep = [0]
    for index in range(1, len(t_ns)):
        if (t_ns[index] - t_ns[keep[-1]]) * 1e-9 >= min_interval_s - 1e-6:
            keep.append(index)
    return np.array(keep, dtype=int)


def preintegrate_intervals(
    params: gtsam.PreintegrationCombinedParams,
    t_ns: np.ndarray,
    imu_t_ns: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    time_offset_s: float = 0.0,
    bias: gtsam.imuBias.ConstantBias | None = None,
) -> list[gtsam.PreintegratedCombinedMeasurements]:
    """One preintegration per interval ``t_ns[k] -> t_ns[k + 1]`` (IMU read at frame time + offset)."""
    shift_ns = int(round(time_offset_s * 1e9))
    pims = []
    for start, end in zip(t_ns[:-1], t_ns[1:], strict=True):
        integrator = preintegrate_arrays(
            params, imu_t_ns, gyro_radps, accel_mps2, int(start) + shift_ns, int(end) + shift_ns, bias
        )
        pims.append(integrator.pim)
    return pims


def _rotation_of(pim, R_i: np.ndarray, bias: gtsam.imuBias.ConstantBias) -> np.ndarray:
    """``R_i dR_ij(bias)`` (first-order bias correction by gtsam)."""
    state = gtsam.NavState(gtsam.Rot3(R_i), np.zeros(3), np.zeros(3))
    return pim.predict(state, bias).attitude().matrix()


def rotation_residuals(pims, R_world_body: np.ndarray, gyro_bias_radps: np.ndarray) -> np.ndarray:
    """(K, 3) ``Log((R_i dR_ij(b_g))^T R_j)`` per interval, radians."""
    bias = make_bias(gyro_bias_radps)
    residuals = []
    for k, pim in enumerate(pims):
        predicted = _rotation_of(pim, R_world_body[k], bias)
        residuals.append(gtsam.Rot3.Logmap(gtsam.Rot3(predicted.T @ R_world_body[k + 1])))
    return np.array(residuals).reshape(-1, 3)


def solve_gyro_bias(
    pims, R_world_body: np.ndarray, initial_radps: np.ndarray | None = None, iterations: int = 3
) -> tuple[np.ndarray, float]:
    """Gyro bias minimising the rotation residuals (Gauss-Newton); returns (bias rad/s, rms rad)."""
    bias = np.zeros(3) if initial_radps is None else np.asarray(initial_radps, float).copy()
    eps = 1e-4
    for _ in range(iterations):
        r0 = rotation_residuals(pims, R_world_body, bias).reshape(-1)
        J = np.empty((r0.size, 3))
        for axis in range(3):
            step = np.zeros(3)
            step[axis] = eps
            J[:, axis] = (rotation_residuals(pims, R_world_body, bias + step).reshape(-1) - r0) / eps
        delta = np.linalg.lstsq(J, -r0, rcond=None)[0]
        bias = bias + delta
        if np.linalg.norm(delta) < 1e-7:
            break
    residuals = rotation_residuals(pims, R_world_body, bias)
    return bias, float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))


def solve_extrinsic_rotation(
    pims, R_world_body: np.ndarray, gyro_bias_radps: np.ndarray, iterations: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Body rotation correction ``phi`` and gyro bias solved together (Gauss-Newton, numeric Jacobians).

    Model: VO's body rotations are the gyro's seen through a wrong body-camera rotation ``Exp(phi)``:
    ``R_i^T R_j = Exp(phi) dR_ij(b_g) Exp(-phi)``. With the bias solved alone, a wrong extrinsic partly
    hides in the bias (the conjugation error looks like a rate error while the axis of turning stays put);
    solved jointly, ``|phi|`` is the extrinsic error. Returns (phi rad (3,), gyro bias rad/s (3,)).
    """
    x = np.concatenate([np.zeros(3), np.asarray(gyro_bias_radps, float)])
    vo = [R_world_body[k].T @ R_world_body[k + 1] for k in range(len(pims))]

    def residuals(params: np.ndarray) -> np.ndarray:
        R_x = gtsam.Rot3.Expmap(params[:3]).matrix()
        bias = make_bias(params[3:])
        out = []
        for k, pim in enumerate(pims):
            predicted = R_x @ _rotation_of(pim, np.eye(3), bias) @ R_x.T
            out.append(gtsam.Rot3.Logmap(gtsam.Rot3(predicted.T @ vo[k])))
        return np.concatenate(out)

    eps = 1e-5
    for _ in range(iterations):
        r0 = residuals(x)
        J = np.empty((r0.size, 6))
        for axis in range(6):
            step = np.zeros(6)
            step[axis] = eps
            J[:, axis] = (residuals(x + step) - r0) / eps
        delta = np.linalg.lstsq(J, -r0, rcond=None)[0]
        x = x + delta
        if np.linalg.norm(delta) < 1e-8:
            break
    return x[:3], x[3:]


def _imu_deltas(pim, R_i: np.ndarray, bias: gtsam.imuBias.ConstantBias) -> tuple[np.ndarray, np.ndarray]:
    """``(R_i dp_ij, R_i dv_ij)`` in the world, bias-corrected; ``pim`` was built with zero gravity."""
    predicted = pim.predict(gtsam.NavState(gtsam.Rot3(R_i), np.zeros(3), np.zeros(3)), bias)
    return np.asarray(predicted.position()), np.asarray(predicted.velocity())


def _weights(pim, vo_position_sigma_m: float) -> tuple[float, float]:
    """1/sigma of the position and velocity equations of one interval (preintegration + VO)."""
    cov = np.asarray(pim.preintMeasCov())
    sigma_p = np.sqrt(np.trace(cov[3:6, 3:6]) / 3.0 + 2.0 * vo_position_sigma_m**2)
    sigma_v = np.sqrt(np.trace(cov[6:9, 6:9]) / 3.0 + 1e-8)
    return 1.0 / sigma_p, 1.0 / sigma_v


def _tangent_basis(direction: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane normal to ``direction``."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    b1 = np.cross(d, helper)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(d, b1)], axis=1)


def solve_gravity_velocity_scale(
    pims, T_world_body: np.ndarray, bias: gtsam.imuBias.ConstantBias, vo_position_sigma_m: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Free linear solution: (velocities (N, 3), gravity (3,), scale)."""
    n = len(pims) + 1
    rows, rhs = [], []
    for k, pim in enumerate(pims):
        dt = float(pim.deltaTij())
        dp, dv = _imu_deltas(pim, T_world_body[k][:3, :3], bias)
        wp, wv = _weights(pim, vo_position_sigma_m)
        dpos = T_world_body[k + 1][:3, 3] - T_world_body[k][:3, 3]
        A = np.zeros((3, 3 * n + 4))
        A[:, 3 * k : 3 * k + 3] = -dt * np.eye(3)
        A[:, 3 * n : 3 * n + 3] = -0.5 * dt**2 * np.eye(3)
        A[:, 3 * n + 3] = dpos
        rows.append(wp * A)
        rhs.append(wp * dp)
        A = np.zeros((3, 3 * n + 4))
        A[:, 3 * k : 3 * k + 3] = -np.eye(3)
        A[:, 3 * k + 3 : 3 * k + 6] = np.eye(3)
        A[:, 3 * n : 3 * n + 3] = -dt * np.eye(3)
        rows.append(wv * A)
        rhs.append(wv * dv)
    x = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    return x[: 3 * n].reshape(n, 3), x[3 * n : 3 * n + 3], float(x[3 * n + 3])


def refine_gravity(
    pims,
    T_world_body: np.ndarray,
    gyro_bias_radps: np.ndarray,
    gravity_world_mps2: np.ndarray,
    config: AlignmentConfig,
    iterations: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Scale 1, ``|g| = 9.81``: (velocities, gravity, accel bias, position rms m)."""
    n = len(pims) + 1
    n_ba = 3 if config.estimate_accel_bias else 0
    direction = gravity_world_mps2 / np.linalg.norm(gravity_world_mps2)
    accel_bias = np.zeros(3)
    base = make_bias(gyro_bias_radps)
    # The deltas are linear in the accelerometer bias (gtsam's first-order correction): one column each.
    deltas = [_imu_deltas(pim, T_world_body[k][:3, :3], base) for k, pim in enumerate(pims)]
    d_ba = []
    for k, pim in enumerate(pims):
        columns_p, columns_v = [], []
        for axis in range(3):
            unit = np.zeros(3)
            unit[axis] = 1.0
            dp, dv = _imu_deltas(pim, T_world_body[k][:3, :3], make_bias(gyro_bias_radps, unit))
            columns_p.append(dp - deltas[k][0])
            columns_v.append(dv - deltas[k][1])
        d_ba.append((np.stack(columns_p, axis=1), np.stack(columns_v, axis=1)))
    position_rms = float("nan")
    for _ in range(iterations):
        g0 = GRAVITY_MPS2 * direction
        basis = _tangent_basis(direction)
        size = 3 * n + 2 + n_ba
        rows, rhs = [], []
        position_rows = []
        for k, pim in enumerate(pims):
            dt = float(pim.deltaTij())
            dp, dv = deltas[k]
            wp, wv = _weights(pim, config.vo_position_sigma_m)
            dpos = T_world_body[k + 1][:3, 3] - T_world_body[k][:3, 3]
            A = np.zeros((3, size))
            A[:, 3 * k : 3 * k + 3] = dt * np.eye(3)
            A[:, 3 * n : 3 * n + 2] = 0.5 * dt**2 * basis
            if n_ba:
                A[:, 3 * n + 2 :] = d_ba[k][0]
            b = dpos - dp - 0.5 * dt**2 * g0
            rows.append(wp * A)
            rhs.append(wp * b)
            position_rows.append((A, b))
            A = np.zeros((3, size))
            A[:, 3 * k : 3 * k + 3] = -np.eye(3)
            A[:, 3 * k + 3 : 3 * k + 6] = np.eye(3)
            A[:, 3 * n : 3 * n + 2] = -dt * basis
            if n_ba:
                A[:, 3 * n + 2 :] = -d_ba[k][1]
            rows.append(wv * A)
            rhs.append(wv * (dv + dt * g0))
        if n_ba:
            A = np.zeros((3, size))
            A[:, 3 * n + 2 :] = np.eye(3) / config.accel_bias_prior_mps2
            rows.append(A)
            rhs.append(np.zeros(3))
        x = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
        gravity = g0 + basis @ x[3 * n : 3 * n + 2]
        direction = gravity / np.linalg.norm(gravity)
        accel_bias = x[3 * n + 2 :] if n_ba else np.zeros(3)
        velocities = x[: 3 * n].reshape(n, 3)
        errors = [np.linalg.norm(A @ x - b) for A, b in position_rows]
        position_rms = float(np.sqrt(np.mean(np.square(errors))))
    return velocities, GRAVITY_MPS2 * direction, accel_bias, position_rms


def estimate_gyro_bias(
    t_ns: np.ndarray,
    T_world_body: np.ndarray,
    imu_t_ns: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    noise: ImuNoise,
    min_interval_s: float = 0.09,
) -> np.ndarray | None:
    """The gyro bias alone from VO rotations (step 1 without the offset search); None without 3 intervals.

    Cheap enough to run while a moving start waits for the full alignment, so that the gyro the front end
    is seeded with is not off by the bias meanwhile.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    covered = (t_ns >= imu_t_ns[0]) & (t_ns <= imu_t_ns[-1]) if len(imu_t_ns) else np.zeros(len(t_ns), bool)
    t_ns, T_world_body = t_ns[covered], np.asarray(T_world_body)[covered]
    if len(t_ns) < 2:
        return None
    keep = select_poses(t_ns, min_interval_s)
    if len(keep) < 4:
        return None
    params = make_combined_params(noise, gravity_world_mps2=np.zeros(3))
    pims = preintegrate_intervals(params, t_ns[keep], imu_t_ns, gyro_radps, accel_mps2)
    return solve_gyro_bias(pims, T_world_body[keep][:, :3, :3], iterations=2)[0]


# --------------------------------------------------------------------------------------------- entry
def align_visual_inertial(
    t_ns: np.ndarray,
    T_world_body: np.ndarray,
    imu_t_ns: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    noise: ImuNoise,
    config: AlignmentConfig | None = None,
) -> AlignmentResult:
    """Aligns VO body poses with the IMU (see the module docstring).

    Args:
        t_ns: (N,) pose times, ns, ascending.
        T_world_body: (N, 4, 4) body (IMU frame) poses from VO, metric, any world.
        imu_t_ns, gyro_radps, accel_mps2: IMU samples (body frame) covering the poses.
        noise: IMU noise densities (weights of the least squares).
        config: settings and checks; defaults when None.

    Returns:
        The alignment; ``accepted`` False (with ``reason``) when a check fails or the input is too short.
    """
    cfg = config or AlignmentConfig()
    t_ns = np.asarray(t_ns, dtype=np.int64)
    T_world_body = np.asarray(T_world_body, dtype=float)
    # Poses the IMU covers with room for the time-offset search on both sides (online, the IMU ends at the
    # latest frame: the last pose waits for the next call).
    margin_ns = int((cfg.max_time_offset_s + 0.006) * 1e9)
    covered = np.zeros(len(t_ns), bool)
    if imu_t_ns.size:
        covered = (t_ns >= imu_t_ns[0] + margin_ns) & (t_ns <= imu_t_ns[-1] - margin_ns)
    t_ns, T_world_body = t_ns[covered], T_world_body[covered]
    keep = select_poses(t_ns, cfg.min_interval_s) if len(t_ns) else np.zeros(0, int)
    t_ns, T_world_body = t_ns[keep], T_world_body[keep]
    empty = AlignmentResult(
        False, "", t_ns, np.zeros((len(t_ns), 3)), np.zeros(3), np.zeros(3), np.zeros(3), observable=False
    )
    if len(t_ns) < 4:
        empty.reason = (
            f"{len(t_ns)} poses covered by the IMU (at least 4, {cfg.min_interval_s} s apart, are needed)"
        )
        return empty
    gaps_s = np.diff(t_ns) * 1e-9
    if gaps_s.max() > cfg.max_interval_s:
        empty.reason = f"a {gaps_s.max():.2f} s gap between frames in the window (frames dropped)"
        return empty
    R = T_world_body[:, :3, :3]
    total_rotation = sum(
        np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R[k].T @ R[k + 1]))) for k in range(len(R) - 1)
    )
    if total_rotation < cfg.min_rotation_rad:
        empty.reason = f"too little rotation ({total_rotation:.3f} rad) to observe the gyro bias"
        return empty

    params = make_combined_params(noise, gravity_world_mps2=np.zeros(3))
    # 1. Time offset and gyro bias from the rotations alone.
    offsets = np.arange(-cfg.max_time_offset_s, cfg.max_time_offset_s + 1e-12, cfg.time_offset_step_s)
    if offsets.size == 0 or not np.any(np.isclose(offsets, 0.0)):
        offsets = np.append(offsets, 0.0)
    best = (np.inf, 0.0, np.zeros(3))
    rms_at_zero = np.inf
    for offset in offsets:
        pims = preintegrate_intervals(params, t_ns, imu_t_ns, gyro_radps, accel_mps2, float(offset))
        gyro_bias, rms = solve_gyro_bias(pims, R, best[2], iterations=2)
        if abs(offset) < 1e-12:
            rms_at_zero = rms
        if rms < best[0]:
            best = (rms, float(offset), gyro_bias)
    time_offset_s = best[1]
    pims = preintegrate_intervals(params, t_ns, imu_t_ns, gyro_radps, accel_mps2, 0.0)
    gyro_bias, rotation_rms = solve_gyro_bias(pims, R, best[2])
    extrinsic_error = float(np.linalg.norm(solve_extrinsic_rotation(pims, R, gyro_bias)[0]))
    # 3. Free linear solution (checks), 4. refinement.
    velocities, gravity, scale = solve_gravity_velocity_scale(
        pims, T_world_body, make_bias(gyro_bias), cfg.vo_position_sigma_m
    )
    gravity_norm = float(np.linalg.norm(gravity))
    if gravity_norm > 1e-6:
        velocities, gravity, accel_bias, position_rms = refine_gravity(
            pims, T_world_body, gyro_bias, gravity, cfg
        )
    else:
        accel_bias, position_rms = np.zeros(3), float("nan")
    result = AlignmentResult(
        accepted=True, reason="", t_ns=t_ns, velocities_world_mps=velocities, gravity_world_mps2=gravity,
        gyro_bias_radps=gyro_bias, accel_bias_mps2=accel_bias, scale=scale,
        gravity_norm_free_mps2=gravity_norm,
        rotation_rms_rad=rotation_rms, time_offset_s=time_offset_s, extrinsic_error_rad=extrinsic_error,
        position_rms_m=position_rms, details={"rotation_rms_at_zero_offset_rad": rms_at_zero},
    )  # fmt: skip
    result.reason = _first_failed_check(result, cfg)
    result.accepted = not result.reason
    return result


def _first_failed_check(result: AlignmentResult, cfg: AlignmentConfig) -> str:
    """Why the alignment is refused, or "" when every check passes."""
    if abs(result.time_offset_s) > cfg.time_offset_tolerance_s:
        return (
            f"the camera-IMU time offset looks like {1e3 * result.time_offset_s:+.1f} ms "
            f"(tolerance {1e3 * cfg.time_offset_tolerance_s:.1f} ms)"
        )
    if result.extrinsic_error_rad > cfg.max_extrinsic_error_rad:
        return (
            "the camera-IMU rotation disagrees with the rig's by "
            f"{np.degrees(result.extrinsic_error_rad):.1f} deg "
            f"(tolerance {np.degrees(cfg.max_extrinsic_error_rad):.1f} deg)"
        )
    if result.rotation_rms_rad > cfg.max_rotation_rms_rad:
        return (
            f"gyro and VO rotations disagree by {np.degrees(result.rotation_rms_rad):.2f} deg rms "
            "per interval "
            f"(tolerance {np.degrees(cfg.max_rotation_rms_rad):.2f} deg)"
        )
    if np.linalg.norm(result.gyro_bias_radps) > cfg.max_gyro_bias_radps:
        return f"gyro bias {np.linalg.norm(result.gyro_bias_radps):.3f} rad/s is implausible"
    if not abs(result.scale - 1.0) <= cfg.scale_tolerance:
        return f"VO scale {result.scale:.3f} is not metric (tolerance {cfg.scale_tolerance})"
    if not abs(result.gravity_norm_free_mps2 - GRAVITY_MPS2) <= cfg.gravity_tolerance_mps2:
        return f"|g| = {result.gravity_norm_free_mps2:.2f} m/s^2 in the free solution"
    return ""

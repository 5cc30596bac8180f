"""Sliding-window visual-inertial smoother: gtsam ``IncrementalFixedLagSmoother`` over IMU and VO factors.

Graph (symbols from ``gtsam.symbol_shorthand``): per node ``k`` a pose ``X(k)`` (body FLU in the odometry
world, z up), a world velocity ``V(k)`` and an IMU bias ``B(k)``. Between consecutive nodes a
``CombinedImuFactor`` (gtsam preintegration, :mod:`mapping.imu_preintegration`, which also carries the bias
random walk); from the node of the VO keyframe to the new node a robust (Huber) ``BetweenFactorPose3`` of
the cam0 motion moved to the body: ``T_body = T_body_cam0 T_cam0 T_cam0_body`` with covariance
``Ad(T_body_cam0) C Ad(T_body_cam0)^T``. Variables older than ``lag_s`` are marginalised by the smoother.

Nodes are made at every VO keyframe (the front end's later results are relative to it) and at least every
``max_node_interval_s`` (IMU-only nodes while VO is lost keep preintegration intervals short).

Initialisation from a static start: the mean specific force of the last ``static_window_s`` of IMU gives
roll and pitch (gravity along world -z) and the gravity-aligned part of the accelerometer bias; the mean rate
gives the gyro bias; yaw is ``initial_yaw_rad`` (the odometry world's heading is otherwise unobservable).

From a moving start (``align_moving_start``) the output is VO alone (:mod:`mapping.vision_start`, status
degraded) until the visual-inertial alignment (:mod:`mapping.vi_alignment`) of the first
``alignment.window_s`` is accepted: gyro bias, gravity, velocity and accelerometer bias from VO and the IMU.
The graph then starts at that window's first keyframe from the aligned state and the window is replayed
through it, so the estimate does not jump. The world stays the one the VO output was given in (axes from
the first gravity guess, which a swinging start gets wrong by a few degrees): the aligned gravity vector is
set in the preintegration params, so ``-z`` of that world is then only close to down. A refused alignment
(wrong extrinsic, time offset, non-metric VO) keeps the estimate vision-only, with the reason in
:attr:`VisualInertialSmoother.vision_only_reason` and the log. Without ``align_moving_start`` a moving start
is accepted at once with looser velocity and bias priors and plain Gaussian VO factors for
``moving_start_plain_vo_s`` (the Huber kernel needs a trustworthy IMU prediction to tell VO outliers by).

Between nodes the output is the IMU prediction from the latest node (pose replaced by the node's pose times
the VO motion when VO is good). Status: ``ok`` with good VO; ``degraded`` while VO is missing or poor (IMU
propagation, growing covariance) or IMU input was rejected since the last node; ``lost`` after
``max_imu_only_s`` without usable VO.
"""

from __future__ import annotations

import logging
import time
from collections import deque

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from mapping.calibration import StereoRig
from mapping.frames import invert_transform
from mapping.imu_preintegration import (
    GRAVITY_MPS2,
    ImuNoise,
    ImuPreintegrator,
    make_bias,
    make_combined_params,
)
from mapping.messages import ImuSample, NavState, NavStatus
from mapping.smoother_config import SmootherConfig, SmootherCounters
from mapping.vi_alignment import AlignmentResult
from mapping.vision_start import VisionOnlyStart

logger = logging.getLogger(__name__)

__all__ = ["SmootherConfig", "SmootherCounters", "VisualInertialSmoother", "body_motion_from_cam0"]


def _status_name(status) -> str:
    return getattr(status, "name", str(status)).upper()


def body_motion_from_cam0(
    T_body_cam0: np.ndarray, T_prev_curr_cam0: np.ndarray, covariance_cam0: np.ndarray
) -> tuple[gtsam.Pose3, np.ndarray]:
    """Moves a cam0 motion and its [rotation, translation] covariance to the body frame."""
    T_body = T_body_cam0 @ T_prev_curr_cam0 @ invert_transform(T_body_cam0)
    adjoint = gtsam.Pose3(T_body_cam0).AdjointMap()
    return gtsam.Pose3(T_body), adjoint @ covariance_cam0 @ adjoint.T


class VisualInertialSmoother:
    """The VI back end. Feed :meth:`add_imu` with every IMU sample and :meth:`add_vo` with every VO result.

    Args:
        rig: stereo rig (for ``cam0.T_body_cam``).
        imu_noise: IMU noise densities.
        config: settings; defaults when None.
        initial_yaw_rad: heading of the body at the start in the odometry world (0: the odometry world's
            x axis is the body's initial forward direction, levelled).
    """

    def __init__(
        self,
        rig: StereoRig,
        imu_noise: ImuNoise,
        config: SmootherConfig | None = None,
        initial_yaw_rad: float = 0.0,
    ) -> None:
        self.rig = rig
        self.config = config or SmootherConfig()
        self.initial_yaw_rad = initial_yaw_rad
        self.params = make_combined_params(imu_noise, noise_inflation=self.config.imu_noise_inflation)
        self.preintegrator = ImuPreintegrator(self.params)
        self.counters = SmootherCounters()
        self.smoother = self._make_smoother()
        self._static: deque[ImuSample] = deque()
        self._node = -1
        self._node_t_ns = 0
        self._node_of_keyframe: dict[int, int] = {}
        self._estimate: gtsam.Values | None = None
        self._state: gtsam.NavState | None = None
        self._bias = make_bias()
        self._cov9 = np.zeros((9, 9))  # gtsam order [rotation, position (body), velocity (world)]
        self._last_good_vo_ns: int | None = None
        self._rejected_at_node = 0
        self._last_vo_ok = False
        self._plain_vo_until_ns = 0
        self.last_update_s = 0.0
        self._imu_noise = imu_noise
        self._pending_imu: deque[ImuSample] = deque()  # samples before the graph starts (alignment, replay)
        self._vision_start: VisionOnlyStart | None = None
        self.alignment: AlignmentResult | None = None  # the latest alignment tried
        self.vision_only_reason = ""  # why the estimate is VO alone, when it is

    def _make_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True
        if self.config.qr_factorization:
            params.setFactorization("QR")
        return gtsam.IncrementalFixedLagSmoother(self.config.lag_s, params)

    @property
    def initialised(self) -> bool:
        return self._node >= 0

    # --------------------------------------------------------------------------------------------- IMU
    def add_imu(self, sample: ImuSample) -> bool:
        """Takes one IMU sample (rejected and counted by the preintegrator when bad)."""
        accepted = self.preintegrator.add(sample)
        if accepted and not self.initialised:
            self._static.append(sample)
            while self._static and (sample.t_ns - self._static[0].t_ns) * 1e-9 > self.config.static_window_s:
                self._static.popleft()
            self._pending_imu.append(sample)
            keep_s = self.config.alignment.window_s + self.config.alignment_retry_s + 1.0
            while (sample.t_ns - self._pending_imu[0].t_ns) * 1e-9 > keep_s:
                self._pending_imu.popleft()
        return accepted

    # -------------------------------------------------------------------------------------- initialise
    def _start_is_moving(self) -> bool:
        """The IMU window before the first frame is not a rest (turning, or the accelerometer varies)."""
        gyro = np.array([s.angular_velocity_body_radps for s in self._static])
        accel = np.array([s.specific_force_body_mps2 for s in self._static])
        return bool(
            np.linalg.norm(gyro.mean(axis=0)) > self.config.static_max_gyro_radps
            or np.max(accel.std(axis=0)) > self.config.static_max_accel_std_mps2
        )

    def _static_guess(self) -> tuple[gtsam.Pose3, np.ndarray, gtsam.imuBias.ConstantBias]:
        """(pose, velocity, bias) of a body at rest, from the mean of the static window."""
        gyro = np.array([s.angular_velocity_body_radps for s in self._static])
        accel = np.array([s.specific_force_body_mps2 for s in self._static])
        f = accel.mean(axis=0)
        up = f / np.linalg.norm(f)
        pitch = float(np.arctan2(-up[0], np.hypot(up[1], up[2])))
        roll = float(np.arctan2(up[1], up[2]))
        pose = gtsam.Pose3(gtsam.Rot3.Ypr(self.initial_yaw_rad, pitch, roll), np.zeros(3))
        # Only the part of the accelerometer bias along gravity is observable at rest.
        bias = make_bias(gyro.mean(axis=0), up * (np.linalg.norm(f) - GRAVITY_MPS2))
        return pose, np.zeros(3), bias

    def initialise(self, t_ns: int, state: NavState | None = None) -> None:
        """Starts the graph at ``t_ns``: from ``state`` when given, else from the static IMU window."""
        cfg = self.config
        moving = False
        if state is not None:
            pose = gtsam.Pose3(state.T_world_body)
            velocity = state.velocity_world_mps
            bias = make_bias(state.gyro_bias_radps, state.accel_bias_mps2)
        else:
            if not self._static:
                raise RuntimeError("no IMU sample before the first frame: cannot initialise")
            moving = self._start_is_moving()
            pose, velocity, bias = self._static_guess()
            if moving:
                self.counters.moving_starts += 1
                self._plain_vo_until_ns = t_ns + int(cfg.moving_start_plain_vo_s * 1e9)
                logger.warning("start is not static: initialising with loose velocity and bias priors")
        self._start_graph(t_ns, pose, velocity, bias, moving)

    def _start_graph(self, t_ns: int, pose: gtsam.Pose3, velocity, bias, moving: bool = False, sigmas=None):
        """The first node's priors and update; ``sigmas`` = (velocity, gyro bias, accel bias) overrides."""
        cfg = self.config
        velocity_sigma = cfg.prior_velocity_sigma_mps * (10.0 if moving else 1.0)
        pose_sigmas = np.array([cfg.prior_tilt_sigma_rad] * 2 + [cfg.prior_yaw_sigma_rad])
        pose_sigmas = np.concatenate([pose_sigmas, np.full(3, cfg.prior_position_sigma_m)])
        gyro_sigma, accel_sigma = cfg.prior_gyro_bias_sigma_radps, cfg.prior_accel_bias_sigma_mps2
        if sigmas is not None:
            velocity_sigma, gyro_sigma, accel_sigma = sigmas
        bias_sigmas = np.concatenate([np.full(3, accel_sigma), np.full(3, gyro_sigma)])
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas)))
        graph.add(
            gtsam.PriorFactorVector(V(0), velocity, gtsam.noiseModel.Isotropic.Sigma(3, velocity_sigma))
        )
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)))
        values = gtsam.Values()
        values.insert(X(0), pose)
        values.insert(V(0), np.asarray(velocity, dtype=float))
        values.insert(B(0), bias)
        self._node = 0
        self._node_t_ns = t_ns
        self._update(graph, values, t_ns)
        self._last_good_vo_ns = t_ns
        self._static.clear()
        self._pending_imu.clear()

    # ------------------------------------------------------------------------------ aligned start
    def _vision_only(self, result) -> NavState:
        """VO alone (a moving start): the state from VO; the graph starts once an alignment is accepted."""
        start = self._vision_start
        state = start.add(result)
        self.counters.vision_only_frames += 1
        if result.is_keyframe:
            start.update_gyro_bias(self._pending_imu)
        alignment = start.try_align(int(result.t_ns), self._pending_imu)
        if alignment is None:
            return state
        self.alignment = alignment
        self.vision_only_reason = start.reason
        if not alignment.accepted:
            self.counters.alignment_refusals = start.refusals
            return state
        self._start_aligned(alignment)
        self.counters.vision_only_frames -= 1
        return self.nav_state(int(result.t_ns))

    def _start_aligned(self, alignment: AlignmentResult) -> None:
        """Starts the graph at the window's first keyframe from the alignment, then replays the window."""
        cfg = self.config
        start = self._vision_start
        poses = dict(start.poses)
        aligned = set(alignment.t_ns.tolist())
        # A keyframe whose velocity the alignment solved for (so no interpolation of a swinging velocity).
        starts = [
            k for k, r in enumerate(start.results) if r.is_keyframe and r.t_ns in aligned and r.t_ns in poses
        ]
        if not starts:
            return
        # The first such keyframe: the window's VO and IMU are replayed through the graph (starting at the
        # last one instead, on the VO pose the graph takes over from, gave 3.4 mm against 3.2 on MH_01).
        results = start.results[starts[0] :]
        t0 = int(results[0].t_ns)
        velocity = alignment.velocities_world_mps[int(np.flatnonzero(alignment.t_ns == t0)[0])]
        self.counters.alignments += 1
        self.vision_only_reason = ""
        logger.info(
            "visual-inertial alignment over %.2f s: gravity %s m/s^2 (%.2f deg from the first guess), "
            "gyro bias %s rad/s, accel bias %s m/s^2, VO scale %.3f, time offset %+.1f ms, "
            "extrinsic check %.2f deg",
            (alignment.t_ns[-1] - alignment.t_ns[0]) * 1e-9, np.round(alignment.gravity_world_mps2, 3),
            np.degrees(np.arccos(np.clip(-alignment.gravity_world_mps2[2] / GRAVITY_MPS2, -1.0, 1.0))),
            np.round(alignment.gyro_bias_radps, 4), np.round(alignment.accel_bias_mps2, 3), alignment.scale,
            1e3 * alignment.time_offset_s, np.degrees(alignment.extrinsic_error_rad),
        )  # fmt: skip
        # The world stays the one the vision-only output was given in; gravity is the aligned vector in it.
        self.params = make_combined_params(
            self._imu_noise, noise_inflation=cfg.imu_noise_inflation,
            gravity_world_mps2=alignment.gravity_world_mps2,
        )  # fmt: skip
        counters = self.preintegrator.counters
        samples = list(self._pending_imu)
        self.preintegrator = ImuPreintegrator(self.params)
        for sample in samples:
            if sample.t_ns <= t0:
                self.preintegrator.add(sample)
        later = [s for s in samples if s.t_ns > t0]
        self._vision_start = None
        self._start_graph(
            t0, gtsam.Pose3(poses[t0]), velocity, alignment.bias(),
            sigmas=(cfg.aligned_velocity_sigma_mps, cfg.aligned_gyro_bias_sigma_radps,
                    cfg.aligned_accel_bias_sigma_mps2),
        )  # fmt: skip
        self._node_of_keyframe[t0] = 0
        self._last_vo_ok = True
        # Replay the window through the graph in time order (its outputs were given already, by VO).
        index = 0
        for result in results[1:]:
            while index < len(later) and later[index].t_ns <= result.t_ns:
                self.preintegrator.add(later[index])
                index += 1
            self.add_vo(result)
        for sample in later[index:]:
            self.preintegrator.add(sample)
        self.preintegrator.counters = counters

    # ----------------------------------------------------------------------------------------- smoother
    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, t_ns: int) -> None:
        k = self._node
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in (X(k), V(k), B(k)):
            stamps.insert((key, t_ns * 1e-9))
        self.smoother.update(graph, values, stamps)
        self._estimate = self.smoother.calculateEstimate()
        pose = self._estimate.atPose3(X(k))
        self._state = gtsam.NavState(pose, self._estimate.atVector(V(k)))
        self._bias = self._estimate.atConstantBias(B(k))
        if self.config.compute_covariance:
            cov = np.zeros((9, 9))
            cov[:6, :6] = self.smoother.marginalCovariance(X(k))
            cov[6:, 6:] = self.smoother.marginalCovariance(V(k))
            self._cov9 = cov
        self.preintegrator.reset(self._bias, t_ns=t_ns)
        self._rejected_at_node = self.preintegrator.counters.rejected + self.preintegrator.counters.gaps

    def _vo_factor(self, result, node_index: int) -> gtsam.BetweenFactorPose3 | None:
        """The VO constraint of ``result`` to node ``node_index``, or None when it is unusable."""
        cfg = self.config
        if _status_name(result.status) == "LOST" or result.keyframe_t_ns == result.t_ns:
            return None
        source = self._node_of_keyframe.get(result.keyframe_t_ns)
        if source is None or source == node_index or not self._estimate.exists(X(source)):
            return None
        T = np.asarray(result.T_prev_curr_cam0, dtype=float)
        covariance = np.asarray(result.covariance_6x6, dtype=float)
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(covariance))):
            return None
        motion, cov_body = body_motion_from_cam0(self.rig.cam0.T_body_cam, T, covariance)
        floors = np.array([cfg.vo_min_rotation_sigma_rad] * 3 + [cfg.vo_min_translation_sigma_m] * 3) ** 2
        cov_body = 0.5 * (cov_body + cov_body.T) + np.diag(floors)
        try:
            np.linalg.cholesky(cov_body)
        except np.linalg.LinAlgError:
            cov_body = np.diag(np.maximum(np.diag(cov_body), floors))
        noise = gtsam.noiseModel.Gaussian.Covariance(cov_body)
        if result.t_ns >= self._plain_vo_until_ns:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.vo_huber_k)
            noise = gtsam.noiseModel.Robust.Create(huber, noise)
        return gtsam.BetweenFactorPose3(X(source), X(node_index), motion, noise)

    # --------------------------------------------------------------------------------------------- VO
    def add_vo(self, result) -> NavState | None:
        """Consumes one front-end result (a ``mapping.odometry.VoResult``); returns the state at its time.

        Returns None before the first IMU sample (nothing can be initialised yet).
        """
        t_ns = int(result.t_ns)
        if not self.initialised:
            if self._vision_start is not None:
                return self._vision_only(result)
            if not self._static:
                return None
            if self.config.align_moving_start and self._start_is_moving():
                self.counters.moving_starts += 1
                self.vision_only_reason = "moving start: VO alone until the visual-inertial alignment"
                logger.warning("start is not static: %s", self.vision_only_reason)
                pose, _, _ = self._static_guess()
                self._vision_start = VisionOnlyStart(
                    pose.matrix(), self.rig.cam0.T_body_cam, self._imu_noise, self.config.alignment,
                    self.config.alignment_retry_s, self.config.alignment_max_attempts,
                )  # fmt: skip
                return self._vision_only(result)
            self.initialise(t_ns)
            if result.is_keyframe:
                self._node_of_keyframe[t_ns] = 0
            self._last_vo_ok = _status_name(result.status) != "LOST"
            return self.nav_state(t_ns)
        if t_ns <= self._node_t_ns:
            self.counters.vo_out_of_order += 1
            return self.nav_state(max(t_ns, self._node_t_ns))
        vo_usable = (
            _status_name(result.status) != "LOST"
            and result.keyframe_t_ns in self._node_of_keyframe
            and result.keyframe_t_ns != t_ns
        )
        self._last_vo_ok = vo_usable and _status_name(result.status) == "OK"
        if vo_usable:
            self._last_good_vo_ns = t_ns
        else:
            self.counters.vo_unusable += 1
        new_node = result.is_keyframe or (t_ns - self._node_t_ns) * 1e-9 >= self.config.max_node_interval_s
        if not new_node:
            return self.nav_state(t_ns, result if vo_usable else None)
        self._add_node(t_ns, result)
        if result.is_keyframe:
            self._node_of_keyframe[t_ns] = self._node
            for old in [t for t, k in self._node_of_keyframe.items() if not self._estimate.exists(X(k))]:
                del self._node_of_keyframe[old]
        return self.nav_state(t_ns)

    def _add_node(self, t_ns: int, result) -> None:
        tic = time.perf_counter()
        self.preintegrator.integrate_until(t_ns)
        previous, k = self._node, self._node + 1
        predicted = self.preintegrator.predict(self._state, self._bias)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(
            gtsam.CombinedImuFactor(
                X(previous), V(previous), X(k), V(k), B(previous), B(k), self.preintegrator.pim
            )
        )
        values = gtsam.Values()
        values.insert(X(k), predicted.pose())
        values.insert(V(k), predicted.velocity())
        values.insert(B(k), self._bias)
        factor = self._vo_factor(result, k)
        if factor is not None:
            graph.add(factor)
            self.counters.vo_factors += 1
        self._node = k
        self._node_t_ns = t_ns
        self.counters.nodes += 1
        try:
            self._update(graph, values, t_ns)
        except (RuntimeError, IndexError) as error:  # gtsam: indeterminant system / broken Bayes tree
            self.counters.optimiser_failures += 1
            logger.warning("smoother update failed at t_ns=%d (%s); restarting the window", t_ns, error)
            self._restart(k, t_ns, predicted)
        self.last_update_s = time.perf_counter() - tic

    def _restart(self, k: int, t_ns: int, predicted: gtsam.NavState) -> None:
        """Starts a fresh window at node ``k`` from the IMU prediction, priors from the last covariance."""
        self.smoother = self._make_smoother()
        cov = self._cov9 + self.preintegrator.covariance_15x15()[:9, :9] + np.eye(9) * 1e-6
        bias_sigmas = np.concatenate(
            [
                np.full(3, self.config.prior_accel_bias_sigma_mps2),
                np.full(3, self.config.prior_gyro_bias_sigma_radps),
            ]
        )
        graph = gtsam.NonlinearFactorGraph()
        graph.add(
            gtsam.PriorFactorPose3(X(k), predicted.pose(), gtsam.noiseModel.Gaussian.Covariance(cov[:6, :6]))
        )
        graph.add(
            gtsam.PriorFactorVector(
                V(k), predicted.velocity(), gtsam.noiseModel.Gaussian.Covariance(cov[6:, 6:])
            )
        )
        graph.add(
            gtsam.PriorFactorConstantBias(B(k), self._bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas))
        )
        values = gtsam.Values()
        values.insert(X(k), predicted.pose())
        values.insert(V(k), predicted.velocity())
        values.insert(B(k), self._bias)
        self._node_of_keyframe.clear()
        self._update(graph, values, t_ns)

    # ------------------------------------------------------------------------------------------ output
    def status(self, t_ns: int) -> NavStatus:
        if not self.initialised:
            return NavStatus.INITIALISING
        if (
            self._last_good_vo_ns is None
            or (t_ns - self._last_good_vo_ns) * 1e-9 > self.config.max_imu_only_s
        ):
            return NavStatus.LOST
        counters = self.preintegrator.counters
        if not self._last_vo_ok or counters.rejected + counters.gaps > self._rejected_at_node:
            return NavStatus.DEGRADED
        return NavStatus.OK

    def nav_state(self, t_ns: int, vo_result=None) -> NavState | None:
        """The estimate at ``t_ns`` (>= the latest node): IMU prediction, refined by ``vo_result``'s pose."""
        if not self.initialised:
            return None
        self.preintegrator.integrate_until(t_ns)
        if t_ns > self._node_t_ns and self.preintegrator.interval_s > 0.0:
            predicted = self.preintegrator.predict(self._state, self._bias)
        else:
            predicted = self._state
        pose = predicted.pose()
        cov = self._cov9.copy()
        if t_ns > self._node_t_ns:
            imu_cov = self.preintegrator.covariance_15x15()[:9, :9]
            cov += imu_cov
            if vo_result is not None:
                source = self._node_of_keyframe[vo_result.keyframe_t_ns]
                motion, _ = body_motion_from_cam0(
                    self.rig.cam0.T_body_cam,
                    np.asarray(vo_result.T_prev_curr_cam0, dtype=float),
                    np.zeros((6, 6)),
                )
                if self._estimate.exists(X(source)):
                    pose = self._estimate.atPose3(X(source)).compose(motion)
        R = pose.rotation().matrix()
        # gtsam order [rot, pos(body), vel(world)] -> NavState order [pos(world), rot(body), vel(world)]
        J = np.zeros((9, 9))
        J[0:3, 3:6] = R
        J[3:6, 0:3] = np.eye(3)
        J[6:9, 6:9] = np.eye(3)
        return NavState(
            t_ns=int(t_ns),
            T_world_body=pose.matrix(),
            velocity_world_mps=np.asarray(predicted.velocity()),
            angular_velocity_body_radps=self._last_rate(),
            covariance=J @ cov @ J.T,
            gyro_bias_radps=np.asarray(self._bias.gyroscope()),
            accel_bias_mps2=np.asarray(self._bias.accelerometer()),
            status=self.status(t_ns),
        )

    def _last_rate(self) -> np.ndarray:
        last = self.preintegrator.last_sample
        if last is None:
            return np.zeros(3)
        return last.angular_velocity_body_radps - np.asarray(self._bias.gyroscope())

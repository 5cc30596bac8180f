"""Settings and counters of :class:`mapping.smoother.VisualInertialSmoother`."""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from mapping.vi_alignment import AlignmentConfig


class SmootherConfig(BaseModel):
    """Settings of :class:`VisualInertialSmoother` (seconds, metres, radians).

    Attributes:
        lag_s: fixed-lag window length.
        max_node_interval_s: longest time between two nodes.
        static_window_s: IMU span averaged for the static initialisation.
        static_max_gyro_radps, static_max_accel_std_mps2: beyond these the start is not static.
        imu_noise_inflation: factor on the IMU noise densities and random walks of the rig file. Those are
            a resting sensor's (EuRoC's ADIS16448 datasheet figures); on a moving airframe the IMU factors
            also carry what the model leaves out (sample timing, scale and axis misalignment, vibration).
            VIO systems run EuRoC with larger figures (OKVIS ~4-7x, VINS-Mono ~20-40x the datasheet's).
            On the real MH_01 clip: 1x 4.4 mm ATE, 2x 3.8, 4x 3.3, 6x 3.05, 8x 3.04 (VO alone 4.1): taken
            at the start of the plateau. Over-trusted, the IMU's prediction makes the VO Huber kernel
            discard good VO.
        prior_tilt_sigma_rad, prior_yaw_sigma_rad, prior_position_sigma_m: first-pose prior.
        prior_velocity_sigma_mps: first-velocity prior (static start; x10 for a moving start).
        prior_gyro_bias_sigma_radps, prior_accel_bias_sigma_mps2: first-bias prior.
        vo_min_rotation_sigma_rad, vo_min_translation_sigma_m: floors on the VO covariance.
        vo_huber_k: Huber threshold on the VO factor's whitened error.
        moving_start_plain_vo_s: after a moving start, VO factors are plain Gaussian (no Huber) for this
            long: the kernel judges VO by the IMU's prediction, and the velocity, tilt and biases that
            prediction rests on are still guesses (on EuRoC MH_01, swung by hand at the start, the kernel
            discarded good VO there and the ATE was 24 mm instead of 6.6 mm).
        max_imu_only_s: without usable VO for longer, the status is lost.
        align_moving_start: from a moving start, output VO alone until the visual-inertial alignment
            (:mod:`mapping.vi_alignment`) of its first ``alignment.window_s`` succeeds, then start the graph
            from it; False: start at once on the loose priors above.
        alignment: the alignment's settings and acceptance checks.
        alignment_retry_s: a refused alignment is tried again this much later on the latest window ...
        alignment_max_attempts: ... this many times in all; then the estimate stays vision-only.
        aligned_velocity_sigma_mps, aligned_gyro_bias_sigma_radps, aligned_accel_bias_sigma_mps2: priors on
            the aligned first state.
        compute_covariance: query marginal covariances after each node (costs about a millisecond).
        qr_factorization: iSAM2 with QR instead of Cholesky (slower, robust to poor conditioning).
    """

    model_config = ConfigDict(extra="forbid")

    lag_s: float = Field(3.0, gt=0.0)
    max_node_interval_s: float = Field(0.5, gt=0.0)
    static_window_s: float = Field(0.5, gt=0.0)
    static_max_gyro_radps: float = Field(0.05, gt=0.0)
    static_max_accel_std_mps2: float = Field(0.3, gt=0.0)
    imu_noise_inflation: float = Field(6.0, gt=0.0)
    prior_tilt_sigma_rad: float = Field(0.02, gt=0.0)
    prior_yaw_sigma_rad: float = Field(1e-3, gt=0.0)
    prior_position_sigma_m: float = Field(1e-3, gt=0.0)
    prior_velocity_sigma_mps: float = Field(0.05, gt=0.0)
    prior_gyro_bias_sigma_radps: float = Field(5e-3, gt=0.0)
    prior_accel_bias_sigma_mps2: float = Field(0.1, gt=0.0)
    vo_min_rotation_sigma_rad: float = Field(5e-4, gt=0.0)
    vo_min_translation_sigma_m: float = Field(2e-3, gt=0.0)
    vo_huber_k: float = Field(2.0, gt=0.0)
    moving_start_plain_vo_s: float = Field(2.0, ge=0.0)
    max_imu_only_s: float = Field(3.0, gt=0.0)
    align_moving_start: bool = True
    alignment: AlignmentConfig = Field(default_factory=AlignmentConfig)
    alignment_retry_s: float = Field(0.5, gt=0.0)
    alignment_max_attempts: int = Field(6, ge=1)
    aligned_velocity_sigma_mps: float = Field(0.05, gt=0.0)
    aligned_gyro_bias_sigma_radps: float = Field(2e-3, gt=0.0)
    aligned_accel_bias_sigma_mps2: float = Field(0.1, gt=0.0)
    compute_covariance: bool = True
    qr_factorization: bool = True


@dataclass(slots=True)
class SmootherCounters:
    """What the smoother absorbed."""

    nodes: int = 0
    vo_factors: int = 0
    vo_unusable: int = 0  # LOST / non-finite / no node for its keyframe
    vo_out_of_order: int = 0
    moving_starts: int = 0
    optimiser_failures: int = 0
    alignments: int = 0  # accepted visual-inertial alignments
    alignment_refusals: int = 0
    vision_only_frames: int = 0  # results answered by VO alone (waiting for, or refused by, the alignment)

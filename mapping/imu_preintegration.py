"""IMU preintegration between keyframes: thin, input-checking wrappers around gtsam's combined preintegration.

gtsam does the maths (``PreintegratedCombinedMeasurements`` / ``PreintegrationCombinedParams``); this module
chooses the conventions explicitly and guards the input:

* Gravity: the world is z-up (Sylvan's local ENU, and EuRoC's Vicon frame), so the params come from
  ``MakeSharedU(g)``: gravity is ``[0, 0, -g]`` in the world.
* Noise: EuRoC/Kalibr continuous-time densities (:class:`ImuNoise`); gtsam takes the squared densities as
  continuous-time covariances and discretises with the actual ``dt`` itself.
* Sample timing: a sample is held (zero-order hold) from its own time until the next sample's time, the way
  the simulator produces them (``sim/imu.py``) and the way a real IMU's sample-and-hold output is read.
* Bad input is rejected and counted, never integrated: non-finite values, a timestamp equal to the previous
  one (duplicate), a timestamp before it (out of order). A gap longer than ``max_gap_s`` is integrated
  (nothing better is known) but counted, so the caller can mark its estimate degraded.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import gtsam
import numpy as np

from mapping.messages import ImuSample

logger = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.81


@dataclass(slots=True)
class ImuNoise:
    """IMU noise figures, continuous-time, as EuRoC's ``imu0/sensor.yaml`` and Kalibr give them.

    Attributes:
        gyroscope_noise_density: rad/s/sqrt(Hz).
        gyroscope_random_walk: rad/s^2/sqrt(Hz).
        accelerometer_noise_density: m/s^2/sqrt(Hz).
        accelerometer_random_walk: m/s^3/sqrt(Hz).
        rate_hz: sample rate, Hz.
    """

    gyroscope_noise_density: float
    gyroscope_random_walk: float
    accelerometer_noise_density: float
    accelerometer_random_walk: float
    rate_hz: float

    def as_dict(self) -> dict[str, float]:
        """The figures under their EuRoC key names (and ``rate_hz``)."""
        return asdict(self)


#: EuRoC MAV (ADIS16448) figures, the simulator's defaults too.
EUROC_IMU_NOISE = ImuNoise(
    gyroscope_noise_density=1.6968e-04,
    gyroscope_random_walk=1.9393e-05,
    accelerometer_noise_density=2.0000e-3,
    accelerometer_random_walk=3.0000e-3,
    rate_hz=200.0,
)


def make_combined_params(
    noise: ImuNoise,
    gravity_mps2: float = GRAVITY_MPS2,
    noise_inflation: float = 1.0,
    integration_sigma: float = 1e-4,
    gravity_world_mps2: np.ndarray | None = None,
) -> gtsam.PreintegrationCombinedParams:
    """Builds gtsam combined-preintegration params for a z-up world.

    Args:
        noise: continuous-time IMU noise densities (EuRoC ``sensor.yaml`` keys).
        gravity_mps2: magnitude of gravity, m/s^2; the world vector is ``[0, 0, -gravity_mps2]``.
        noise_inflation: factor on every density (datasheet figures are optimistic for a vibrating airframe).
        integration_sigma: velocity-integration uncertainty added by gtsam, m/s/sqrt(Hz)-like.
        gravity_world_mps2: the gravity vector in the world when it is not ``-z`` (an aligned world whose
            axes were fixed before gravity was known; zeros for gravity-free deltas); overrides
            ``gravity_mps2``.

    Returns:
        The params object, shared by every preintegrator and factor built from it.
    """
    if not (gravity_mps2 > 0.0 and noise_inflation > 0.0):
        raise ValueError("gravity_mps2 and noise_inflation must be positive")
    if gravity_world_mps2 is None:
        params = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_mps2)
    else:
        gravity = np.asarray(gravity_world_mps2, dtype=float).reshape(3)
        if not np.all(np.isfinite(gravity)):
            raise ValueError(f"gravity_world_mps2 must be finite, got {gravity}")
        params = gtsam.PreintegrationCombinedParams(gravity)
    k2 = noise_inflation**2
    eye = np.eye(3)
    params.setGyroscopeCovariance(k2 * noise.gyroscope_noise_density**2 * eye)
    params.setAccelerometerCovariance(k2 * noise.accelerometer_noise_density**2 * eye)
    params.setBiasOmegaCovariance(k2 * noise.gyroscope_random_walk**2 * eye)
    params.setBiasAccCovariance(k2 * noise.accelerometer_random_walk**2 * eye)
    params.setIntegrationCovariance(integration_sigma**2 * eye)
    return params


def make_bias(gyro_bias_radps: np.ndarray | None = None, accel_bias_mps2: np.ndarray | None = None):
    """gtsam ``ConstantBias`` from body-frame biases (zeros when None)."""
    accel = np.zeros(3) if accel_bias_mps2 is None else np.asarray(accel_bias_mps2, dtype=float)
    gyro = np.zeros(3) if gyro_bias_radps is None else np.asarray(gyro_bias_radps, dtype=float)
    return gtsam.imuBias.ConstantBias(accel, gyro)


@dataclass(slots=True)
class ImuInputCounters:
    """How many IMU samples were rejected or flagged, and why."""

    accepted: int = 0
    non_finite: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    gaps: int = 0

    @property
    def rejected(self) -> int:
        return self.non_finite + self.duplicate + self.out_of_order


class ImuPreintegrator:
    """Accumulates IMU samples into a gtsam ``PreintegratedCombinedMeasurements`` between two times.

    Usage: :meth:`add` every sample in time order; :meth:`integrate_until` the keyframe time; read
    :attr:`pim` (for a ``CombinedImuFactor``) or :meth:`predict`; then :meth:`reset` with the new bias
    estimate. Samples before the interval's start are held from the start (their value is the latest known).

    Args:
        params: from :func:`make_combined_params`.
        bias: initial bias estimate (gtsam ``ConstantBias``); zeros when None.
        max_gap_s: a sample interval longer than this is counted in ``counters.gaps``.
    """

    def __init__(
        self,
        params: gtsam.PreintegrationCombinedParams,
        bias: gtsam.imuBias.ConstantBias | None = None,
        max_gap_s: float = 0.05,
    ) -> None:
        self.params = params
        self.max_gap_s = max_gap_s
        self.pim = gtsam.PreintegratedCombinedMeasurements(params, bias or gtsam.imuBias.ConstantBias())
        self.counters = ImuInputCounters()
        self._last: ImuSample | None = None
        self._t_integrated_ns: int | None = None  # pim covers [start, _t_integrated_ns]
        self._start_ns: int | None = None

    @property
    def last_sample(self) -> ImuSample | None:
        return self._last

    @property
    def last_t_ns(self) -> int | None:
        """Time of the latest accepted sample, ns."""
        return None if self._last is None else self._last.t_ns

    @property
    def integrated_until_ns(self) -> int | None:
        return self._t_integrated_ns

    @property
    def interval_s(self) -> float:
        """Length of the preintegrated interval, s."""
        return float(self.pim.deltaTij())

    def check(self, sample: ImuSample) -> str | None:
        """The reason ``sample`` would be rejected ("non_finite", "duplicate", "out_of_order"), else None."""
        if not sample.is_finite():
            return "non_finite"
        if self._last is not None:
            if sample.t_ns == self._last.t_ns:
                return "duplicate"
            if sample.t_ns < self._last.t_ns:
                return "out_of_order"
        return None

    def add(self, sample: ImuSample) -> bool:
        """Takes one sample; integrates the previous one over the interval to it.

        Returns:
            True when accepted; False when rejected (counted in :attr:`counters`).
        """
        reason = self.check(sample)
        if reason is not None:
            setattr(self.counters, reason, getattr(self.counters, reason) + 1)
            if getattr(self.counters, reason) in (1, 10, 100, 1000):
                logger.warning("IMU sample at t_ns=%d rejected (%s)", sample.t_ns, reason)
            return False
        if self._last is not None:
            if (sample.t_ns - self._last.t_ns) * 1e-9 > self.max_gap_s:
                self.counters.gaps += 1
            self.integrate_until(sample.t_ns)
        elif self._t_integrated_ns is None:
            self._t_integrated_ns = sample.t_ns
            self._start_ns = sample.t_ns
        self._last = sample
        self.counters.accepted += 1
        return True

    def integrate_until(self, t_ns: int) -> None:
        """Extends the preintegration to ``t_ns`` holding the latest sample (no-op when already there)."""
        if self._last is None or self._t_integrated_ns is None or t_ns <= self._t_integrated_ns:
            return
        start_ns = max(self._t_integrated_ns, self._last.t_ns)
        dt_s = (t_ns - start_ns) * 1e-9
        if dt_s > 0.0:
            self.pim.integrateMeasurement(
                self._last.specific_force_body_mps2, self._last.angular_velocity_body_radps, dt_s
            )
        self._t_integrated_ns = t_ns

    def reset(self, bias: gtsam.imuBias.ConstantBias | None = None, t_ns: int | None = None) -> None:
        """Starts a new interval at ``t_ns`` (default: where the last one ended) with ``bias``."""
        if t_ns is not None:
            self.integrate_until(t_ns)
        if bias is None:
            self.pim.resetIntegration()
        else:
            self.pim.resetIntegrationAndSetBias(bias)
        if t_ns is not None:
            self._t_integrated_ns = t_ns
        self._start_ns = self._t_integrated_ns

    def predict(
        self, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias | None = None
    ) -> gtsam.NavState:
        """Propagates ``state`` (pose of the body in the world, world velocity) over the interval."""
        return self.pim.predict(state, bias if bias is not None else self.pim.biasHat())

    def covariance_15x15(self) -> np.ndarray:
        """Preintegration covariance, gtsam order [rotation, position, velocity, accel bias, gyro bias]."""
        return np.asarray(self.pim.preintMeasCov())


def nav_state_to_gtsam(T_world_body: np.ndarray, velocity_world_mps: np.ndarray) -> gtsam.NavState:
    """gtsam ``NavState`` of a pose (4x4, body in world) and a world velocity (m/s)."""
    return gtsam.NavState(gtsam.Pose3(np.asarray(T_world_body, dtype=float)), np.asarray(velocity_world_mps))


def preintegrate_arrays(
    params: gtsam.PreintegrationCombinedParams,
    t_ns: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    start_ns: int,
    end_ns: int,
    bias: gtsam.imuBias.ConstantBias | None = None,
) -> ImuPreintegrator:
    """Preintegrates the samples of arrays (times ascending) over ``[start_ns, end_ns]``.

    The sample at or just before ``start_ns`` is held from ``start_ns`` (zero-order hold).
    """
    first = max(int(np.searchsorted(t_ns, start_ns, side="right")) - 1, 0)
    last = int(np.searchsorted(t_ns, end_ns, side="left"))
    integrator = ImuPreintegrator(params, bias)
    integrator.add(ImuSample(int(start_ns), gyro_radps[first], accel_mps2[first]))
    for index in range(first + 1, last):
        if t_ns[index] > start_ns:
            integrator.add(ImuSample(int(t_ns[index]), gyro_radps[index], accel_mps2[index]))
    integrator.integrate_until(int(end_ns))
    return integrator

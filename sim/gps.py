"""GNSS receiver model: metre-level ENU noise (white or first-order Gauss-Markov), dropouts, outliers.

Noise is added in local ENU and the noisy position is converted to WGS84 by the
:class:`mapping.frames.LocalTangentPlane`, the one place that owns the geodetic conversion.

The model does not gate by rate: the simulator calls :meth:`GpsModel.measure` every ``period_ns`` (or asks
:meth:`GpsModel.is_due`). Inside a dropout window ``measure`` returns None.
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from mapping.frames import LocalTangentPlane
from mapping.messages import GpsFix

logger = logging.getLogger(__name__)


class GpsConfig(BaseModel):
    """GNSS receiver parameters.

    Attributes:
        rate_hz: fix rate, Hz.
        horizontal_sigma_m: per-axis (east, north) position noise sigma, m.
        vertical_sigma_m: up position noise sigma, m.
        correlation_time_s: time constant of first-order Gauss-Markov position noise, s; 0 = white noise.
            The stationary sigma is the configured sigma either way.
        velocity_sigma_mps: per-axis ENU velocity noise sigma, m/s.
        report_velocity: include ``velocity_enu_mps`` in the fixes.
        dropouts_s: (start_s, end_s) windows of simulated time with no fix (start inclusive, end exclusive).
        outlier_probability: chance that a fix carries a horizontal jump.
        outlier_jump_m: horizontal size of an outlier jump, m (random direction).
        horizontal_accuracy_m, vertical_accuracy_m: reported 1-sigma accuracies, m; None = the true sigma.
        num_satellites: satellites reported in each fix.
    """

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(5.0, gt=0.0)
    horizontal_sigma_m: float = Field(1.0, ge=0.0)
    vertical_sigma_m: float = Field(2.0, ge=0.0)
    correlation_time_s: float = Field(0.0, ge=0.0)
    velocity_sigma_mps: float = Field(0.1, ge=0.0)
    report_velocity: bool = True
    dropouts_s: list[tuple[float, float]] = Field(default_factory=list)
    outlier_probability: float = Field(0.0, ge=0.0, le=1.0)
    outlier_jump_m: float = Field(30.0, ge=0.0)
    horizontal_accuracy_m: float | None = Field(None, gt=0.0)
    vertical_accuracy_m: float | None = Field(None, gt=0.0)
    num_satellites: int = Field(12, ge=0)

    @field_validator("dropouts_s")
    @classmethod
    def _check_windows(cls, windows: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for start, end in windows:
            if not end > start:
                raise ValueError(f"dropout window ({start}, {end}) must have end_s > start_s")
        return windows

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


class GpsModel:
    """Produces :class:`mapping.messages.GpsFix` from the true position and velocity.

    Args:
        config: receiver parameters.
        rng: seeded generator; a fixed default seed when None.
        tangent_plane: the local ENU frame (home) used to convert to WGS84.
    """

    def __init__(
        self,
        config: GpsConfig | None = None,
        rng: np.random.Generator | None = None,
        tangent_plane: LocalTangentPlane | None = None,
    ) -> None:
        self.config = config or GpsConfig()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.tangent_plane = tangent_plane or LocalTangentPlane(0.0, 0.0, 0.0)
        self._sigma_enu = np.array(
            [self.config.horizontal_sigma_m, self.config.horizontal_sigma_m, self.config.vertical_sigma_m]
        )
        self._error_enu: np.ndarray | None = None
        self._last_t_ns: int | None = None
        self._next_due_ns = 0
        #: ENU position error (m) of the latest fix, outlier jump included (ground truth for tests).
        self.last_error_enu_m = np.zeros(3)
        #: whether the latest fix carried an outlier jump.
        self.last_was_outlier = False

    @property
    def period_ns(self) -> int:
        return self.config.period_ns

    def is_due(self, t_ns: int) -> bool:
        """True once per period: at the first call at or after each multiple of ``period_ns``."""
        if t_ns < self._next_due_ns:
            return False
        self._next_due_ns = (t_ns // self.period_ns + 1) * self.period_ns
        return True

    def in_dropout(self, t_ns: int) -> bool:
        t_s = t_ns * 1e-9
        return any(start <= t_s < end for start, end in self.config.dropouts_s)

    def _position_noise(self, t_ns: int) -> np.ndarray:
        tau = self.config.correlation_time_s
        white = self._rng.normal(0.0, 1.0, 3) * self._sigma_enu
        if tau <= 0.0 or self._error_enu is None or self._last_t_ns is None:
            self._error_enu = white
        else:
            phi = np.exp(-max(t_ns - self._last_t_ns, 0) * 1e-9 / tau)
            self._error_enu = phi * self._error_enu + np.sqrt(1.0 - phi**2) * white
        self._last_t_ns = t_ns
        return self._error_enu

    def measure(
        self, t_ns: int, position_world_m: np.ndarray, velocity_world_mps: np.ndarray
    ) -> GpsFix | None:
        """One fix, or None inside a dropout window.

        Args:
            t_ns: fix time, ns.
            position_world_m: true antenna position, world ENU, m.
            velocity_world_mps: true velocity, world ENU, m/s.

        Returns:
            A :class:`GpsFix` in WGS84 with the reported accuracies, or None during a dropout.
        """
        if self.in_dropout(t_ns):
            return None
        cfg = self.config
        error = self._position_noise(t_ns).copy()
        self.last_was_outlier = bool(
            cfg.outlier_probability > 0.0 and self._rng.random() < cfg.outlier_probability
        )
        if self.last_was_outlier:
            direction = self._rng.uniform(0.0, 2.0 * np.pi)
            error[:2] += cfg.outlier_jump_m * np.array([np.cos(direction), np.sin(direction)])
            logger.debug("GPS outlier at t=%d ns", t_ns)
        self.last_error_enu_m = error
        lat, lon, alt = self.tangent_plane.to_wgs84(np.asarray(position_world_m, dtype=float) + error)
        velocity = None
        if cfg.report_velocity:
            velocity = np.asarray(velocity_world_mps, dtype=float) + self._rng.normal(
                0.0, cfg.velocity_sigma_mps, 3
            )
        return GpsFix(
            t_ns=t_ns,
            latitude_deg=lat,
            longitude_deg=lon,
            altitude_m=alt,
            horizontal_accuracy_m=cfg.horizontal_accuracy_m or max(cfg.horizontal_sigma_m, 0.01),
            vertical_accuracy_m=cfg.vertical_accuracy_m or max(cfg.vertical_sigma_m, 0.01),
            velocity_enu_mps=velocity,
            num_satellites=cfg.num_satellites,
        )

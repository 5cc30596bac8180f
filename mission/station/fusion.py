"""Pure maths of merging one individual's reports from several drones: the gate, appearance, fusion.

A position is WGS84 (``lat_deg``, ``lon_deg``, ``alt_m``) with a horizontal uncertainty: the covariance
``covariance_en_m2 = [var_east, cov_east_north, var_north]`` (m^2, local ENU at the position) when the drone
sent one, else ``uncertainty_m``, the radius (m) of the circle that holds the organism with 95 %
probability, read as a circular Gaussian with sigma = r / 2.4477 (2.4477^2 = 5.991, the 95 % quantile of
chi-square with 2 degrees of freedom). Everything is computed in a local ENU plane (metres) anchored at the
first position.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from mapping.frames import LocalTangentPlane

R95_PER_SIGMA = math.sqrt(5.991464547107979)  # 95 % radius of a circular 2-D Gaussian, in sigmas
GATE_MIN_M = 2.0
MIN_SIMILARITY = 0.7
MIN_VARIANCE_M2 = 1e-4  # 1 cm sigma: a zero radius stays invertible


def covariance_en(position: Mapping) -> np.ndarray:
    """The 2x2 horizontal covariance (m^2, ENU) of a position: its ``covariance_en_m2``, or the circle
    of its 95 % radius ``uncertainty_m``."""
    cov = position.get("covariance_en_m2")
    if cov:
        var_e, cov_en, var_n = (float(v) for v in cov)
        matrix = np.array([[var_e, cov_en], [cov_en, var_n]])
    else:
        sigma = float(position["uncertainty_m"]) / R95_PER_SIGMA
        matrix = np.eye(2) * sigma * sigma
    return matrix + np.eye(2) * MIN_VARIANCE_M2


def radius95_m(covariance: np.ndarray) -> float:
    """The 95 % radius (m) of a horizontal covariance: that of its widest axis (exact for a circle)."""
    return R95_PER_SIGMA * math.sqrt(max(float(np.linalg.eigvalsh(covariance).max()), 0.0))


def distance_m(a: Mapping, b: Mapping) -> float:
    """Horizontal distance (m) between two positions."""
    plane = LocalTangentPlane(a["lat_deg"], a["lon_deg"], 0.0)
    east, north, _ = plane.to_enu(b["lat_deg"], b["lon_deg"], 0.0)
    return math.hypot(east, north)


def gate_m(a: Mapping, b: Mapping) -> float:
    """How far apart (m) two reports of one individual may lie: max(2 m, sqrt(r_a^2 + r_b^2)) with r the
    95 % radii."""
    return max(GATE_MIN_M, math.hypot(float(a["uncertainty_m"]), float(b["uncertainty_m"])))


def cosine(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Cosine similarity of two embeddings, or None when either is empty or their lengths differ."""
    if not len(a) or len(a) != len(b):
        return None
    u, v = np.asarray(a, float), np.asarray(b, float)
    norm = float(np.linalg.norm(u) * np.linalg.norm(v))
    return float(u @ v / norm) if norm > 0 else None


def fuse(positions: Sequence[Mapping]) -> dict:
    """The inverse-covariance fusion of independent reports of one position.

    Args:
        positions: each with ``lat_deg``, ``lon_deg``, ``alt_m``, ``uncertainty_m`` and optionally
            ``covariance_en_m2`` (see the module docstring).

    Returns:
        ``lat_deg``, ``lon_deg``, ``alt_m`` (the altitude is the mean weighted by the inverse horizontal
        variance), ``covariance_en_m2`` (the fused covariance, m^2) and ``uncertainty_m`` (its 95 % radius).
    """
    first = positions[0]
    plane = LocalTangentPlane(first["lat_deg"], first["lon_deg"], first["alt_m"])
    information, weighted, alt_weights, alt_sum = np.zeros((2, 2)), np.zeros(2), 0.0, 0.0
    for position in positions:
        p_enu = plane.to_enu(position["lat_deg"], position["lon_deg"], position["alt_m"])
        inverse = np.linalg.inv(covariance_en(position))
        information += inverse
        weighted += inverse @ p_enu[:2]
        weight = float(np.trace(inverse))
        alt_weights += weight
        alt_sum += weight * p_enu[2]
    covariance = np.linalg.inv(information)
    east, north = covariance @ weighted
    lat_deg, lon_deg, alt_m = plane.to_wgs84(np.array([east, north, alt_sum / alt_weights]))
    return {
        "lat_deg": lat_deg,
        "lon_deg": lon_deg,
        "alt_m": alt_m,
        "covariance_en_m2": [float(covariance[0, 0]), float(covariance[0, 1]), float(covariance[1, 1])],
        "uncertainty_m": radius95_m(covariance),
    }

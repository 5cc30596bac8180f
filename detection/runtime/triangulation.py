"""Position of an individual from many views: weighted least squares over bearing rays, stereo depth a prior.

Each observation is a ray from the camera centre ``c`` (world ENU, m) along the unit bearing ``d`` of the
specimen's pixels, with a lateral 1-sigma ``sigma_lateral_m`` at the specimen's range (pixel noise times
range, plus the pose's position noise), and optionally a stereo depth ``depth_m`` along the ray with its
1-sigma. The drone's own motion between views is a baseline of metres where the stereo rig's is 0.12 m, so
the rays pin the point down and stereo depth only decides where along a single ray it lies.

The estimate minimises ``sum |(I - d d^T)(X - c)|^2 / sigma_lateral^2 + (d^T (X - c) - depth)^2 /
sigma_depth^2`` (closed form: a 3x3 solve), refit once after dropping rays more than 3 sigma off (a wrong
association). Its covariance is the inverse information (independent per-view noise) plus the pose error
that all views share (the estimate's own drift does not average out over the views of one track).
:func:`radius_95_m` turns the horizontal covariance into the radius of the circle that holds the truth with
95 % probability.

A closed form rather than gtsam's triangulation: ``gtsam.triangulatePoint3`` (DLT and Levenberg-Marquardt)
takes 0.08 ms for 15 views against this module's 0.38 ms, but gives the point alone; the covariance (with the
views' shared error), the stereo prior along the ray and the outlier rejection come here from the same 3x3
solve, where gtsam would need a factor graph and its marginals per refit (BENCHMARKS.md, "Individuals").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# Rays within this angle of each other carry no depth: a track that is one ray and no depth is refused.
MIN_INFORMATION_M2 = 1e-6
# A view is an outlier past the 3-sigma tail of its residual: 2 degrees of freedom for a ray, 3 with depth.
OUTLIER_CHI2_RAY = 11.8
OUTLIER_CHI2_DEPTH = 14.2
MAX_REJECTED = 4


@dataclass(frozen=True, slots=True)
class RayObservation:
    """One view of a point: camera centre and unit bearing in the world (ENU, m), noise (m).

    Attributes:
        centre_world_m: camera centre (3,).
        bearing_world: unit direction from the centre toward the point (3,).
        sigma_angle_rad: 1-sigma of the bearing (pixel noise / focal length).
        sigma_position_m: 1-sigma of the camera centre's position (the pose's own noise, per view).
        depth_m: stereo depth along the ray, or None.
        sigma_depth_m: 1-sigma of ``depth_m``.
    """

    centre_world_m: np.ndarray
    bearing_world: np.ndarray
    sigma_angle_rad: float
    sigma_position_m: float = 0.0
    depth_m: float | None = None
    sigma_depth_m: float = math.inf


@dataclass(frozen=True, slots=True)
class PointEstimate:
    """A triangulated point (world ENU, m), its 3x3 covariance (m^2) and how many views it kept."""

    position_world_m: np.ndarray
    covariance_m2: np.ndarray
    views_used: int
    views_rejected: int

    @property
    def covariance_en_m2(self) -> np.ndarray:
        """The horizontal (east, north) 2x2 block."""
        return self.covariance_m2[:2, :2]


def _stack(observations: list[RayObservation]) -> dict[str, np.ndarray]:
    """The views as arrays: centres (N,3), bearings (N,3), angular and position sigmas, depths and sigmas."""
    depth = np.array([o.depth_m if o.depth_m is not None else np.nan for o in observations])
    sigma_depth = np.array([o.sigma_depth_m for o in observations])
    has_depth = np.isfinite(depth) & np.isfinite(sigma_depth)
    return {
        "c": np.array([o.centre_world_m for o in observations], float),
        "d": np.array([o.bearing_world for o in observations], float),
        "sigma_angle": np.array([o.sigma_angle_rad for o in observations]),
        "sigma_position": np.array([o.sigma_position_m for o in observations]),
        "depth": np.where(has_depth, depth, 0.0),
        "sigma_depth": np.where(has_depth, sigma_depth, np.inf),
        "has_depth": has_depth,
    }


def _information(views: dict[str, np.ndarray], point_world_m: np.ndarray | None):
    """Per-view information matrices (N,3,3) and target points (N,3); lateral sigmas at the point's range."""
    c, d = views["c"], views["d"]
    if point_world_m is not None:
        range_m = np.maximum(np.einsum("ij,ij->i", d, point_world_m - c), 0.5)
    else:
        range_m = np.where(views["has_depth"], views["depth"], 10.0)
    sigma_lat2 = (views["sigma_angle"] * range_m) ** 2 + views["sigma_position"] ** 2
    dd = d[:, :, None] * d[:, None, :]
    depth_weight = np.where(
        views["has_depth"], 1.0 / (views["sigma_depth"] ** 2 + views["sigma_position"] ** 2), 0.0
    )
    per_view = (np.eye(3) - dd) / sigma_lat2[:, None, None] + dd * depth_weight[:, None, None]
    target = c + (views["depth"] * views["has_depth"])[:, None] * d
    return per_view, target


def _solve(per_view: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The least-squares point and the summed information, or None when it is singular."""
    info = per_view.sum(0)
    if np.linalg.eigvalsh(info)[0] < MIN_INFORMATION_M2:
        return None
    return np.linalg.solve(info, np.einsum("nij,nj->i", per_view, target)), info


def triangulate(
    observations: list[RayObservation],
    shared_covariance_m2: np.ndarray | None = None,
    independent_views: float | None = None,
    independent_depths: float | None = None,
) -> PointEstimate | None:
    """The point the rays meet at (see the module docstring), or None when they do not fix one.

    Args:
        observations: the views (at least one; one view needs a stereo depth).
        shared_covariance_m2: 3x3 position error common to all views (the pose estimate's drift), added to
            the covariance; None adds nothing.
        independent_views: how many of the views carry independent noise (consecutive frames see the same
            box error and pose error); the per-view part of the covariance is scaled by the views used over
            this. None: every view is independent.
        independent_depths: how many independent stereo depths the views' depths are worth together (the
            stereo bias of one specimen is much the same in every frame): each depth's weight is scaled by
            this over the number of views with depth, when there are more. None: each depth counts fully.

    Returns:
        The estimate, or None when the information is singular (one ray without depth, parallel rays
        without depth) or the point lies behind a camera.
    """
    if not observations:
        return None
    views = _stack(observations)
    depth_count = int(views["has_depth"].sum())
    if independent_depths is not None and depth_count > independent_depths:
        views["sigma_depth"] = views["sigma_depth"] * np.sqrt(depth_count / independent_depths)
    keep = np.ones(len(observations), bool)
    point = None
    # A first solve gives the ranges for the lateral sigmas; then the worst view goes while it is an outlier
    # (one at a time: a wrong view pulls the fit, so every residual looks large at first).
    for _ in range(2 + MAX_REJECTED):
        kept = {k: v[keep] for k, v in views.items()}
        per_view, target = _information(kept, point)
        solved = _solve(per_view, target)
        if solved is None:
            return None
        if point is None:
            point = solved[0]
            continue
        point = solved[0]
        residual = point - target
        excess = np.einsum("ni,nij,nj->n", residual, per_view, residual) / np.where(
            kept["has_depth"], OUTLIER_CHI2_DEPTH, OUTLIER_CHI2_RAY
        )
        worst = int(np.argmax(excess))
        if excess[worst] <= 1.0 or keep.sum() <= 2 or (~keep).sum() >= MAX_REJECTED:
            break
        keep[np.flatnonzero(keep)[worst]] = False
    kept = {k: v[keep] for k, v in views.items()}
    solved = _solve(*_information(kept, point))
    if solved is None:
        return None
    point, info = solved
    if np.any(np.einsum("ij,ij->i", kept["d"], point - kept["c"]) <= 0.0):
        return None
    covariance = np.linalg.inv(info)
    used = int(keep.sum())
    if independent_views is not None:
        covariance = covariance * max(1.0, used / max(independent_views, 1.0))
    if shared_covariance_m2 is not None:
        covariance = covariance + shared_covariance_m2
    return PointEstimate(point, 0.5 * (covariance + covariance.T), used, len(observations) - used)


@lru_cache(maxsize=1)
def _radius_table() -> tuple[np.ndarray, np.ndarray]:
    """95 % circle radius over the major-axis sigma, tabulated against the minor/major sigma ratio."""
    rng = np.random.default_rng(0)
    samples = rng.standard_normal((40_000, 2))  # the quantiles to about 0.5 %
    ratios = np.linspace(0.0, 1.0, 41)
    radii = np.array([np.quantile(np.hypot(samples[:, 0], ratio * samples[:, 1]), 0.95) for ratio in ratios])
    return ratios, radii


def radius_95_m(covariance_en_m2: np.ndarray) -> float:
    """Radius (m) of the circle about the estimate holding a 2-D Gaussian error with 95 % probability.

    Exact for the isotropic case (2.448 sigma) and for a line (1.960 sigma), interpolated between from a
    table computed once.
    """
    eigen = np.linalg.eigvalsh(0.5 * (covariance_en_m2 + covariance_en_m2.T))
    major = math.sqrt(max(float(eigen[1]), 0.0))
    if major == 0.0:
        return 0.0
    ratios, radii = _radius_table()
    return float(major * np.interp(math.sqrt(max(float(eigen[0]), 0.0)) / major, ratios, radii))

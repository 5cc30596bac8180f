"""A smooth local ground surface under the global ground plane, fitted robustly in disparity units.

Real terrain is not one plane, and far away (where a stereo disparity is 1-2 px) points smear along their
viewing rays, so planes fitted zone by zone there follow the smear or a trunk rather than the ground. This
module models the ground as the global plane plus a smooth height correction ``delta(rho, phi)`` on a polar
grid around the camera (horizontal distance ``rho`` from the camera, bearing ``phi`` from its heading),
bilinear between the nodes, and fits ``delta`` by iteratively reweighted least squares:

- each point's vertical residual ``r`` (metres) is weighed in disparity pixels: a disparity error of ``e`` px
  moves a ground point along its ray, which changes its height above the ground by ``e·Z·H/(f·B)`` (``Z`` its
  depth, ``H`` the camera's height above the ground's tangent plane, measured vertically under the camera), so
  ``r·f·B/(Z·H)`` is in px and has the same spread near and far. On level ground ``H`` is the camera's height.
  A hillside rising ahead meets the rays more squarely, and its plane extended back passes far below the
  camera: ``H = (camera z - surface z at the point) + rho·g``, ``rho`` the point's horizontal distance and
  ``g`` the global plane's slope away from the camera. (The correction's own slope is left out: a surface
  pulled up toward the canopy would widen its own band and climb further.) The ground/not split of
  :mod:`mapping.ground` keeps the camera's height above the surface at the point: a tighter band, which lets
  in fewer obstacle bases;
- Tukey weights with a scale that shrinks over the iterations (``robust_scales_px``) drop obstacles; points
  above the surface are cut sooner than points below it (``cut_above``, ``cut_below``, in scales), since
  nothing solid lies below the ground while canopies and trunks stand above it;
- a prior on the second differences of ``delta`` between nodes (``curvature_m``), on its first differences
  (``slope_m``) and on ``delta`` itself (``prior_m``) keeps the surface smooth and carries it over grid
  cells that hold no ground.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict, Field


class SurfaceConfig(BaseModel):
    """Local ground surface settings (metres, degrees, disparity pixels)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ring_m: float = Field(3.0, gt=0.0, description="node spacing in horizontal distance from the camera")
    max_range_m: float = Field(20.0, gt=0.0, description="farthest ring of nodes (points beyond use it)")
    sector_deg: float = Field(20.0, gt=0.0, description="node spacing in bearing from the heading")
    max_bearing_deg: float = Field(80.0, gt=0.0, le=180.0, description="nodes span +- this bearing")
    curvature_m: float = Field(0.5, gt=0.0, description="prior spread of a second difference between nodes")
    slope_m: float = Field(2.0, gt=0.0, description="prior spread of a first difference between nodes")
    prior_m: float = Field(5.0, gt=0.0, description="prior spread of the correction to the global plane")
    disparity_sigma_px: float = Field(0.25, gt=0.0, description="disparity noise of ground points")
    robust_scales_px: tuple[float, ...] = (1.5, 0.8, 0.5, 0.35)
    cut_above: float = Field(1.5, gt=0.0, description="Tukey cut above the surface, in robust scales")
    cut_below: float = Field(3.0, gt=0.0, description="Tukey cut below the surface, in robust scales")
    fit_points: int = Field(1000, ge=10, description="the fit uses a random subsample of this many points")
    min_camera_height_m: float = Field(0.3, gt=0.0, description="floor of H in the disparity weighting")


def _difference(n: int, order: int) -> sp.csr_matrix:
    """The (n - order, n) matrix of forward differences of the given order (empty when n <= order)."""
    if n <= order:
        return sp.csr_matrix((0, n))
    coefficients = [-1.0, 1.0] if order == 1 else [1.0, -2.0, 1.0]
    return sp.diags(coefficients, list(range(order + 1)), shape=(n - order, n), format="csr")


class GroundSurface:
    """Fits the smooth correction to a ground plane for one frame's points.

    Args:
        config: settings.
    """

    def __init__(self, config: SurfaceConfig | None = None) -> None:
        self.config = c = config or SurfaceConfig()
        self.rings = int(np.ceil(c.max_range_m / c.ring_m)) + 1
        self.sectors = int(np.ceil(2.0 * c.max_bearing_deg / c.sector_deg)) + 1
        eye_r, eye_s = sp.identity(self.rings), sp.identity(self.sectors)
        prior = sp.vstack(
            [
                sp.kron(_difference(self.rings, 2), eye_s) / c.curvature_m,
                sp.kron(eye_r, _difference(self.sectors, 2)) / c.curvature_m,
                sp.kron(_difference(self.rings, 1), eye_s) / c.slope_m,
                sp.kron(eye_r, _difference(self.sectors, 1)) / c.slope_m,
                sp.identity(self.rings * self.sectors) / c.prior_m,
            ]
        )
        self._prior = (prior.T @ prior).toarray()

    def _bilinear(self, rho_m: np.ndarray, phi_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) node indices and bilinear weights of each point's (distance, bearing)."""
        c = self.config
        fr = np.clip(rho_m / c.ring_m, 0.0, self.rings - 1 - 1e-6)
        fs = np.clip((np.degrees(phi_rad) + c.max_bearing_deg) / c.sector_deg, 0.0, self.sectors - 1 - 1e-6)
        r0, s0 = fr.astype(np.int64), fs.astype(np.int64)
        a, b = fr - r0, fs - s0
        node = r0 * self.sectors + s0
        nodes = np.stack([node, node + 1, node + self.sectors, node + self.sectors + 1], axis=1)
        weights = np.stack([(1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b], axis=1)
        return nodes, weights

    def fit(
        self,
        points_world: np.ndarray,
        depth_m: np.ndarray,
        camera_world_m: np.ndarray,
        heading_rad: float,
        plane_height_m: np.ndarray,
        plane_gradient: np.ndarray,
        focal_baseline_px_m: float,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Heights of the points above the fitted surface.

        Args:
            points_world: (N, 3) world ENU points, metres.
            depth_m: (N,) their depth Z in the camera, metres.
            camera_world_m: (3,) camera position in the world, metres.
            heading_rad: bearing of the camera's optical axis in the world's x-y plane (ENU, from +x).
            plane_height_m: (N,) vertical height of each point above the global ground plane, metres.
            plane_gradient: (2,) the global plane's height gradient ``(dz/dx, dz/dy)`` (m/m).
            focal_baseline_px_m: ``f·B`` of the disparity the points come from (px·m).
            rng: random generator for the fit subsample.

        Returns:
            (height_m, camera_height_m): (N,) vertical height of each point above the surface, and (N,) the
            camera's height above the surface at each point (floored at ``min_camera_height_m``), metres.
        """
        c = self.config
        offset = points_world[:, :2].astype(np.float64) - camera_world_m[:2]
        rho = np.hypot(offset[:, 0], offset[:, 1])
        phi = (np.arctan2(offset[:, 1], offset[:, 0]) - heading_rad + np.pi) % (2.0 * np.pi) - np.pi
        nodes, weights = self._bilinear(rho, phi)
        height = plane_height_m.astype(np.float64)
        # Camera height above the surface at a point = its height above the point + the point's own height.
        camera_above = camera_world_m[2] - points_world[:, 2].astype(np.float64)
        # rho times the plane's slope away from the camera: what turns that height into the camera's height
        # above the tangent plane (the fit's weighting, see the module docstring).
        plane_rise = offset @ np.asarray(plane_gradient, dtype=np.float64)
        n, k = len(height), self.rings * self.sectors
        fit = np.arange(n) if n <= c.fit_points else rng.choice(n, c.fit_points, replace=False)
        f_nodes, f_weights, r_fit = nodes[fit], weights[fit], height[fit]
        tangent_above = camera_above[fit] + plane_rise[fit]
        pairs = (f_nodes[:, :, None] * k + f_nodes[:, None, :]).ravel()
        products = f_weights[:, :, None] * f_weights[:, None, :]
        px_per_m_over_h = focal_baseline_px_m / np.maximum(depth_m[fit].astype(np.float64), 1e-3)
        delta = np.zeros(k)
        for scale in c.robust_scales_px:
            shift = (f_weights * delta[f_nodes]).sum(axis=1)
            camera_height = np.maximum(tangent_above + r_fit - shift, c.min_camera_height_m)
            px_per_m = px_per_m_over_h / camera_height
            residual_px = (r_fit - shift) * px_per_m
            cut = np.where(residual_px > 0.0, c.cut_above, c.cut_below) * max(scale, c.disparity_sigma_px)
            t = residual_px / cut
            weight = (
                np.where(np.abs(t) < 1.0, (1.0 - t * t) ** 2, 0.0) * (px_per_m / c.disparity_sigma_px) ** 2
            )
            normal = np.bincount(pairs, (weight[:, None, None] * products).ravel(), k * k).reshape(k, k)
            rhs = np.bincount(f_nodes.ravel(), (weight[:, None] * f_weights * r_fit[:, None]).ravel(), k)
            delta = np.linalg.solve(normal + self._prior, rhs)
        above_surface = height - (weights * delta[nodes]).sum(axis=1)
        camera_height = np.maximum(camera_above + above_surface, c.min_camera_height_m)
        return above_surface, camera_height

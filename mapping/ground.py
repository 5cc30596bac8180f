"""Ground removal: open3d RANSAC plane on the expected ground region, tracked, and a smooth local surface.

Each frame's world-frame points are split into ground and the rest:

1. A *global* plane is fitted with ``open3d`` ``segment_plane`` on a random subsample of the points where
   ground is expected (below the camera, within a depth band), every ``refit_every_frames`` frames or when
   the camera's tilt (its direction of world up) changed by more than ``refit_attitude_change_deg`` (a
   pure yaw leaves the world-frame plane valid; new terrain in view is handled by the tracking). The fit
   runs in disparity space with an inlier band in pixels (see :func:`_ransac_inliers`): in metres, a fixed
   band is too narrow far away, and there SGBM's sub-pixel values lock to whole pixels, so the points form
   sheets of constant depth that a metric RANSAC takes for a steep plane. A winner tilted more than
   ``max_slope_deg`` has its inliers removed and the fit is retried, up to ``ransac_attempts`` times. In
   between refits the plane is *tracked*: a least-squares refit on the current points near the previous
   plane (cheap; it follows slow slopes).
2. Because real terrain is not one plane, a smooth correction to the global plane is fitted robustly on a
   polar grid around the camera (:class:`mapping.ground_surface.GroundSurface`), with residuals weighed in
   disparity pixels so that far, smeared points count as little as their precision warrants.
3. A point is ground when its vertical height above that surface lies within
   ``[-(tol + below_extra_m), tol]`` with ``tol = base_distance_m + disparity_noise_px·Z·H/(f·B)``: a
   disparity error of ``e`` px moves a point along its ray by ``e·Z²/(f·B)``, which changes its height above
   the ground by that times ``H/Z`` (``H``: camera height above the surface there). Nothing solid lies below
   the ground, so points somewhat below the surface (dips it cuts across) count as ground too.

A plane whose normal is further than ``max_slope_deg`` from world up is refused (a wall, a trunk); the
default, 50°, admits the steepest hillsides of worlds with 3 m of relief. A frame
with no plane (no ground in view, everything invalid) reports ``plane=None`` and no ground; the caller decides
whether to trust the rest of the frame (the obstacle mapper does not). ``plane`` stays the local ground plane
ahead (terrain following uses it); the surface refines the classification only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

from mapping.ground_surface import GroundSurface, SurfaceConfig

logger = logging.getLogger(__name__)


class GroundConfig(BaseModel):
    """Ground segmentation settings (metres, degrees, pixels)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    region_min_depth_m: float = Field(1.0, ge=0.0, description="expected-ground band: nearest depth Z")
    region_max_depth_m: float = Field(10.0, gt=0.0, description="expected-ground band: farthest depth Z")
    region_below_camera_m: float = Field(
        0.5, ge=0.0, description="ground lies at least this below the camera"
    )
    sample_points: int = Field(1500, ge=50)
    ransac_distance_px: float = Field(0.3, gt=0.0, description="RANSAC inlier band in disparity pixels")
    ransac_iterations: int = Field(100, ge=10)
    ransac_attempts: int = Field(3, ge=1, description="RANSAC tries when too steep planes win")
    min_inliers: int = Field(150, ge=3)
    max_slope_deg: float = Field(50.0, gt=0.0, lt=90.0)
    max_below_fraction: float = Field(
        0.15, gt=0.0, le=1.0, description="a plane with more of the region far below it is not ground"
    )
    far_below_m: float = Field(1.0, gt=0.0, description="'far below' for max_below_fraction, metres")
    refit_every_frames: int = Field(5, ge=1)
    refit_attitude_change_deg: float = Field(5.0, gt=0.0)
    track_distance_m: float = Field(0.3, gt=0.0, description="points this near the old plane refine it")
    base_distance_m: float = Field(0.15, gt=0.0)
    disparity_noise_px: float = Field(0.8, ge=0.0, description="disparity error scaling the tolerance, px")
    below_extra_m: float = Field(1.0, ge=0.0, description="extra tolerance below the local surface")
    surface: SurfaceConfig = SurfaceConfig()
    seed: int = 0


@dataclass(slots=True)
class GroundPlane:
    """A plane ``normal · p + offset = 0`` in the world frame, normal pointing up (unit)."""

    normal_world: np.ndarray
    offset_m: float

    def distance_m(self, points_world: np.ndarray) -> np.ndarray:
        """Signed height of points (N, 3) above the plane, metres."""
        return points_world @ self.normal_world.astype(points_world.dtype) + np.float32(self.offset_m)

    def tilt_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.normal_world[2], -1.0, 1.0))))


@dataclass(slots=True)
class GroundResult:
    """Ground segmentation of one frame.

    Attributes:
        is_ground: (N,) bool per input point.
        height_m: (N,) float32 vertical height of each point above the local ground surface, metres
            (NaN without a plane).
        plane: the global plane, or None when no ground was found.
        refitted: whether RANSAC ran this frame (else the plane was tracked).
    """

    is_ground: np.ndarray
    height_m: np.ndarray
    plane: GroundPlane | None
    refitted: bool


def _plane_from_coefficients(abcd) -> GroundPlane:
    abcd = np.asarray(abcd, dtype=float)
    norm = np.linalg.norm(abcd[:3])
    abcd = abcd / norm
    if abcd[2] < 0:
        abcd = -abcd
    return GroundPlane(abcd[:3], float(abcd[3]))


def _ransac_inliers(
    points_cam: np.ndarray,
    focal_baseline_px_m: float,
    T_world_cam: np.ndarray,
    distance_px: float,
    iterations: int,
    seed: int,
) -> tuple[GroundPlane, np.ndarray]:
    """open3d RANSAC plane of camera-frame points, fitted in disparity space, as a world plane.

    A plane ``n·p + o = 0`` in the camera frame is the plane ``n·(x/z, y/z, 1) + o/z = 0`` in normalised image
    coordinates and inverse depth, so the fit runs on ``(S·x/z, S·y/z, f·B/z)``: there the distance to the
    plane is the disparity residual in pixels (to ~1 % with ``S = 10·f·B``), which is about as precise near as
    far, and the sheets of constant depth that sub-pixel locking makes of far points are not planes that hold
    the ground's inliers.

    Returns:
        The world-frame plane (normal up) and the indices of its inliers.
    """
    scale = 10.0 * focal_baseline_px_m
    depth = np.maximum(points_cam[:, 2:3].astype(np.float64), 1e-3)
    coordinates = np.hstack([scale * points_cam[:, :2] / depth, focal_baseline_px_m / depth])
    o3d.utility.random.seed(seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(coordinates))
    (a, b, c, d), inliers = cloud.segment_plane(distance_px, 3, iterations)
    # a·S·x/z + b·S·y/z + c·f·B/z + d = 0, times z: the camera-frame plane (a·S, b·S, d)·p + c·f·B = 0.
    normal_world = T_world_cam[:3, :3] @ np.array([a * scale, b * scale, d])
    offset = c * focal_baseline_px_m - normal_world @ T_world_cam[:3, 3]
    return _plane_from_coefficients([*normal_world, offset]), np.asarray(inliers, dtype=np.int64)


def _least_squares_plane(points: np.ndarray) -> GroundPlane:
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2]
    return _plane_from_coefficients([*normal, -float(normal @ centroid)])


class GroundSegmenter:
    """Keeps the ground plane across frames.

    Args:
        config: settings.
        focal_baseline_px_m: ``f·B`` of the disparity images the points come from (px·m): scales the
            distance tolerance with the stereo depth error.
    """

    def __init__(self, config: GroundConfig | None, focal_baseline_px_m: float) -> None:
        self.config = config or GroundConfig()
        self.focal_baseline_px_m = float(focal_baseline_px_m)
        self.plane: GroundPlane | None = None
        self._frames_since_fit = 0
        self._R_fit: np.ndarray | None = None
        self._rng = np.random.default_rng(self.config.seed)
        self._surface = GroundSurface(self.config.surface)

    def reset(self) -> None:
        """Forgets the plane (next frame refits)."""
        self.plane = None
        self._R_fit = None

    def _needs_refit(self, R_world_cam: np.ndarray) -> bool:
        if self.plane is None or self._R_fit is None:
            return True
        if self._frames_since_fit >= self.config.refit_every_frames:
            return True
        # World up seen from the camera then and now: only a tilt moves the ground in the image.
        cos_angle = float(self._R_fit[2] @ R_world_cam[2])
        return (
            float(np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0))))
            > self.config.refit_attitude_change_deg
        )

    def _global_plane(self, points, depth, T_world_cam) -> tuple[GroundPlane | None, bool]:
        c = self.config
        camera = T_world_cam[:3, 3]
        R = T_world_cam[:3, :3]
        refit = self._needs_refit(R)
        if not refit:
            near = np.abs(self.plane.distance_m(points)) < c.track_distance_m
            near &= depth < c.region_max_depth_m
            if near.sum() >= c.min_inliers:
                chosen = np.flatnonzero(near)
                if chosen.size > c.sample_points:
                    chosen = self._rng.choice(chosen, c.sample_points, replace=False)
                plane = _least_squares_plane(points[chosen].astype(np.float64))
                if plane.tilt_deg() <= c.max_slope_deg and self._origin_above(plane, camera):
                    self._frames_since_fit += 1
                    return plane, False
            refit = True
        region = (depth >= c.region_min_depth_m) & (depth <= c.region_max_depth_m)
        region &= points[:, 2] <= camera[2] - c.region_below_camera_m
        candidates = np.flatnonzero(region)
        if candidates.size < c.min_inliers:
            return None, True
        if candidates.size > c.sample_points:
            candidates = self._rng.choice(candidates, c.sample_points, replace=False)
        world = points[candidates].astype(np.float64)
        sample = (world - camera) @ R  # camera frame
        needed = c.min_inliers * min(1.0, candidates.size / c.sample_points)
        for _ in range(c.ransac_attempts):
            if len(sample) < max(3, needed):  # every point was the last plane's inlier
                return None, True
            seed = int(self._rng.integers(0, 2**31 - 1))
            plane, inliers = _ransac_inliers(
                sample, self.focal_baseline_px_m, T_world_cam, c.ransac_distance_px, c.ransac_iterations, seed
            )
            if len(inliers) < needed:
                return None, True
            if (
                plane.tilt_deg() <= c.max_slope_deg
                and self._origin_above(plane, camera)
                and self._nothing_below(plane, world)
            ):
                self._frames_since_fit = 0
                self._R_fit = R.copy()
                return plane, True
            keep = np.ones(len(sample), bool)
            keep[inliers] = False
            sample, world = sample[keep], world[keep]
        return None, True

    def _nothing_below(self, plane: GroundPlane, region_world_m: np.ndarray) -> bool:
        """False when much of the expected-ground region lies far below the plane: then the plane is on
        canopy tops (flying down a slope, the tops of the trees below are nearer and denser than the ground
        seen between them), and taking it for the ground lifts the terrain estimate into the canopy."""
        below = plane.distance_m(region_world_m) < -self.config.far_below_m
        return float(np.mean(below)) <= self.config.max_below_fraction

    @staticmethod
    def _origin_above(plane: GroundPlane, camera_world_m: np.ndarray) -> bool:
        return float(plane.normal_world @ camera_world_m + plane.offset_m) > 0.0

    def segment(self, points_world: np.ndarray, depth_m: np.ndarray, T_world_cam: np.ndarray) -> GroundResult:
        """Classifies points as ground or not and updates the tracked plane.

        Args:
            points_world: (N, 3) float32 world ENU points, metres.
            depth_m: (N,) their depth Z in the camera, metres.
            T_world_cam: 4x4 pose of the left camera's optical frame in the world.

        Returns:
            The classification, heights above ground and the plane (None when no ground was found).
        """
        n = len(points_world)
        no_ground = GroundResult(np.zeros(n, bool), np.full(n, np.nan, np.float32), None, True)
        if n == 0 or not np.all(np.isfinite(T_world_cam)):
            return no_ground
        plane, refitted = self._global_plane(points_world, depth_m, T_world_cam)
        if plane is None:
            self.plane = None
            return no_ground
        self.plane = plane
        camera = T_world_cam[:3, 3]
        forward = T_world_cam[:3, 2]
        height, camera_height_m = self._surface.fit(
            points_world,
            depth_m,
            camera,
            float(np.arctan2(forward[1], forward[0])),
            plane.distance_m(points_world) / np.float32(plane.normal_world[2]),
            -plane.normal_world[:2] / plane.normal_world[2],
            self.focal_baseline_px_m,
            self._rng,
        )
        c = self.config
        tolerance = c.base_distance_m + c.disparity_noise_px * depth_m * camera_height_m / max(
            self.focal_baseline_px_m, 1e-6
        )
        is_ground = (height <= tolerance) & (height >= -tolerance - c.below_extra_m)
        return GroundResult(is_ground, height.astype(np.float32), plane, refitted)

"""ObstacleMapper: stereo frame + body pose -> occupancy grid and a voxel-downsampled obstacle point cloud.

Per frame: disparity (:class:`mapping.disparity.StereoMatcher`, fast settings, at the matched resolution)
-> points in the camera frame
(range-limited) -> world frame with ``T_world_body @ T_body_cam0`` -> ground removal
(:class:`mapping.ground.GroundSegmenter`) -> obstacle points between ``min_obstacle_height_m`` above the
ground and ``max_obstacle_above_vehicle_m`` above the vehicle go into the grid as hits, every observed point
ends a free-space ray (with heights: a ray clears only what it passed through, not a canopy above it), and
the near ground points go into the elevation map (:class:`mapping.terrain_map.TerrainMap`) that terrain
following reads.
With ``flight_band_m``, points that near the vehicle's height are obstacles whatever the ground segmentation
says, and are mapped even in a frame without a ground plane (a steep descent where no plane holds).

Degraded modes (nothing is written where nothing trustworthy was seen): a non-finite or non-rigid pose, a
frame with no valid disparity, or a frame where no ground plane can be found (no ground in view, a steeply
tilted vehicle whose camera sees only sky) leave the grid and the cloud unchanged;
:class:`MapUpdate` says why.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

from mapping.calibration import PinholeCamera, StereoRig
from mapping.disparity import DisparityConfig, StereoMatcher
from mapping.errors import EstimationError
from mapping.frames import is_rigid_transform
from mapping.ground import GroundConfig, GroundSegmenter
from mapping.messages import StereoFrame
from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mapping.pointcloud import disparity_to_points, points_to_world
from mapping.terrain_map import TerrainMap, TerrainMapConfig

logger = logging.getLogger(__name__)

# Measured with bench/mapping_speed.py (one core): half resolution, 64 input-pixel disparities (32 matched),
# SGBM 3-way on the grey image (half the time of colour), no left-right check (it doubles the matching cost).
FAST_DISPARITY = DisparityConfig(
    downscale=2, num_disparities=64, lr_check=False, fill_max_gap_px=0, grey=True
)
# The width the flying mapper matches at: at 320x240 full resolution doubles f, so a depth error is reached
# sqrt(2) times farther (0.3 m at 6.2 m instead of 4.4 m: the range the flight resolves free space to) for
# 11 ms more per frame on one core (bench/mapping_speed.py: 14 ms against 3 ms of disparity).
MATCH_WIDTH_PX = 320
MATCH_TIMEOUT_S = 30.0  # the most one frame's matching may take in the mapper's thread


def fast_disparity(image_width_px: int) -> DisparityConfig:
    """The fast matcher for images ``image_width_px`` wide: shrunk by the integer factor (at least 1) that
    matches them about :data:`MATCH_WIDTH_PX` wide, with the same 64 input-pixel disparity range."""
    return FAST_DISPARITY.model_copy(update={"downscale": max(1, round(image_width_px / MATCH_WIDTH_PX))})


class ObstacleMapperConfig(BaseModel):
    """Mapper settings; sub-configs keep their own defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    disparity: DisparityConfig = FAST_DISPARITY
    ground: GroundConfig = GroundConfig()
    occupancy: OccupancyConfig = OccupancyConfig()
    terrain: TerrainMapConfig = TerrainMapConfig()
    max_range_m: float = Field(15.0, gt=0.0)
    min_range_m: float = Field(0.5, gt=0.0)
    min_obstacle_height_m: float = Field(0.3, ge=0.0)
    max_obstacle_above_vehicle_m: float = Field(1.5, ge=0.0)
    max_obstacle_depth_error_m: float | None = Field(
        None, gt=0.0, description="obstacle hits only from points whose expected depth error is below this"
    )
    max_resolved_depth_error_m: float | None = Field(
        None,
        gt=0.0,
        description="free space counts as resolved (an obstacle there would be seen) out to the depth whose "
        "expected error is this; obstacle points between the hit range and it leave their cells unresolved",
    )
    disparity_noise_px: float = Field(0.15, gt=0.0, description="matcher's disparity noise, matched px")
    flight_band_m: float | None = Field(
        None,
        ge=0.0,
        description="points this near the vehicle height are obstacles, ground or not",
    )
    voxel_size_m: float = Field(0.1, gt=0.0)
    max_cloud_points: int = Field(500_000, ge=1000)
    max_points: int = Field(15_000, ge=100, description="disparity pixels are thinned to about this many")


@dataclass(slots=True)
class MapUpdate:
    """What one frame did.

    Attributes:
        applied: whether the grid was updated.
        reason: why not, when not ("" when applied).
        points: valid 3D points in range; ground_points, obstacle_points: their split.
        timings_ms: stage -> milliseconds.
    """

    applied: bool
    reason: str = ""
    points: int = 0
    ground_points: int = 0
    obstacle_points: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)


class ObstacleMapper:
    """Builds the map the planner trusts from stereo frames and poses.

    Args:
        rig: the stereo calibration (cam0 left; rectified).
        config: settings.

    Raises (from :meth:`update`, after a :meth:`prefetch`):
        EstimationError: a frame's matching took over :data:`MATCH_TIMEOUT_S`.
    """

    def __init__(self, rig: StereoRig, config: ObstacleMapperConfig | None = None) -> None:
        self.rig = rig
        self.config = config or ObstacleMapperConfig()
        self.matcher = StereoMatcher(self.config.disparity)
        focal_baseline_px_m = rig.cam0.fx_px / self.config.disparity.downscale * rig.baseline_m  # matched px
        self.ground = GroundSegmenter(self.config.ground, focal_baseline_px_m)
        self.grid = OccupancyGrid(self.config.occupancy)
        self.terrain = TerrainMap(self.config.terrain)
        self.obstacle_range_m = self._range_m(focal_baseline_px_m, self.config.max_obstacle_depth_error_m)
        resolved_m = self._range_m(focal_baseline_px_m, self.config.max_resolved_depth_error_m)
        self.resolved_range_m = max(self.obstacle_range_m, resolved_m)
        self.cloud = o3d.geometry.PointCloud()
        self._pending: list[np.ndarray] = []
        # The matcher's thread (see prefetch), and the frame (t_ns) it is matching with its result.
        self._matcher_thread: ThreadPoolExecutor | None = None
        self._matching: tuple[int, Future] | None = None

    def prefetch(self, frame: StereoFrame) -> None:
        """Starts matching ``frame`` in the mapper's thread (OpenCV's SGBM runs without the GIL), so the
        caller's next work (the estimator's) overlaps it; the next :meth:`update` of this frame takes the
        result. From the first call on, every matching runs in that thread."""
        if self._matcher_thread is None:
            self._matcher_thread = ThreadPoolExecutor(1, thread_name_prefix="stereo-matcher")
        future = self._matcher_thread.submit(self.matcher.compute_native, frame.image_left, frame.image_right)
        self._matching = (int(frame.t_ns), future)

    def _match(self, frame: StereoFrame) -> tuple[np.ndarray, int]:
        if self._matcher_thread is None:
            return self.matcher.compute_native(frame.image_left, frame.image_right)
        if self._matching is None or self._matching[0] != frame.t_ns:
            self.prefetch(frame)  # one matcher, one thread: never two matchings at once
        (_, future), self._matching = self._matching, None
        try:
            return future.result(timeout=MATCH_TIMEOUT_S)
        except FutureTimeout as error:
            raise EstimationError(f"stereo matching took over {MATCH_TIMEOUT_S:g} s on one frame") from error

    def _range_m(self, focal_baseline_px_m: float, max_error_m: float | None) -> float:
        """The farthest depth (m) whose expected depth error is ``max_error_m`` (None: ``max_range_m``).

        Stereo depth error grows as ``Z² σ_d / (f B)``. Past the depth where it exceeds
        ``max_obstacle_depth_error_m`` a point's position along its ray is too loose to place an obstacle
        (measured on simulated frames at 320x240, half-resolution matching: median error 0.15 m at 3-5 m,
        0.5-1 m at 5-9 m, 2-3 m at 11-15 m, biased toward the camera), though its ray still clears free
        space; within ``max_resolved_depth_error_m`` an obstacle is at least seen to be there.
        """
        c = self.config
        if max_error_m is None:
            return c.max_range_m
        limit = np.sqrt(max_error_m * focal_baseline_px_m / c.disparity_noise_px)
        return float(min(c.max_range_m, limit))

    def update(self, frame: StereoFrame, T_world_body: np.ndarray) -> MapUpdate:
        """Adds one frame seen from the body pose ``T_world_body`` (4x4, body FLU in world ENU)."""
        timings: dict[str, float] = {}
        T_world_body = np.asarray(T_world_body, dtype=float)
        if T_world_body.shape != (4, 4) or not is_rigid_transform(T_world_body, atol=1e-3):
            logger.warning("frame t=%d skipped: the pose is not a finite rigid transform", frame.t_ns)
            return MapUpdate(False, "bad pose")
        start = time.perf_counter()
        disparity, scale = self._match(frame)
        timings["disparity"] = 1000 * (time.perf_counter() - start)  # what was left of it, prefetched
        c = self.config
        t0 = time.perf_counter()
        # One point per matched pixel (at the matched resolution), thinned to about max_points.
        height, width = disparity.shape
        thin = max(1, round(float(np.sqrt(height * width / c.max_points))))
        sparse = disparity[thin // 2 :: thin, thin // 2 :: thin] if thin > 1 else disparity
        camera_points = disparity_to_points(
            sparse / thin,
            _sampled(self.rig.cam0, scale, thin, sparse.shape),
            self.rig.baseline_m,
            c.max_range_m,
            c.min_range_m,
        )
        if len(camera_points) == 0:
            return MapUpdate(False, "no valid disparity", timings_ms=timings)
        T_world_cam = T_world_body @ self.rig.cam0.T_body_cam
        points_world = points_to_world(camera_points.points_cam_m, T_world_cam)
        timings["points"] = 1000 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        ground = self.ground.segment(points_world, camera_points.points_cam_m[:, 2], T_world_cam)
        timings["ground"] = 1000 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        # What is at the vehicle's own height is in its way, whether or not a ground plane was found and
        # whatever the plane says (a plane fitted on canopy tops calls the canopy ground).
        band = np.zeros(len(points_world), bool)
        if c.flight_band_m is not None:
            band = np.abs(points_world[:, 2] - T_world_body[2, 3]) <= c.flight_band_m
        if ground.plane is None and not band.any():
            return MapUpdate(False, "no ground plane", len(camera_points), timings_ms=timings)
        if ground.plane is None:
            obstacle, observed = band.copy(), band
        else:
            ceiling = T_world_body[2, 3] + c.max_obstacle_above_vehicle_m
            obstacle = ~ground.is_ground & (ground.height_m >= c.min_obstacle_height_m)
            obstacle &= points_world[:, 2] <= ceiling
            obstacle |= band
            observed = ground.is_ground | obstacle
        depth = camera_points.points_cam_m[:, 2]
        seen_only = obstacle & (depth > self.obstacle_range_m) & (depth <= self.resolved_range_m)
        obstacle &= depth <= self.obstacle_range_m
        self.grid.update(
            T_world_cam[:3, 3],
            points_world[obstacle],
            points_world[observed],
            self.resolved_range_m,
            unresolved_xy_m=points_world[seen_only],
        )
        if ground.plane is not None:
            self.terrain.add(points_world[ground.is_ground], camera_points.points_cam_m[ground.is_ground, 2])
        timings["grid"] = 1000 * (time.perf_counter() - t0)
        if obstacle.any():
            self._pending.append(points_world[obstacle])
        return MapUpdate(
            True,
            "" if ground.plane is not None else "no ground plane: the flight band only",
            len(camera_points),
            int(ground.is_ground.sum()),
            int(obstacle.sum()),
            timings,
        )

    def point_cloud(self) -> o3d.geometry.PointCloud:
        """The obstacle cloud (world ENU), voxel-downsampled with ``voxel_size_m``."""
        if self._pending:
            fresh = o3d.geometry.PointCloud(
                o3d.utility.Vector3dVector(np.concatenate(self._pending).astype(np.float64))
            )
            self.cloud = (self.cloud + fresh).voxel_down_sample(self.config.voxel_size_m)
            self._pending.clear()
            if len(self.cloud.points) > self.config.max_cloud_points:
                self.cloud = self.cloud.random_down_sample(
                    self.config.max_cloud_points / len(self.cloud.points)
                )
        return self.cloud

    def save_ply(self, path: str | Path) -> None:
        """Writes the obstacle cloud as PLY."""
        if not o3d.io.write_point_cloud(str(path), self.point_cloud()):
            raise OSError(f"could not write {path}")


def _sampled(camera: PinholeCamera, scale: float, thin: int, shape: tuple[int, int]) -> PinholeCamera:
    """Intrinsics of an image shrunk ``scale`` times, then sampled every ``thin`` pixels from ``thin // 2``.

    INTER_AREA shrinking maps pixel centres as ``(x + 0.5) / scale - 0.5``. Returns a copy.
    """
    if scale == 1.0 and thin == 1:
        return camera
    offset = thin // 2
    cx = (camera.cx_px + 0.5) / scale - 0.5
    cy = (camera.cy_px + 0.5) / scale - 0.5
    return PinholeCamera(
        shape[1],
        shape[0],
        camera.fx_px / scale / thin,
        camera.fy_px / scale / thin,
        (cx - offset) / thin,
        (cy - offset) / thin,
        camera.distortion,
        camera.T_body_cam,
    )

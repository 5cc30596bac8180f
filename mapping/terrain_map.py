"""A 2D elevation map of the ground seen so far: the terrain height under and ahead of the vehicle.

Terrain following needs the ground height where the vehicle is and a little ahead of it. The camera sees
the ground only from a few metres ahead (at 3 m above the ground, 15 degrees pitched down and 74 degrees of
vertical field of view, from 2.4 m), so one frame's ground plane, extrapolated back under the vehicle, is
off by its tilt error times that distance, and on curved terrain (the bottom of a descent) by the curvature
too. The ground under the vehicle was seen a moment earlier, near, where stereo is precise: this map keeps
it.

Each frame's ground points (classified by :class:`mapping.ground.GroundSegmenter`) within ``max_depth_m`` of
the camera go into square cells as an inverse-variance weighted mean of their z: a disparity error moves a
ground point along its ray, so its height error grows as ``Z·H·σd/(f·B)`` with its depth ``Z``, and the
weight as ``1/Z²``. A cell's total weight is capped at ``max_weight`` (in points at ``reference_depth_m``),
so new observations keep moving it (the estimate's frame drifts slowly). :meth:`height_at` reads a cell, or
the weighted mean of its 3x3 neighbourhood where it holds less than ``min_weight``; NaN where that
neighbourhood holds less too (the ground there was not seen). Memory: at most ``max_cells`` cells; past
that, the farthest from the last update are dropped down to 90 % of it.

Coordinates are world (the estimator's odometry frame) ENU metres; cell (i, j) covers
``[i·res, (i+1)·res) x [j·res, (j+1)·res)``.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class TerrainMapConfig(BaseModel):
    """Elevation map settings (metres; weights in points at ``reference_depth_m``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    resolution_m: float = Field(0.5, gt=0.0)
    max_depth_m: float = Field(6.0, gt=0.0, description="ground points farther from the camera are left out")
    reference_depth_m: float = Field(3.0, gt=0.0, description="a point at this depth weighs 1")
    max_weight: float = Field(200.0, gt=0.0, description="a cell's total weight is capped at this")
    min_weight: float = Field(3.0, gt=0.0, description="a cell with less is read with its neighbours")
    max_cells: int = Field(200_000, ge=100)


class TerrainMap:
    """The ground height per cell, from the ground points of every frame. See the module docstring."""

    def __init__(self, config: TerrainMapConfig | None = None) -> None:
        self.config = config or TerrainMapConfig()
        self._weight: dict[tuple[int, int], float] = {}
        self._height: dict[tuple[int, int], float] = {}
        self._last_xy = np.zeros(2)

    def __len__(self) -> int:
        return len(self._weight)

    def add(self, ground_world_m: np.ndarray, depth_m: np.ndarray) -> None:
        """Adds one frame's ground points.

        Args:
            ground_world_m: (N, 3) ground points, world ENU metres.
            depth_m: (N,) their depth Z in the camera, metres.
        """
        c = self.config
        points = np.asarray(ground_world_m, dtype=np.float64).reshape(-1, 3)
        depth = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        if len(points) != len(depth):
            raise ValueError(f"{len(points)} points but {len(depth)} depths")
        keep = np.all(np.isfinite(points), axis=1) & np.isfinite(depth) & (depth > 0.0)
        keep &= depth <= c.max_depth_m
        if not keep.any():
            return
        points, depth = points[keep], depth[keep]
        weight = (c.reference_depth_m / depth) ** 2
        cells = np.floor(points[:, :2] / c.resolution_m).astype(np.int64)
        # One integer per cell of the frame's bounding box: a 1-D unique is ~10x faster than unique rows.
        lo = cells.min(axis=0)
        columns = int(cells[:, 1].max() - lo[1]) + 1
        unique, inverse = np.unique(
            (cells[:, 0] - lo[0]) * columns + (cells[:, 1] - lo[1]), return_inverse=True
        )
        frame_weight = np.bincount(inverse, weight)
        frame_height = np.bincount(inverse, weight * points[:, 2]) / frame_weight
        rows = zip((unique // columns + lo[0]).tolist(), (unique % columns + lo[1]).tolist(), strict=True)
        for key, w, z in zip(rows, frame_weight, frame_height, strict=True):
            old_w = self._weight.get(key, 0.0)
            total = old_w + w
            self._height[key] = (old_w * self._height.get(key, 0.0) + w * z) / total
            self._weight[key] = min(total, c.max_weight)
        self._last_xy = points[:, :2].mean(axis=0)
        self._evict()

    def height_at(self, x_m: float, y_m: float) -> float:
        """The ground z (m) at world (x, y): its cell's, or its 3x3 neighbourhood's; NaN where not seen."""
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            return float("nan")
        r = self.config.resolution_m
        i, j = int(np.floor(x_m / r)), int(np.floor(y_m / r))
        w = self._weight.get((i, j), 0.0)
        if w >= self.config.min_weight:
            return self._height[(i, j)]
        total, weighted = 0.0, 0.0
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                wn = self._weight.get((i + di, j + dj), 0.0)
                if wn > 0.0:
                    total += wn
                    weighted += wn * self._height[(i + di, j + dj)]
        return weighted / total if total >= self.config.min_weight else float("nan")

    def _evict(self) -> None:
        if len(self._weight) <= self.config.max_cells:
            return
        # Down to 90 % of the limit: a long survey sorts its cells once in many frames, not every frame.
        excess = len(self._weight) - int(0.9 * self.config.max_cells)
        keys = list(self._weight)
        centres = (np.array(keys, dtype=float) + 0.5) * self.config.resolution_m
        distance = np.hypot(*(centres - self._last_xy).T)
        for index in np.argsort(-distance)[:excess]:
            del self._weight[keys[index]], self._height[keys[index]]

"""World-frame 2D occupancy grid with log-odds updates, stored in tiles so memory stays bounded.

* Hits: a cell that receives at least ``min_points_per_cell`` obstacle points in one frame (the seed's
  point-count threshold, which rejects stray stereo mismatches) gets ``log_odds_hit``.
* Free space: every cell crossed by a ray from the camera to an observed point (ground or obstacle) and not
  hit this frame gets ``log_odds_miss``, so moved or false obstacles clear over a few frames.
* Overhangs (2.5D): given heights (points and origin with z), each cell also keeps the lowest world z of the
  obstacle points that hit it since it was last seen free, and a ray clears it only where the ray passes no
  lower than that (less ``free_ray_height_tolerance_m``). A ray to the ground beyond a tree passes under
  its canopy: in a flat grid it would erase the canopy that the vehicle flies into; here it erases only what
  it crossed (a trunk, a ghost at the ray's height). A cell's ray height is that of the ray to the farthest
  end in its bearing bin.
* A cell is an obstacle when its log-odds reach ``log_odds_occupied``; unknown cells have log-odds 0. A
  planner flying at a given height asks at that height (:meth:`obstacle_window`): a cell whose lowest
  obstacle z lies above it blocks only as far as the sphere of ``vehicle_radius_m`` round the flight
  level reaches it, and a canopy higher than the radius is flown under.
* Memory: tiles of ``tile_cells`` x ``tile_cells`` float32; when more than ``max_tiles`` exist, the tiles
  farthest from the last update are dropped (a rolling neighbourhood over long surveys).
* Planner queries (:meth:`is_free`, :meth:`distance_to_obstacle`, :meth:`ray_cast`) see obstacles inflated by
  ``vehicle_radius_m``.

Coordinates are world ENU metres; cell (i, j) covers ``[i·res, (i+1)·res) x [j·res, (j+1)·res)``.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

logger = logging.getLogger(__name__)


def cast_rays(
    mask: np.ndarray,
    corner_xy_m: np.ndarray,
    resolution_m: float,
    x_m: float,
    y_m: float,
    headings_rad: np.ndarray,
    max_range_m: float,
    exit: bool = False,
) -> np.ndarray:
    """Ray casts on a boolean raster (rows = y, cols = x; cells outside it are free).

    Rays are sampled every half cell, so a blocked cell is never stepped over. With ``exit`` the distance
    is to the first FREE sample instead (the way out for a vehicle that finds itself inside an inflation).
    """
    headings = np.asarray(headings_rad, dtype=float).reshape(-1)
    steps = np.arange(0.0, max_range_m + 1e-9, 0.5 * resolution_m)
    xs = x_m + np.cos(headings)[:, None] * steps[None, :]
    ys = y_m + np.sin(headings)[:, None] * steps[None, :]
    cols = np.floor((xs - corner_xy_m[0]) / resolution_m).astype(np.int64)
    rows = np.floor((ys - corner_xy_m[1]) / resolution_m).astype(np.int64)
    inside = (rows >= 0) & (rows < mask.shape[0]) & (cols >= 0) & (cols < mask.shape[1])
    blocked = np.zeros(xs.shape, bool)
    blocked[inside] = mask[rows[inside], cols[inside]]
    if exit:
        blocked = ~blocked
    any_hit = blocked.any(axis=1)
    first = np.argmax(blocked, axis=1)
    return np.where(any_hit, steps[first], max_range_m)


class OccupancyConfig(BaseModel):
    """Grid settings (metres, log-odds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    resolution_m: float = Field(0.25, gt=0.0)
    tile_cells: int = Field(64, ge=8, le=1024)
    max_tiles: int = Field(400, ge=1)
    min_points_per_cell: int = Field(3, ge=1)
    log_odds_hit: float = Field(0.85, gt=0.0)
    log_odds_miss: float = Field(0.4, gt=0.0)
    log_odds_min: float = -2.0
    log_odds_max: float = 3.5
    log_odds_occupied: float = Field(0.8, gt=0.0)
    log_odds_free: float = Field(-0.3, lt=0.0)
    vehicle_radius_m: float = Field(0.3, ge=0.0)
    free_bearing_bin_deg: float = Field(0.5, gt=0.0, le=10.0)
    free_ray_height_tolerance_m: float = Field(0.3, ge=0.0)


_KEY_OFFSET = 1 << 30  # cells within +-2^30 of the origin (+-268,000 km at 0.25 m)


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    return (cells[:, 0] + _KEY_OFFSET) * (1 << 31) + (cells[:, 1] + _KEY_OFFSET)


def _finite_rows(points) -> np.ndarray:
    """(N, 2) or (N, 3) float rows without NaN or inf; any other input as (N, 2)."""
    array = np.asarray(points, dtype=np.float64)
    array = (
        array.reshape(-1, array.shape[-1])
        if array.ndim == 2 and array.shape[-1] in (2, 3)
        else array.reshape(-1, 2)
    )
    return array[np.all(np.isfinite(array), axis=1)]


def _keys_to_cells(keys: np.ndarray) -> np.ndarray:
    return np.stack([keys // (1 << 31) - _KEY_OFFSET, keys % (1 << 31) - _KEY_OFFSET], axis=1)


class OccupancyGrid:
    """Tiled log-odds grid. See the module docstring for the update rule."""

    def __init__(self, config: OccupancyConfig | None = None) -> None:
        self.config = config or OccupancyConfig()
        self._tiles: dict[tuple[int, int], np.ndarray] = {}
        self._low: dict[tuple[int, int], np.ndarray] = {}  # lowest obstacle z per cell (inf: none)
        # 1 where a ray has passed within the resolved range (update's resolved_range_m) of its camera
        self._resolved: dict[tuple[int, int], np.ndarray] = {}
        self._last_centre = np.zeros(2)
        self._rng = np.random.default_rng(0)
        self.updates = 0

    # ---------------------------------------------------------------------------------------- indexing
    def _cells(self, xy: np.ndarray) -> np.ndarray:
        return np.floor(np.asarray(xy, dtype=np.float64) / self.config.resolution_m).astype(np.int64)

    def _tile(self, key: tuple[int, int], create: bool) -> np.ndarray | None:
        tile = self._tiles.get(key)
        if tile is None and create:
            n = self.config.tile_cells
            tile = self._tiles[key] = np.zeros((n, n), np.float32)
        return tile

    def _low_tile(self, key: tuple[int, int]) -> np.ndarray:
        tile = self._low.get(key)
        if tile is None:
            n = self.config.tile_cells
            tile = self._low[key] = np.full((n, n), np.inf, np.float32)
        return tile

    def _cell_groups(self, cells: np.ndarray):
        """(tile key, indices into ``cells``, their tile columns and rows) per tile of (K, 2) cells."""
        n = self.config.tile_cells
        keys = np.floor_divide(cells, n)
        local = cells - keys * n
        for key in {(int(a), int(b)) for a, b in keys}:
            rows = np.flatnonzero((keys[:, 0] == key[0]) & (keys[:, 1] == key[1]))
            yield key, rows, local[rows, 0], local[rows, 1]

    def _lower(self, cells: np.ndarray, z: np.ndarray) -> None:
        """Lowers the kept obstacle height of each listed (unique) cell (K, 2) to ``z`` (K,) where lower."""
        for key, rows, ix, iy in self._cell_groups(cells):
            tile = self._low_tile(key)
            tile[iy, ix] = np.minimum(tile[iy, ix], z[rows])

    def _add(self, cells: np.ndarray, delta: float) -> None:
        """Adds ``delta`` to each listed (unique) cell (K, 2), creating tiles as needed, with clamping."""
        if len(cells) == 0:
            return
        n = self.config.tile_cells
        keys = np.floor_divide(cells, n)
        local = cells - keys * n
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        keys, local = keys[order], local[order]
        split = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
        for group_keys, group_local in zip(np.split(keys, split), np.split(local, split), strict=True):
            tile = self._tile((int(group_keys[0, 0]), int(group_keys[0, 1])), create=True)
            ix, iy = group_local[:, 0], group_local[:, 1]
            tile[iy, ix] = np.clip(tile[iy, ix] + delta, self.config.log_odds_min, self.config.log_odds_max)

    def log_odds_at(self, x_m, y_m) -> np.ndarray:
        """Log-odds at world points (scalars or arrays), 0 where never observed."""
        cells = self._cells(np.stack(np.broadcast_arrays(x_m, y_m), axis=-1).reshape(-1, 2))
        n = self.config.tile_cells
        keys = np.floor_divide(cells, n)
        out = np.zeros(len(cells), np.float32)
        for k, (key, cell) in enumerate(zip(map(tuple, keys), cells - keys * n, strict=True)):
            tile = self._tiles.get((int(key[0]), int(key[1])))
            if tile is not None:
                out[k] = tile[cell[1], cell[0]]
        return out.reshape(np.shape(np.broadcast_arrays(x_m, y_m)[0]))

    # ------------------------------------------------------------------------------------------ update
    def update(
        self,
        origin_world_m: np.ndarray,
        obstacle_xy_m: np.ndarray,
        free_end_xy_m: np.ndarray,
        resolved_range_m: float | None = None,
        unresolved_xy_m: np.ndarray | None = None,
    ) -> None:
        """One frame's evidence.

        Args:
            origin_world_m: (2,) or (3,) camera position, metres (z is used with points that have z).
            obstacle_xy_m: (N, 2) world x, y of obstacle points (ground removed, inside the height band), or
                (N, 3) with their world z: the cells then keep their lowest obstacle z (overhangs).
            free_end_xy_m: (M, 2) world x, y of every observed point (ground and obstacle): the rays from the
                origin to them are free space up to the cell before their end; (M, 3) with z (and a 3D
                origin) clears a cell only where the ray passes no lower than its kept obstacle z.
            resolved_range_m: the cells those rays clear within this horizontal distance of the origin are
                also marked resolved (:meth:`unseen_window`): the depth within which an obstacle in view
                would have been seen (the mapper's resolved range).
            unresolved_xy_m: (K, 2+) world x, y of points seen to be obstacles but too far to place: their
                cells are not resolved, and lose a resolution they had (something is there now).
        """
        origin_full = np.asarray(origin_world_m, dtype=np.float64).reshape(-1)
        origin = origin_full[:2]
        if not np.all(np.isfinite(origin)):
            logger.warning("occupancy update skipped: non-finite origin")
            return
        c = self.config
        obstacle = _finite_rows(obstacle_xy_m)
        ends = _finite_rows(free_end_xy_m)
        with_z = origin_full.size >= 3 and np.isfinite(origin_full[2]) and ends.shape[1] >= 3
        hit_cells = np.zeros((0, 2), np.int64)
        if len(obstacle):
            keys, inverse, counts = np.unique(
                _cell_keys(self._cells(obstacle[:, :2])), return_inverse=True, return_counts=True
            )
            good = counts >= c.min_points_per_cell
            hit_cells = _keys_to_cells(keys[good])
            if obstacle.shape[1] >= 3:
                low = np.full(len(keys), np.inf)
                np.minimum.at(low, inverse.reshape(-1), obstacle[:, 2])
                self._lower(hit_cells, low[good].astype(np.float32))
        if len(ends):
            lo, free = self._free_mask(origin, ends[:, :2])
            if len(hit_cells):
                # Cells hit this frame are not cleared by rays passing through them.
                local = hit_cells - lo
                inside = (local[:, 0] >= 0) & (local[:, 0] < free.shape[1])
                inside &= (local[:, 1] >= 0) & (local[:, 1] < free.shape[0])
                free[local[inside, 1], local[inside, 0]] = 0
            free = free.astype(bool)
            if with_z and self._low:
                # Only cells with a kept obstacle height need the ray's height there.
                low = self._low_window(lo, free.shape)
                rows, cols = np.nonzero(free & np.isfinite(low))
                if rows.size:
                    cells = np.stack([lo[0] + cols, lo[1] + rows], axis=1)
                    under = self._ray_heights(origin_full[:3], ends, cells) < (
                        low[rows, cols] - c.free_ray_height_tolerance_m
                    )
                    free[rows[under], cols[under]] = False
            self._add_mask(lo, free, -c.log_odds_miss)
            if self._low:
                self._forget_low(lo, free)
            if resolved_range_m is not None:
                self.mark_resolved(lo, free & self._within(lo, free.shape, origin, resolved_range_m))
        unresolved = _finite_rows(unresolved_xy_m) if unresolved_xy_m is not None else np.zeros((0, 2))
        if len(unresolved):
            self._unresolve(np.unique(self._cells(unresolved[:, :2]), axis=0))
        self._add(hit_cells, c.log_odds_hit)
        self._last_centre = origin
        self.updates += 1
        self._evict()

    def _bearing_bins(self, vectors: np.ndarray) -> tuple[np.ndarray, int]:
        """Bearing bin (``free_bearing_bin_deg`` wide) of each (x, y) vector, and the number of bins."""
        bins = int(np.ceil(360.0 / self.config.free_bearing_bin_deg))
        bearing = np.floor((np.arctan2(vectors[:, 1], vectors[:, 0]) + np.pi) / (2 * np.pi) * bins)
        return np.clip(bearing.astype(int), 0, bins - 1), bins

    def _ray_heights(self, origin: np.ndarray, ends: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """World z (K,) at the centres of ``cells`` (K, 2) of the ray to the farthest end in their bin.

        Args:
            origin: (3,) camera position; ends: (M, 3) observed points, world ENU metres.
        """
        lengths = np.hypot(*(ends[:, :2] - origin[:2]).T)
        bearing, bins = self._bearing_bins(ends[:, :2] - origin[:2])
        order = np.lexsort((lengths, bearing))
        last = order[np.r_[bearing[order][1:] != bearing[order][:-1], True]]
        far_length, far_z = np.zeros(bins), np.full(bins, origin[2])
        far_length[bearing[last]], far_z[bearing[last]] = lengths[last], ends[last, 2]
        offsets = (cells + 0.5) * self.config.resolution_m - origin[:2]
        cell_bin, _ = self._bearing_bins(offsets)
        along = np.clip(np.hypot(*offsets.T) / np.maximum(far_length[cell_bin], 1e-9), 0.0, 1.0)
        return origin[2] + (far_z[cell_bin] - origin[2]) * along

    def _free_mask(self, origin: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cells swept by the rays origin -> ends, stopping one cell short of each end.

        The rays are binned by bearing (``free_bearing_bin_deg``); each bin keeps its farthest end and the
        fan of those is rasterised with ``cv2.fillPoly`` (bins without an end close the fan at the origin).

        Returns:
            (lo, mask): the cell index of the mask's (0, 0) corner and a uint8 (rows = y, cols = x) mask.
        """
        c = self.config
        r = c.resolution_m
        vectors = ends - origin
        lengths = np.hypot(vectors[:, 0], vectors[:, 1])
        bearing, bins = self._bearing_bins(vectors)
        reach = np.zeros(bins)
        np.maximum.at(reach, bearing, lengths - r)
        reach = np.maximum(reach, 0.0)
        angles = (np.arange(bins) + 0.5) / bins * 2 * np.pi - np.pi
        radius = float(reach.max()) + 2 * r
        lo = self._cells(origin - radius)
        hi = self._cells(origin + radius) + 1
        mask = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
        if radius <= 2 * r:
            return lo, mask
        # Vertices in mask pixel coordinates (x = column, y = row), in 1/16 px for sub-cell accuracy: two
        # per used bin (its angular edges at its reach); a run of unused bins closes the fan at the origin.
        origin_px = (origin / r - lo) * 16.0
        used = reach > 0
        half = 0.5 / bins * 2 * np.pi
        edges = np.stack([angles - half, angles + half], axis=1)  # (bins, 2)
        tips = origin_px + (16.0 * reach / r)[:, None, None] * np.stack([np.cos(edges), np.sin(edges)], -1)
        # Each unused bin that follows a used one contributes the origin once.
        closes = ~used & np.concatenate([[False], used[:-1]])
        slots = np.where(used, 2, closes.astype(int))
        vertices = np.empty((1 + int(slots.sum()), 2))
        vertices[0] = origin_px
        start = 1 + np.concatenate([[0], np.cumsum(slots)[:-1]])
        vertices[start[used]] = tips[used, 0]
        vertices[start[used] + 1] = tips[used, 1]
        vertices[start[closes]] = origin_px
        count = len(vertices)
        polygon = np.rint(vertices[:count]).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [polygon], 1, lineType=cv2.LINE_8, shift=4)
        return lo, mask

    def _tile_parts(self, lo: np.ndarray, shape: tuple[int, int]):
        """(tile key, slices into a (rows, cols) array whose (0, 0) cell is ``lo``, slices into the tile)."""
        n = self.config.tile_cells
        hi = lo + np.array([shape[1], shape[0]])
        for kx in range(int(lo[0]) // n, int(hi[0] - 1) // n + 1):
            for ky in range(int(lo[1]) // n, int(hi[1] - 1) // n + 1):
                x0, y0 = max(kx * n, lo[0]), max(ky * n, lo[1])
                x1, y1 = min((kx + 1) * n, hi[0]), min((ky + 1) * n, hi[1])
                if x1 > x0 and y1 > y0:
                    yield (
                        (kx, ky),
                        (slice(y0 - lo[1], y1 - lo[1]), slice(x0 - lo[0], x1 - lo[0])),
                        (slice(y0 - ky * n, y1 - ky * n), slice(x0 - kx * n, x1 - kx * n)),
                    )

    def _add_mask(self, lo: np.ndarray, mask: np.ndarray, delta: float) -> None:
        """Adds ``delta`` to every cell where ``mask`` is true; ``lo`` is the mask's corner cell."""
        if not mask.any():
            return
        for key, part_index, tile_index in self._tile_parts(lo, mask.shape):
            part = mask[part_index]
            if not part.any():
                continue
            view = self._tile(key, create=True)[tile_index]
            view[part] = np.clip(view[part] + delta, self.config.log_odds_min, self.config.log_odds_max)

    def _within(
        self, lo: np.ndarray, shape: tuple[int, int], origin: np.ndarray, range_m: float
    ) -> np.ndarray:
        """The cells of a (rows, cols) region with corner cell ``lo`` whose centres lie within ``range_m``."""
        r = self.config.resolution_m
        xs = (lo[0] + np.arange(shape[1]) + 0.5) * r - origin[0]
        ys = (lo[1] + np.arange(shape[0]) + 0.5) * r - origin[1]
        return ys[:, None] ** 2 + xs[None, :] ** 2 <= range_m * range_m

    def mark_resolved(self, lo: np.ndarray, mask: np.ndarray) -> None:
        """Marks the cells where ``mask`` (rows, cols; corner cell ``lo``) is true as resolved: seen from
        close enough that an obstacle there would be in the map (see :meth:`unseen_window`)."""
        n = self.config.tile_cells
        for key, part_index, tile_index in self._tile_parts(np.asarray(lo), mask.shape):
            part = mask[part_index]
            if part.any():
                tile = self._resolved.get(key)
                if tile is None:
                    tile = self._resolved[key] = np.zeros((n, n), np.float32)
                tile[tile_index][part] = 1.0

    def _unresolve(self, cells: np.ndarray) -> None:
        """Clears the resolved mark of each listed cell (K, 2)."""
        for key, _, ix, iy in self._cell_groups(cells):
            tile = self._resolved.get(key)
            if tile is not None:
                tile[iy, ix] = 0.0

    def _gather(self, store: dict, lo: np.ndarray, shape: tuple[int, int], fill: float) -> np.ndarray:
        """A (rows, cols) region with corner cell ``lo`` copied out of tiles ``store`` (``fill``: none)."""
        out = np.full(shape, fill, np.float32)
        for key, part_index, tile_index in self._tile_parts(lo, shape):
            tile = store.get(key)
            if tile is not None:
                out[part_index] = tile[tile_index]
        return out

    def _low_window(self, lo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """The kept lowest obstacle z over a (rows, cols) region with corner cell ``lo`` (inf: none)."""
        return self._gather(self._low, lo, shape, np.inf)

    def _forget_low(self, lo: np.ndarray, mask: np.ndarray) -> None:
        """Cells of ``mask`` that are no longer obstacles forget their kept height (a new hit sets it)."""
        for key, part_index, tile_index in self._tile_parts(lo, mask.shape):
            low, tile = self._low.get(key), self._tiles.get(key)
            if low is None or tile is None:
                continue
            cleared = mask[part_index] & (tile[tile_index] < self.config.log_odds_occupied)
            low[tile_index][cleared] = np.inf

    def _evict(self) -> None:
        excess = len(self._tiles) - self.config.max_tiles
        if excess <= 0:
            return
        size = self.config.tile_cells * self.config.resolution_m
        keys = list(self._tiles)
        centres = (np.array(keys, dtype=float) + 0.5) * size
        distance = np.hypot(*(centres - self._last_centre).T)
        for index in np.argsort(-distance)[:excess]:
            del self._tiles[keys[index]]
            self._low.pop(keys[index], None)
            self._resolved.pop(keys[index], None)

    # ---------------------------------------------------------------------------------------- raster
    @property
    def tile_count(self) -> int:
        return len(self._tiles)

    def to_array(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole known map as one array.

        Returns:
            (log_odds, origin_xy_m): float32 (ny, nx) log-odds with row j = y, column i = x (0 = unknown), and
            the world x, y of cell (0, 0)'s corner. An empty grid gives a (0, 0) array.
        """
        if not self._tiles:
            return np.zeros((0, 0), np.float32), np.zeros(2)
        n = self.config.tile_cells
        keys = np.array(list(self._tiles))
        lo = keys.min(axis=0)
        hi = keys.max(axis=0) + 1
        out = np.zeros(((hi[1] - lo[1]) * n, (hi[0] - lo[0]) * n), np.float32)
        for (kx, ky), tile in self._tiles.items():
            out[(ky - lo[1]) * n : (ky - lo[1] + 1) * n, (kx - lo[0]) * n : (kx - lo[0] + 1) * n] = tile
        return out, lo.astype(float) * n * self.config.resolution_m

    def occupied_mask(self, log_odds: np.ndarray) -> np.ndarray:
        return log_odds >= self.config.log_odds_occupied

    def inflated_mask(self, log_odds: np.ndarray) -> np.ndarray:
        """Obstacle cells dilated by the vehicle radius (a disc)."""
        return self._inflate(self.occupied_mask(log_odds))

    def _inflate(self, occupied: np.ndarray) -> np.ndarray:
        return cv2.dilate(occupied.astype(np.uint8), self._kernel).astype(bool)

    @functools.cached_property
    def _kernel_levels(self) -> list[tuple[int, np.ndarray]]:
        """(m, the cells whose centres lie within sqrt(m) cells of a cell's centre) for every squared
        offset m = i² + j² up to the vehicle radius: the distinct discs a sphere section can block."""
        reach = self.config.vehicle_radius_m / self.config.resolution_m
        n = int(np.floor(reach + 1e-9))
        offsets = np.arange(-n, n + 1)
        squared = np.add.outer(offsets**2, offsets**2)
        levels = sorted({int(m) for m in squared.ravel() if m <= reach**2 + 1e-9})
        return [(m, (squared <= m).astype(np.uint8)) for m in levels]

    @functools.cached_property
    def _kernel(self) -> np.ndarray:
        """The cells whose centres lie within ``vehicle_radius_m`` of a cell's centre (the rule of a raster).

        Not OpenCV's ellipse of ceil(radius / resolution) cells: with 0.6 m on 0.25 m cells, round a densely
        hit obstacle surface, that blocked points up to 1.0 m from the surface (median) where the true map at
        0.6 m leaves waypoints open. With this disc the band reaches 0.82 m and a free point is at least
        0.5 m clear (trunks of 0.15-2 m at random offsets to the cells; a test checks it).
        """
        return self._kernel_levels[-1][1]

    def save_npz(self, path: str | Path) -> None:
        """Writes ``log_odds``, ``origin_xy_m`` and ``resolution_m`` to a .npz file."""
        log_odds, origin = self.to_array()
        np.savez_compressed(
            path, log_odds=log_odds, origin_xy_m=origin, resolution_m=self.config.resolution_m
        )

    def save_png(self, path: str | Path) -> None:
        """A picture for a person: white free, black obstacle, grey unknown, red the inflation; north up."""
        log_odds, _ = self.to_array()
        image = np.full((*log_odds.shape, 3), 128, np.uint8)
        image[log_odds <= self.config.log_odds_free] = 255
        image[self.inflated_mask(log_odds) & ~self.occupied_mask(log_odds)] = (80, 80, 255)
        image[self.occupied_mask(log_odds)] = 0
        if not cv2.imwrite(str(path), image[::-1]):
            raise OSError(f"could not write {path}")

    # ---------------------------------------------------------------------------------------- queries
    def _window_cells(self, x_m: float, y_m: float, radius_m: float) -> tuple[np.ndarray, tuple[int, int]]:
        """Corner cell and (rows, cols) shape of the square around (x, y), with the inflation margin."""
        margin = radius_m + self.config.vehicle_radius_m + self.config.resolution_m
        lo = self._cells([x_m - margin, y_m - margin])
        hi = self._cells([x_m + margin, y_m + margin]) + 1
        return lo, (int(hi[1] - lo[1]), int(hi[0] - lo[0]))

    def _window(self, x_m: float, y_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Log-odds of the square around (x, y) (0 where unknown) and the world x, y of its corner."""
        lo, shape = self._window_cells(x_m, y_m, radius_m)
        return self._gather(self._tiles, lo, shape, 0.0), lo.astype(float) * self.config.resolution_m

    def obstacle_window(
        self, x_m: float, y_m: float, radius_m: float, flight_z_m: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The inflated obstacle mask of the square around (x, y) and the world x, y of its corner.

        Args:
            x_m, y_m: centre, world ENU metres; radius_m: half the side (the inflation margin is added).
            flight_z_m: the vehicle's world z, metres. The mask is then the sphere of ``vehicle_radius_m``
                round the flight level: a cell whose kept lowest obstacle z lies ``dz`` above it (the
                underside of a canopy) blocks the smallest of the raster's discs (cells whose centres lie
                within a radius) that covers ``sqrt(r² - dz²)``, one more than ``r`` above is left out
                (canopy flown under), and one reaching down to the flight level or lower blocks the full
                radius, as does every cell mapped without heights. None: every occupied cell blocks the
                full radius.
        """
        lo, shape = self._window_cells(x_m, y_m, radius_m)
        corner = lo.astype(float) * self.config.resolution_m
        occupied = self.occupied_mask(self._gather(self._tiles, lo, shape, 0.0))
        if flight_z_m is None or not self._low or not occupied.any():
            return self._inflate(occupied), corner
        above = self._low_window(lo, shape) - np.float32(flight_z_m)
        above[~np.isfinite(above)] = 0.0  # no kept height: at the flight level
        # Squared horizontal reach of each cell's sphere section, in cells squared (negative: none).
        reach = (self.config.vehicle_radius_m**2 - np.maximum(above, 0.0) ** 2) / self.config.resolution_m**2
        reach[~occupied] = -1.0
        # Each cell gets the smallest of the raster's discs that covers its section (the full disc at most).
        levels = self._kernel_levels
        index = np.minimum(np.searchsorted([m for m, _ in levels], reach - 1e-6), len(levels) - 1)
        index[reach < -1e-6] = -1
        out = np.zeros(shape, bool)
        for k, (_, kernel) in enumerate(levels):
            cells = index == k
            if cells.any():
                out |= cv2.dilate(cells.astype(np.uint8), kernel).astype(bool)
        return out, corner

    def unseen_window(self, x_m: float, y_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The cells of the square around (x, y) not resolved (no ray of an update's ``resolved_range_m``
        has cleared them, :meth:`mark_resolved`) nor occupied, outside the inflation of every occupied cell
        and without a kept obstacle height, and the world x, y of its corner: where stereo gave rays that
        ended short (a trunk the shadow behind it, the ground beyond a crest), only from too far for an
        obstacle there to be mapped (a canopy at the flight level over ground seen beneath it from 10 m), or
        nothing at all. Left out: the undecided cells at the edge of a mapped obstacle (its inflation
        already keeps the vehicle from them) and those whose hits were placed at a height (canopy over the
        vehicle: the obstacle window judges those by their height)."""
        lo, shape = self._window_cells(x_m, y_m, radius_m)
        unseen = self._gather(self._resolved, lo, shape, 0.0) == 0.0
        if unseen.any():  # the inflation holds the occupied cells themselves
            unseen &= ~self.inflated_mask(self._gather(self._tiles, lo, shape, 0.0))
        if unseen.any() and self._low:
            unseen &= ~np.isfinite(self._low_window(lo, shape))
        return unseen, lo.astype(float) * self.config.resolution_m

    def is_free(self, x_m: float, y_m: float, unknown_is_free: bool = False) -> bool:
        """True when (x, y) is observed free (or unknown, if allowed) and outside every inflated obstacle."""
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            return False
        window, corner = self._window(x_m, y_m, 0.0)
        r = self.config.resolution_m
        row, col = int((y_m - corner[1]) // r), int((x_m - corner[0]) // r)
        if self.inflated_mask(window)[row, col]:
            return False
        log_odds = float(window[row, col])
        return log_odds <= self.config.log_odds_free or (
            unknown_is_free and log_odds < self.config.log_odds_occupied
        )

    def distance_to_obstacle(self, x_m: float, y_m: float, max_distance_m: float = 20.0) -> float:
        """Distance (m) from (x, y) to the nearest obstacle cell centre (not inflated); inf beyond limit."""
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            return float("nan")
        window, corner = self._window(x_m, y_m, max_distance_m)
        rows, cols = np.nonzero(self.occupied_mask(window))
        if rows.size == 0:
            return float("inf")
        r = self.config.resolution_m
        centres_x = corner[0] + (cols + 0.5) * r
        centres_y = corner[1] + (rows + 0.5) * r
        distance = float(np.min(np.hypot(centres_x - x_m, centres_y - y_m)))
        return distance if distance <= max_distance_m else float("inf")

    def ray_cast(self, x_m: float, y_m: float, heading_rad: float, max_range_m: float) -> float:
        """Free distance (m) along a heading (ENU, CCW from east) to an inflated obstacle, or max_range_m."""
        if not all(np.isfinite([x_m, y_m, heading_rad, max_range_m])):
            return 0.0
        window, corner = self._window(x_m, y_m, max_range_m)
        mask = self.inflated_mask(window)
        r = self.config.resolution_m
        return float(cast_rays(mask, corner, r, x_m, y_m, np.array([heading_rad]), max_range_m)[0])

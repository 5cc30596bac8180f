"""What the local planners see: range scans (ray casts) on an inflated obstacle mask, in world ENU metres.

Two views share one vectorised ray caster (:func:`mapping.occupancy.cast_rays`):

* :class:`GridView` wraps the estimated :class:`mapping.occupancy.OccupancyGrid` (the map the drone flies on):
  each scan extracts the square window around the vehicle once (at the vehicle's height: canopy above it
  left out), inflates it by the grid's ``vehicle_radius_m`` and casts all rays at once. Unknown cells count
  as free for the planners' paths (the forward camera maps what lies ahead as the vehicle turns towards
  it; the follower slows down when it does not look where it goes); :meth:`GridView.seen_range` says how
  far the map has seen along a heading, which bounds the speed
  (:func:`mission.onboard.planning.seen_speed_limit`).
* :class:`MaskView` wraps a boolean obstacle raster (already inflated): the true map for A* and the tests.

A scan returns, per heading, the free distance from (x, y) to the first blocked cell, capped at the range.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from mapping.occupancy import OccupancyGrid, cast_rays


class MapView(Protocol):
    """Anything a planner can scan."""

    def scan(self, x_m: float, y_m: float, headings_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        """Free distance (m) along each ENU heading (CCW from east), capped at ``max_range_m``."""
        ...

    def blocked(self, x_m: float, y_m: float) -> bool:
        """True when (x, y) lies in an (inflated) obstacle."""
        ...

    def exit_distances(
        self, x_m: float, y_m: float, headings_rad: np.ndarray, max_range_m: float
    ) -> np.ndarray:
        """Distance (m) along each heading to the first free point (0 where (x, y) is free)."""
        ...


class MaskView:
    """A fixed inflated obstacle raster.

    Args:
        mask: bool (ny, nx), row j = y, column i = x, True = blocked (obstacles already inflated).
        corner_xy_m: world x, y of cell (0, 0)'s corner.
        resolution_m: cell side, metres.
    """

    def __init__(self, mask: np.ndarray, corner_xy_m, resolution_m: float) -> None:
        self.mask = np.asarray(mask, dtype=bool)
        self.corner_xy_m = np.asarray(corner_xy_m, dtype=float)
        self.resolution_m = float(resolution_m)

    @classmethod
    def from_discs(
        cls,
        centres_xy_m: np.ndarray,
        radii_m: np.ndarray,
        inflation_m: float,
        bounds_xy_m: tuple[float, float, float, float],
        resolution_m: float = 0.1,
    ) -> MaskView:
        """Raster of circular obstacles (e.g. trunks), each grown by ``inflation_m``.

        Args:
            centres_xy_m: (N, 2) disc centres, ENU metres.
            radii_m: (N,) radii, metres.
            inflation_m: added to every radius (vehicle radius + margin).
            bounds_xy_m: (xmin, xmax, ymin, ymax) of the raster.
            resolution_m: cell side.
        """
        xmin, xmax, ymin, ymax = bounds_xy_m
        nx = int(np.ceil((xmax - xmin) / resolution_m))
        ny = int(np.ceil((ymax - ymin) / resolution_m))
        xs = xmin + (np.arange(nx) + 0.5) * resolution_m
        ys = ymin + (np.arange(ny) + 0.5) * resolution_m
        mask = np.zeros((ny, nx), bool)
        for (cx, cy), radius in zip(np.reshape(centres_xy_m, (-1, 2)), np.reshape(radii_m, -1), strict=True):
            reach = radius + inflation_m
            i0, i1 = np.searchsorted(xs, [cx - reach, cx + reach])
            j0, j1 = np.searchsorted(ys, [cy - reach, cy + reach])
            if i1 <= i0 or j1 <= j0:
                continue
            dx = xs[i0:i1][None, :] - cx
            dy = ys[j0:j1][:, None] - cy
            mask[j0:j1, i0:i1] |= dx**2 + dy**2 <= reach**2
        return cls(mask, (xmin, ymin), resolution_m)

    def scan(self, x_m: float, y_m: float, headings_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        return cast_rays(self.mask, self.corner_xy_m, self.resolution_m, x_m, y_m, headings_rad, max_range_m)

    def exit_distances(self, x_m, y_m, headings_rad, max_range_m) -> np.ndarray:
        return cast_rays(
            self.mask, self.corner_xy_m, self.resolution_m, x_m, y_m, headings_rad, max_range_m, exit=True
        )

    def blocked(self, x_m: float, y_m: float) -> bool:
        col = int(np.floor((x_m - self.corner_xy_m[0]) / self.resolution_m))
        row = int(np.floor((y_m - self.corner_xy_m[1]) / self.resolution_m))
        if 0 <= row < self.mask.shape[0] and 0 <= col < self.mask.shape[1]:
            return bool(self.mask[row, col])
        return False


class GridView:
    """The estimated occupancy grid as a planner view (obstacles inflated by the grid's vehicle radius).

    The view is taken at the vehicle's height: once :meth:`set_vehicle_z` has been called, the obstacles
    are grown by the sphere of the inflation radius round the flight level, the envelope the A* reference
    uses (:meth:`mapping.occupancy.OccupancyGrid.obstacle_window`): a canopy whose lowest point lies ``dz``
    above the vehicle blocks ``sqrt(r² - dz²)`` round it, one more than ``r`` above (canopy it passes
    under) is not an obstacle. The height is the current one, so a canopy down a slope that blocks the
    vehicle's height at the top of the slope is passable once the vehicle has descended under it, and one
    it climbs toward appears as it climbs.
    """

    def __init__(self, grid: OccupancyGrid) -> None:
        self.grid = grid
        self.flight_z_m: float | None = None

    def set_vehicle_z(self, z_m: float | None) -> None:
        """The vehicle's world z (m, ENU), or None to see every occupied cell whatever its height."""
        self.flight_z_m = float(z_m) if z_m is not None and np.isfinite(z_m) else None

    def _local(self, x_m: float, y_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        # One window per scan, inflated once: all rays then cost one lookup.
        return self.grid.obstacle_window(x_m, y_m, radius_m, self.flight_z_m)

    def scan(self, x_m: float, y_m: float, headings_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            return np.zeros(np.size(headings_rad))
        mask, corner = self._local(x_m, y_m, max_range_m)
        return cast_rays(mask, corner, self.grid.config.resolution_m, x_m, y_m, headings_rad, max_range_m)

    def exit_distances(self, x_m, y_m, headings_rad, max_range_m) -> np.ndarray:
        mask, corner = self._local(x_m, y_m, max_range_m)
        r = self.grid.config.resolution_m
        return cast_rays(mask, corner, r, x_m, y_m, headings_rad, max_range_m, exit=True)

    def seen_range(self, x_m: float, y_m: float, heading_rad: float, max_range_m: float) -> float:
        """How far (m, at most ``max_range_m``) the vehicle's centre may move along an ENU heading before
        the front of its disc (the grid's ``vehicle_radius_m``) reaches a cell the map has not resolved
        (:meth:`mapping.occupancy.OccupancyGrid.unseen_window`); 0 for a non-finite position.

        The disc itself counts as seen (the vehicle is there). The ray runs along the centre line only: an
        unseen patch beside it is a small turn away once mapped, one on it is what the vehicle must be able
        to stop before.
        """
        if not all(np.isfinite([x_m, y_m, heading_rad])):
            return 0.0
        radius_m = self.grid.config.vehicle_radius_m
        x0, y0 = x_m + radius_m * np.cos(heading_rad), y_m + radius_m * np.sin(heading_rad)
        unseen, corner = self.grid.unseen_window(x_m, y_m, max_range_m + radius_m)
        r = self.grid.config.resolution_m
        return float(cast_rays(unseen, corner, r, x0, y0, np.array([heading_rad]), max_range_m)[0])

    def blocked(self, x_m: float, y_m: float) -> bool:
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            return True
        mask, corner = self._local(x_m, y_m, 0.0)
        r = self.grid.config.resolution_m
        row = int((y_m - corner[1]) // r)
        col = int((x_m - corner[0]) // r)
        return bool(mask[row, col])

"""The planners' shared speed rules: stopping within the free ray and within the space the map has seen."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mission.onboard.mapview import GridView, MaskView
from mission.onboard.planning import (
    TangentBugConfig,
    seen_speed_limit,
    speed_limit,
    stopping_distance_m,
    stopping_speed,
)

RESOLUTION_M = 0.25


def _grid(seen_to_x_m: float) -> OccupancyGrid:
    """Seen free from close, x = -5 m to ``seen_to_x_m``, |y| < 5 m; unknown beyond."""
    grid = OccupancyGrid(OccupancyConfig(resolution_m=RESOLUTION_M, vehicle_radius_m=0.6))
    cols, rows = np.meshgrid(np.arange(-20, int(round(seen_to_x_m / RESOLUTION_M))), np.arange(-20, 20))
    grid._add(np.stack([cols.ravel(), rows.ravel()], axis=1), -2.0)  # noqa: SLF001 - seen free
    grid.mark_resolved(np.array([-20, -20]), np.ones(cols.shape, bool))
    return grid


@pytest.mark.parametrize("speed_mps", [0.5, 2.0, 4.0, 6.0])
def test_the_stopping_speed_stops_within_the_distance(speed_mps):
    config = TangentBugConfig(max_speed_mps=8.0, sensing_range_m=20.0)
    d = stopping_distance_m(config, speed_mps)
    # v t + v^2 / 2a + 0.3 m: the 0.3 m is what speed_limit keeps short of the obstacle
    assert d == pytest.approx(speed_mps * 0.6 + speed_mps**2 / 5.0 + 0.3)
    assert stopping_speed(config.brake_accel_mps2, config.reaction_s, d - 0.3) == pytest.approx(speed_mps)
    assert speed_limit(config, d, np.inf) == pytest.approx(speed_mps)
    assert stopping_speed(2.5, 0.6, -1.0) == 0.0


def test_a_ray_free_to_the_sensing_range_bounds_nothing():
    config = TangentBugConfig(max_speed_mps=6.0, sensing_range_m=7.0)
    assert speed_limit(config, 7.0, np.inf) == 6.0  # 11 m to stop from 6 m/s: the seen space decides
    assert speed_limit(config, 6.9, np.inf) < 4.6


def test_seen_range_runs_from_the_front_of_the_vehicle_disc_to_the_first_unseen_cell():
    view = GridView(_grid(8.0))
    # the disc's front at x = 0.6 m, the first unseen cell at x = 8 m (within the ray's half-cell step)
    assert view.seen_range(0.0, 0.0, 0.0, 20.0) == pytest.approx(8.0 - 0.6, abs=RESOLUTION_M / 2)
    assert view.seen_range(0.0, 0.0, 0.0, 3.0) == 3.0  # capped
    assert view.seen_range(0.0, 0.0, np.pi / 2, 20.0) == pytest.approx(5.0 - 0.6, abs=RESOLUTION_M / 2)
    assert view.seen_range(7.6, 0.0, 0.0, 20.0) == 0.0  # its disc already touches the unseen
    assert view.seen_range(np.nan, 0.0, 0.0, 20.0) == 0.0


def test_an_obstacle_and_canopy_overhead_are_not_unseen():
    grid = _grid(3.0)  # resolved up to x = 3 m only
    grid._add(np.array([[16, 6]]), 3.0)  # noqa: SLF001 - a trunk at x = 4 m, y = 1.5 m
    grid._add(np.array([[28, 6]]), 0.5)  # noqa: SLF001 - hit and cleared under a canopy at x = 7 m ...
    grid._lower(np.array([[28, 6]]), np.array([4.0], np.float32))  # noqa: SLF001 - ... 4 m up
    unseen, corner = grid.unseen_window(5.0, 1.5, 3.0)

    def at(x, y):
        return unseen[int((y - corner[1]) // RESOLUTION_M), int((x - corner[0]) // RESOLUTION_M)]

    assert not at(4.1, 1.6) and not at(4.4, 1.6)  # the trunk and the cells in its inflation
    assert not at(7.1, 1.6)  # the canopy cell, judged by its height
    assert at(6.0, 1.6) and at(7.1, 0.6)  # unresolved open ground beside them
    assert not at(2.0, 1.6)  # resolved


def test_seen_speed_limit_brakes_to_a_stop_before_the_unseen():
    config = TangentBugConfig(max_speed_mps=6.0)
    view = GridView(_grid(8.0))
    x = np.array([0.0, 0.0])
    east = np.array([1.0, 0.0])
    limit, seen_m = seen_speed_limit(config, view, x, east, d_goal_m=20.0)
    assert seen_m == pytest.approx(7.4, abs=RESOLUTION_M / 2)
    assert stopping_distance_m(config, limit) == pytest.approx(seen_m, abs=1e-6) and limit < 5.0
    # a goal at the edge of the unseen space may be flown to, not only to 0.3 m short of it
    at_edge, _ = seen_speed_limit(config, view, x, east, d_goal_m=seen_m - 0.05)
    assert stopping_distance_m(config, at_edge) == pytest.approx(seen_m - 0.05 + 0.3, abs=1e-6)
    # far from it, and on a true map, the mission speed holds
    assert seen_speed_limit(config, GridView(_grid(40.0)), x, east, 50.0)[0] == 6.0
    mask = MaskView(np.zeros((10, 10), bool), (-5.0, -5.0), 1.0)
    assert seen_speed_limit(config, mask, x, east, 50.0) == (6.0, np.inf)


def test_free_space_seen_only_from_beyond_the_resolved_range_stays_unseen():
    # One frame from the origin: rays to ground points 15 m east clear the cells all the way, but only
    # those within 6 m of the camera are resolved (a canopy at the flight level farther off makes no hits).
    grid = OccupancyGrid(OccupancyConfig(resolution_m=RESOLUTION_M, vehicle_radius_m=0.6))
    ends = np.c_[np.full(41, 15.0), np.linspace(-3.0, 3.0, 41)]
    grid.update(np.array([0.0, 0.0]), np.zeros((0, 2)), ends, resolved_range_m=6.0)
    assert grid.is_free(10.0, 0.0)  # cleared
    view = GridView(grid)
    assert view.seen_range(0.0, 0.0, 0.0, 20.0) == pytest.approx(6.0 - 0.6, abs=RESOLUTION_M)


def test_an_obstacle_seen_too_far_to_place_leaves_its_cells_unresolved():
    grid = OccupancyGrid(OccupancyConfig(resolution_m=RESOLUTION_M, vehicle_radius_m=0.6))
    ends = np.c_[np.full(41, 15.0), np.linspace(-3.0, 3.0, 41)]
    grid.update(np.array([0.0, 0.0]), np.zeros((0, 2)), ends, resolved_range_m=6.0)
    view = GridView(grid)
    # a trunk at 4.6 m seen from 8 m back: too far to place, near enough to know something is there
    grid.update(np.array([-4.0, 0.0]), np.zeros((0, 2)), ends, 6.0, unresolved_xy_m=np.array([[4.6, 0.0]]))
    assert view.seen_range(0.0, 0.0, 0.0, 20.0) == pytest.approx(4.5 - 0.6, abs=RESOLUTION_M)
    assert view.seen_range(0.0, 0.5, 0.0, 20.0) == pytest.approx(6.0 - 0.6, abs=RESOLUTION_M)  # beside it

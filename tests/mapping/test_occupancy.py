"""Occupancy grid: hits, free-space clearing, point-count threshold, queries, bounded memory, exports."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.occupancy import OccupancyConfig, OccupancyGrid


def _wall_points(x=5.0, y0=-1.0, y1=1.0, n=400):
    ys = np.linspace(y0, y1, n)
    return np.column_stack([np.full(n, x), ys])


def _fan(origin, radius, n=720):
    a = np.linspace(-np.pi / 4, np.pi / 4, n)
    return origin[:2] + radius * np.column_stack([np.cos(a), np.sin(a)])


def test_hits_make_obstacles_and_rays_make_free_space():
    grid = OccupancyGrid(OccupancyConfig(vehicle_radius_m=0.0))
    origin = np.array([0.0, 0.0, 2.0])
    wall = _wall_points()
    for _ in range(3):
        grid.update(origin, wall, np.vstack([wall, _fan(origin, 4.0)]))
    assert grid.log_odds_at(5.1, 0.0) >= grid.config.log_odds_occupied
    assert grid.is_free(2.0, 0.0)
    assert not grid.is_free(5.1, 0.0)
    assert not grid.is_free(-3.0, 0.0)  # never observed
    assert grid.is_free(-3.0, 0.0, unknown_is_free=True)
    assert grid.distance_to_obstacle(2.0, 0.0) == pytest.approx(3.0, abs=0.3)
    assert grid.ray_cast(0.0, 0.0, 0.0, 10.0) == pytest.approx(5.0, abs=0.3)
    assert grid.ray_cast(0.0, 0.0, np.pi / 2, 3.0) == 3.0


def test_point_count_threshold_rejects_stray_points():
    grid = OccupancyGrid(OccupancyConfig(min_points_per_cell=3))
    grid.update([0, 0], np.array([[3.1, 0.1], [3.12, 0.11]]), np.zeros((0, 2)))
    assert grid.log_odds_at(3.1, 0.1) == 0.0


def test_false_or_moved_obstacle_clears():
    grid = OccupancyGrid(OccupancyConfig(vehicle_radius_m=0.0))
    origin = np.zeros(2)
    blob = np.random.default_rng(0).normal([4.0, 0.0], 0.05, (50, 2))
    for _ in range(3):
        grid.update(origin, blob, blob)
    assert not grid.is_free(4.0, 0.0)
    # The obstacle is gone: the ground behind it is seen through where it was.
    for _ in range(8):
        grid.update(origin, np.zeros((0, 2)), _fan(origin, 8.0))
    assert grid.is_free(4.0, 0.0)


def test_inflation_by_vehicle_radius():
    grid = OccupancyGrid(OccupancyConfig(vehicle_radius_m=0.6))
    origin = np.zeros(2)
    wall = _wall_points()
    for _ in range(3):
        grid.update(origin, wall, np.vstack([wall, _fan(origin, 4.5)]))
    assert not grid.is_free(4.6, 0.0)  # within the radius of the wall at x = 5
    assert grid.is_free(3.5, 0.0)
    assert grid.ray_cast(0.0, 0.0, 0.0, 10.0) == pytest.approx(4.4, abs=0.3)


def test_inflation_is_the_configured_margin_round_a_trunk_surface():
    # Trunks of 0.15-2 m radius at random offsets to the cells, hit densely on their surface: the blocked
    # band round them is the 0.6 m radius to within the 0.25 m cells, not a cell and more beyond it.
    rng = np.random.default_rng(3)
    for _ in range(20):
        centre, radius = rng.uniform(4.0, 4.25, 2), rng.uniform(0.15, 2.0)
        grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
        bearing = np.linspace(0.0, 2.0 * np.pi, 600, endpoint=False)
        surface = centre + radius * np.column_stack([np.cos(bearing), np.sin(bearing)])
        for _ in range(3):
            grid.update(np.zeros(2), surface, np.zeros((0, 2)))
        mask, corner = grid.obstacle_window(*centre, radius + 2.0)
        queries = centre + rng.uniform(-radius - 1.5, radius + 1.5, (4000, 2))
        cells = np.floor((queries - corner) / grid.config.resolution_m).astype(int)
        blocked = mask[cells[:, 1], cells[:, 0]]
        clearance = np.linalg.norm(queries - centre, axis=1) - radius
        outside = clearance > 0.0
        assert clearance[outside & ~blocked].min() >= 0.6 - 0.1
        assert clearance[outside & blocked].max() <= 0.6 + 0.3


def test_memory_is_bounded_over_a_long_survey():
    grid = OccupancyGrid(OccupancyConfig(tile_cells=16, max_tiles=30))
    for x in np.arange(0.0, 2000.0, 10.0):
        origin = np.array([x, 0.0])
        grid.update(origin, _wall_points(x + 5.0), _fan(origin, 5.0))
        assert grid.tile_count <= 30
    assert grid.log_odds_at(1995.0 + 0.1, 0.0) > 0  # the newest area is kept
    assert grid.log_odds_at(5.1, 0.0) == 0.0  # the oldest was dropped


def test_non_finite_input_changes_nothing():
    grid = OccupancyGrid()
    grid.update([np.nan, 0.0], _wall_points(), _wall_points())
    assert grid.tile_count == 0
    grid.update([0.0, 0.0], np.full((10, 2), np.nan), np.full((10, 2), np.inf))
    assert grid.to_array()[0].size == 0 or not grid.to_array()[0].any()
    assert not grid.is_free(np.nan, 0.0)
    assert np.isnan(grid.distance_to_obstacle(np.nan, 0.0))


def test_png_and_numpy_exports(tmp_path):
    grid = OccupancyGrid()
    origin = np.zeros(2)
    for _ in range(3):
        grid.update(origin, _wall_points(), np.vstack([_wall_points(), _fan(origin, 4.0)]))
    grid.save_png(tmp_path / "grid.png")
    grid.save_npz(tmp_path / "grid.npz")
    data = np.load(tmp_path / "grid.npz")
    log_odds, corner = grid.to_array()
    np.testing.assert_array_equal(data["log_odds"], log_odds)
    np.testing.assert_allclose(data["origin_xy_m"], corner)
    import cv2

    image = cv2.imread(str(tmp_path / "grid.png"))
    assert image.shape[:2] == log_odds.shape
    assert (image == 0).all(axis=2).any() and (image == 255).all(axis=2).any()


def _column(x, y, z0, z1, half_m=0.5):
    """Dense obstacle points (N, 3) over a square around (x, y), from z0 to z1."""
    xs, ys, zs = np.meshgrid(
        np.arange(x - half_m, x + half_m, 0.05),
        np.arange(y - half_m, y + half_m, 0.05),
        np.linspace(z0, z1, 3),
    )
    return np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)


def _ground_beyond(x_m, z_m=0.0):
    ys = np.linspace(-2.0, 2.0, 81)
    return np.stack([np.full_like(ys, x_m), ys, np.full_like(ys, z_m)], axis=1)


def test_a_ray_to_the_ground_under_a_canopy_does_not_erase_it_but_one_through_a_trunk_does():
    origin = np.array([0.0, 0.0, 3.0])
    for name, obstacle, survives in (
        ("canopy 3.4-3.8 m", _column(6.0, 0.0, 3.4, 3.8), True),
        ("trunk 0.3-3.5 m", _column(6.0, 0.0, 0.3, 3.5), False),
    ):
        grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.0))
        for _ in range(2):
            grid.update(origin, obstacle, obstacle)
        assert grid.log_odds_at(6.0, 0.0) >= grid.config.log_odds_occupied
        # The ground 12 m away, seen under the canopy (the rays pass x = 6 m at 1.5 m) or past the trunk.
        for _ in range(10):
            grid.update(origin, np.zeros((0, 3)), _ground_beyond(12.0))
        occupied = grid.log_odds_at(6.0, 0.0) >= grid.config.log_odds_occupied
        assert occupied == survives, name
    # Seen at its own height (a ray to far points at 3.6 m passes x = 6 m at 3.3 m), the canopy clears.
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.0))
    canopy = _column(6.0, 0.0, 3.4, 3.8)
    for _ in range(2):
        grid.update(origin, canopy, canopy)
    for _ in range(10):
        grid.update(origin, np.zeros((0, 3)), _ground_beyond(12.0, z_m=3.6))
    assert grid.log_odds_at(6.0, 0.0) < grid.config.log_odds_occupied


def test_the_planner_window_leaves_out_canopy_above_the_flight_level_only():
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.0))
    origin = np.array([0.0, 0.0, 3.0])
    canopy, trunk = _column(6.0, 1.5, 4.2, 4.8), _column(6.0, -1.5, 0.3, 4.0)
    flat = np.concatenate([canopy, trunk])[:, :2]  # the same points without heights
    for _ in range(2):
        grid.update(origin, np.concatenate([canopy, trunk]), np.concatenate([canopy, trunk]))
    for flight_z, canopy_blocked in ((None, True), (3.65, False), (4.3, True)):
        mask, corner = grid.obstacle_window(6.0, 0.0, 3.0, flight_z)

        def at(x, y, mask=mask, corner=corner, r=grid.config.resolution_m):
            return bool(mask[int((y - corner[1]) // r), int((x - corner[0]) // r)])

        assert at(6.0, 1.5) == canopy_blocked, flight_z
        assert at(6.0, -1.5), flight_z  # the trunk reaches the ground: blocked at every flight level
        assert not at(6.0, 0.0)
    # Cells mapped without heights are obstacles at any flight level.
    plain = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.0))
    for _ in range(2):
        plain.update(origin[:2], flat, flat)
    mask, corner = plain.obstacle_window(6.0, 0.0, 3.0, 3.65)
    assert mask[int((1.5 - corner[1]) // 0.25), int((6.0 - corner[0]) // 0.25)]


def test_the_planner_window_is_the_sphere_round_the_flight_level_under_a_canopy():
    # A canopy (a vertical cylinder of 1.5 m radius from z0 up, hit densely on its side and underside) whose
    # underside lies dz above the flight level: the window blocks what a sphere of the inflation radius at
    # the flight level would touch, to within the 0.25 m cells, not a cylinder of that radius and height.
    rng = np.random.default_rng(5)
    r, flight_z = 0.6, 3.0
    for dz in (0.0, 0.2, 0.35, 0.45, 0.55):
        centre, radius = rng.uniform(4.0, 4.25, 2), 1.5
        grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=r))
        rho = radius * np.sqrt(rng.uniform(0.0, 1.0, 4000))
        bearing = rng.uniform(0.0, 2.0 * np.pi, 4000)
        z = flight_z + dz + rng.uniform(0.0, 1.0, 4000) * (rho > radius - 0.05)  # the side and the underside
        xy = centre + rho[:, None] * np.column_stack([np.cos(bearing), np.sin(bearing)])
        points = np.column_stack([xy, z])
        for _ in range(3):
            grid.update(np.array([0.0, 0.0, flight_z]), points, np.zeros((0, 3)))
        mask, corner = grid.obstacle_window(*centre, radius + 2.0, flight_z)
        queries = centre + rng.uniform(-radius - 1.2, radius + 1.2, (4000, 2))
        cells = np.floor((queries - corner) / grid.config.resolution_m).astype(int)
        blocked = mask[cells[:, 1], cells[:, 0]]
        horizontal = np.maximum(np.linalg.norm(queries - centre, axis=1) - radius, 0.0)
        clearance = np.hypot(horizontal, dz)  # from the sphere's centre to the canopy
        outside = horizontal > 0.0
        assert clearance[outside & ~blocked].min() >= r - 0.1, dz
        assert clearance[outside & blocked].max() <= r + 0.3, dz
    # Higher than the radius: flown under, however dense.
    mask, corner = grid.obstacle_window(*centre, radius + 2.0, flight_z - 0.1)
    assert not mask.any()

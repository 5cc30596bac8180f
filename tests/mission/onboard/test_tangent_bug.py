"""Tangent bug on the classic cases (U trap, enclosed goal, narrow gap), on a mask and on the grid."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mission.onboard.mapview import GridView, MaskView, cast_rays
from mission.onboard.planning import Mode, PlanStatus, TangentBugConfig
from mission.onboard.tangent_bug import TangentBug
from tests.mission.onboard._worlds import (
    empty,
    enclosed_goal,
    fly,
    min_clearance_blocked,
    path_length,
    u_trap,
)


def test_ray_casts_match_geometry():
    view = MaskView.from_discs(np.array([[5.0, 0.0]]), np.array([0.5]), 0.0, (-10, 10, -10, 10), 0.05)
    ranges = view.scan(0.0, 0.0, np.array([0.0, np.pi / 2, np.pi]), 8.0)
    assert ranges[0] == pytest.approx(4.5, abs=0.06)
    assert ranges[1] == 8.0 and ranges[2] == 8.0
    # The oracle: a single-ray implementation gives the same answers in every direction.
    headings = np.linspace(-np.pi, np.pi, 37)
    one_by_one = [cast_rays(view.mask, view.corner_xy_m, 0.05, 1.0, 0.5, [h], 8.0)[0] for h in headings]
    assert np.allclose(view.scan(1.0, 0.5, headings, 8.0), one_by_one)


def test_open_field_goes_straight():
    step, path = fly(TangentBug(empty()), (-5.0, -5.0), (6.0, 3.0))
    assert step.status is PlanStatus.REACHED
    assert path_length(path) < 1.02 * np.hypot(11.0, 8.0)


def test_concave_u_trap_is_escaped_without_touching():
    view = u_trap()
    planner = TangentBug(view)
    step, path = fly(planner, (-3.0, 0.0), (8.0, 0.0))
    assert step.status is PlanStatus.REACHED
    assert not min_clearance_blocked(view, path)
    # Out of the U and round an arm: longer than the 15.3 m shortest way, but bounded (no wandering).
    assert path_length(path) < 3.0 * 15.3
    assert np.linalg.norm(path[-1] - [8.0, 0.0]) <= planner.config.goal_tolerance_m + 0.05


def test_u_trap_entered_from_afar_uses_boundary_following():
    planner = TangentBug(u_trap())
    modes = set()
    planner.set_goal((8.0, 0.0), (-12.0, 0.5))
    x = np.array([-12.0, 0.5])
    for _ in range(3000):
        step = planner.step(x)
        modes.add(step.mode)
        if step.status is not PlanStatus.ACTIVE:
            break
        x = x + step.direction_xy * max(step.speed_mps, 0.05) * 0.1
    assert step.status is PlanStatus.REACHED
    assert Mode.BOUNDARY_FOLLOWING in modes


def test_goal_inside_enclosure_is_unreachable_and_ends():
    view = enclosed_goal()
    step, path = fly(TangentBug(view), (-3.0, 0.0), (8.0, 0.0), max_steps=4000)
    assert step.status is PlanStatus.UNREACHABLE
    assert "encloses" in step.reason
    assert len(path) < 1500  # one lap, not the whole step budget
    assert not min_clearance_blocked(view, path)


def test_goal_inside_solid_obstacle_is_unreachable():
    view = MaskView.from_discs(np.array([[6.0, 0.0]]), np.array([1.5]), 0.35, (-20, 20, -20, 20))
    step, path = fly(TangentBug(view), (0.0, 0.0), (6.0, 0.0))
    assert step.status is PlanStatus.UNREACHABLE
    assert not min_clearance_blocked(view, path)


@pytest.mark.parametrize("goal", [(6.0, 0.45), (6.45, 0.0), (6.0, 0.25)], ids=["beside", "far side", "deep"])
def test_goal_just_inside_an_inflation_is_visited_from_its_edge(goal):
    # A trunk of 0.3 m grown by 0.35 m: the goals lie 0.2 m (0.4 m for "deep") inside the inflation, so
    # free space is within the 0.6 m goal tolerance of them (on the far side of the trunk for the second).
    view = MaskView.from_discs(np.array([[6.0, 0.0]]), np.array([0.3]), 0.35, (-20, 20, -20, 20), 0.05)
    assert view.blocked(*goal)
    planner = TangentBug(view)
    step, path = fly(planner, (0.0, 0.0), goal, min_speed_mps=0.0)  # the planner's speed alone gets there
    assert step.status is PlanStatus.REACHED, step.reason
    assert np.hypot(*(path[-1] - goal)) <= planner.config.goal_tolerance_m
    assert not min_clearance_blocked(view, path)


def _false_blob_over_goal(goal, clear_within_m: float | None):
    """A grid with a stereo ghost over the goal (two frames of hits) and a flight that can clear it.

    Returns (view, observe): ``observe(x)`` is one frame of free-space evidence from the vehicle at ``x``
    towards and beyond the goal, seen only from within ``clear_within_m`` (None: never).
    """
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.5))
    gx, gy = goal
    xs, ys = np.meshgrid(np.arange(gx - 0.7, gx + 0.7, 0.05), np.arange(gy - 0.5, gy + 0.5, 0.05))
    ghost = np.stack([xs.ravel(), ys.ravel()], axis=1)
    for _ in range(2):
        grid.update(np.array([0.0, 0.0]), ghost, ghost)

    def observe(x) -> None:
        if clear_within_m is not None and np.hypot(gx - x[0], gy - x[1]) <= clear_within_m:
            bearings = np.linspace(-0.6, 0.6, 25) + np.arctan2(gy - x[1], gx - x[0])
            ends = np.asarray(goal) + 3.0 * np.stack([np.cos(bearings), np.sin(bearings)], axis=1)
            grid.update(np.asarray(x), np.zeros((0, 2)), ends)

    return GridView(grid), observe


@pytest.mark.parametrize("planner_class", ["tangent_bug", "bug2"])
def test_goal_blocked_by_a_ghost_seen_from_afar_is_reached_once_seen_free_close_by(planner_class):
    from mission.onboard.bug2 import Bug2

    goal = (10.0, 0.0)
    view, observe = _false_blob_over_goal(goal, clear_within_m=2.0)
    assert view.blocked(*goal)
    planner = (TangentBug if planner_class == "tangent_bug" else Bug2)(view)
    step, path = fly(planner, (0.0, 0.0), goal, observe=observe)
    assert step.status is PlanStatus.REACHED, step.reason
    assert not view.blocked(*goal)


def test_goal_in_a_blob_that_stays_is_unreachable_only_from_its_edge():
    goal = (10.0, 0.0)
    view, observe = _false_blob_over_goal(goal, clear_within_m=None)
    planner = TangentBug(view)
    step, path = fly(planner, (0.0, 0.0), goal, observe=observe)
    assert step.status is PlanStatus.UNREACHABLE and "inside an obstacle" in step.reason
    # Given up next to the blob (0.7 m half-length + 0.5 m inflation), not from the sensing range.
    depth = np.min(view.exit_distances(*goal, np.linspace(0, 2 * np.pi, 90, endpoint=False), 7.0))
    assert np.hypot(*(path[-1] - goal)) <= depth + planner.config.blocked_goal_edge_m
    assert not any(view.blocked(*p) for p in path)


def test_narrow_gap_between_trunks_wider_than_inflated_vehicle_is_flown_through():
    # Trunks 0.3 m radius, centres 1.8 m apart; inflated by 0.35 m the free gap is 0.5 m wide.
    view = MaskView.from_discs(
        np.array([[5.0, -0.9], [5.0, 0.9]]), np.array([0.3, 0.3]), 0.35, (-20, 20, -20, 20)
    )
    step, path = fly(TangentBug(view), (0.0, 0.1), (10.0, 0.0))
    assert step.status is PlanStatus.REACHED
    assert not min_clearance_blocked(view, path)
    crossing = path[np.argmin(np.abs(path[:, 0] - 5.0))]
    assert abs(crossing[1]) < 0.25  # through the gap, not round the pair
    assert path_length(path) < 1.05 * 10.0


def test_gap_narrower_than_inflated_vehicle_is_flown_round():
    view = MaskView.from_discs(
        np.array([[5.0, -0.5], [5.0, 0.5]]), np.array([0.3, 0.3]), 0.35, (-20, 20, -20, 20)
    )
    step, path = fly(TangentBug(view), (0.0, 0.1), (10.0, 0.0))
    assert step.status is PlanStatus.REACHED
    assert not min_clearance_blocked(view, path)
    crossing = path[np.argmin(np.abs(path[:, 0] - 5.0))]
    assert abs(crossing[1]) > 1.0


def test_random_forests_are_crossed_without_touching():
    rng = np.random.default_rng(4)
    reached = 0
    for _ in range(10):
        centres = rng.uniform(-15, 15, size=(40, 2))
        centres = centres[np.hypot(*(centres - [-12, 0]).T) > 2.0]
        centres = centres[np.hypot(*(centres - [12, 0]).T) > 2.0]
        view = MaskView.from_discs(centres, rng.uniform(0.15, 0.5, len(centres)), 0.4, (-20, 20, -20, 20))
        step, path = fly(TangentBug(view), (-12.0, 0.0), (12.0, 0.0))
        assert not min_clearance_blocked(view, path)
        reached += step.status is PlanStatus.REACHED
        assert step.status is PlanStatus.REACHED or path_length(path) > 24.0
    assert reached == 10


def test_on_the_occupancy_grid_inflation_is_the_safety_margin():
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.5))
    wall = np.array([[int(np.floor(4.0 / 0.25)), j] for j in range(-12, 12)])
    grid._add(wall, 3.0)  # noqa: SLF001 - a known wall x in [4, 4.25), y in [-3, 3)
    view = GridView(grid)
    assert view.blocked(3.7, 0.0) and not view.blocked(3.3, 0.0)
    step, path = fly(TangentBug(view, TangentBugConfig(sensing_range_m=6.0)), (0.0, 0.0), (8.0, 0.0))
    assert step.status is PlanStatus.REACHED
    dx = np.maximum(0.0, np.maximum(4.0 - path[:, 0], path[:, 0] - 4.25))
    dy = np.maximum(0.0, np.maximum(-3.0 - path[:, 1], path[:, 1] - 3.0))
    assert np.min(np.hypot(dx, dy)) >= 0.5 - 0.25  # the inflation, less one cell of rasterisation


def test_bad_position_holds_and_no_goal_raises():
    planner = TangentBug(empty())
    with pytest.raises(RuntimeError):
        planner.step((0.0, 0.0))
    planner.set_goal((5.0, 0.0))
    step = planner.step((np.nan, 0.0))
    assert step.speed_mps == 0.0 and step.status is PlanStatus.ACTIVE


def test_bug2_solves_the_same_cases_and_tangent_bug_is_not_longer_in_forests():
    from mission.onboard.bug2 import Bug2

    step, path = fly(Bug2(u_trap()), (-3.0, 0.0), (8.0, 0.0))
    assert step.status is PlanStatus.REACHED and not min_clearance_blocked(u_trap(), path)
    step, _ = fly(Bug2(enclosed_goal()), (-3.0, 0.0), (8.0, 0.0))
    assert step.status is PlanStatus.UNREACHABLE
    rng = np.random.default_rng(9)
    tangent, bug2, bug2_reached = [], [], 0
    for _ in range(6):
        centres = rng.uniform(-15, 15, size=(30, 2))
        centres = centres[
            (np.hypot(*(centres - [-12, 0]).T) > 2.0) & (np.hypot(*(centres - [12, 0]).T) > 2.0)
        ]
        view = MaskView.from_discs(centres, rng.uniform(0.3, 1.5, len(centres)), 0.4, (-20, 20, -20, 20))
        s1, p1 = fly(TangentBug(view), (-12.0, 0.0), (12.0, 0.0))
        s2, p2 = fly(Bug2(view), (-12.0, 0.0), (12.0, 0.0))
        assert s1.status is PlanStatus.REACHED
        assert not min_clearance_blocked(view, p1) and not min_clearance_blocked(view, p2)
        tangent.append(path_length(p1))
        bug2.append(path_length(p2))  # a failed Bug2 run counts with the path it flew before giving up
        bug2_reached += s2.status is PlanStatus.REACHED
    # Bug2's boundary following among clustered discs can circle until the path budget (world 5 here).
    assert bug2_reached >= 4
    assert np.median(tangent) <= np.median(bug2)


def test_survey_corner_is_turned_tight_with_the_follower_limits():
    """Planner + follower on a point mass (velocity as commanded, acceleration- and yaw-rate-limited)."""
    from mission.onboard.follower import WaypointFollower

    planner, follower = TangentBug(empty()), WaypointFollower()
    x, yaw, path = np.zeros(2), 0.0, [np.zeros(2)]
    follower.reset(yaw)
    for goal in ((10.0, 0.0), (10.0, 10.0)):
        planner.set_goal(goal, x)
        for _ in range(1000):
            step = planner.step(x)
            if step.status is not PlanStatus.ACTIVE:
                break
            setpoint = follower.update(step.direction_xy, step.speed_mps, 0.0, 0.1, yaw)
            x, yaw = x + 0.1 * setpoint.velocity_world_mps[:2], setpoint.yaw_rad
            path.append(x.copy())
        assert step.status is PlanStatus.REACHED
    path = np.array(path)
    # At 2 m/s and 1.5 m/s^2 the corner would be overshot by v^2 / 2a = 1.3 m; braking into it keeps it tight.
    assert path[:, 0].max() - 10.0 < 0.3
    assert path_length(path) < 1.03 * 20.0


@pytest.mark.parametrize("planner_class", ["tangent_bug", "bug2"])
def test_start_inside_an_inflation_grown_round_the_vehicle_escapes_then_reaches(planner_class):
    from mission.onboard.bug2 import Bug2

    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    grid._add(np.array([[8, j] for j in range(-12, 12)]), 3.0)  # noqa: SLF001 - wall x in [2, 2.25), |y| < 3
    view = GridView(grid)
    start = (1.6, 0.0)  # 0.4 m from the wall: inside its 0.6 m inflation, not in the wall
    assert view.blocked(*start) and not grid.occupied_mask(grid.log_odds_at(*start))
    planner = (TangentBug if planner_class == "tangent_bug" else Bug2)(view)
    step, path = fly(planner, start, (-6.0, 0.0))
    assert step.status is PlanStatus.REACHED
    assert path[:, 0].max() <= start[0] + 1e-9  # straight out, away from the wall
    assert path_length(path) < 1.05 * 7.6


def test_canopy_above_the_flight_level_is_flown_under_and_one_at_it_is_flown_round():
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.65))
    wall = np.array([[int(np.floor(4.0 / 0.25)), j] for j in range(-40, 40)])  # x in [4, 4.25), |y| < 10
    grid._add(wall, 3.0)  # noqa: SLF001 - a known canopy wall whose lowest point is 4.2 m
    grid._lower(wall, np.full(len(wall), 4.2, np.float32))  # noqa: SLF001
    view = GridView(grid)
    for vehicle_z, straight in ((3.0, True), (3.8, False), (None, False)):
        view.set_vehicle_z(vehicle_z)
        assert view.blocked(4.1, 0.0) != straight, vehicle_z
        step, path = fly(TangentBug(view, TangentBugConfig(sensing_range_m=6.0)), (0.0, 0.0), (8.0, 0.0))
        if straight:
            assert step.status is PlanStatus.REACHED and np.max(np.abs(path[:, 1])) < 0.3
        else:
            assert step.status is not PlanStatus.REACHED or np.max(np.abs(path[:, 1])) > 9.0


@pytest.mark.parametrize("planner_class", ["tangent_bug", "bug2"])
def test_goal_under_a_canopy_edge_just_above_the_flight_level_is_visited_from_lower(planner_class):
    # A canopy from x = 9.25 m on, its underside 0.3 m above the flight level (3.0 m): the goal 0.25 m
    # under its edge is blocked at 3.0 m with no free point within the goal tolerance, and free 0.5 m lower
    # (0.8 m under the canopy). The vehicle's height follows the planner's descent (an ideal altitude
    # loop); a trunk there instead (reaching the ground) still ends unreachable.
    from mission.onboard.bug2 import Bug2

    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    canopy = np.array([[i, j] for i in range(37, 60) for j in range(-20, 20)])  # x >= 9.25 m, |y| < 5 m
    grid._add(canopy, 3.0)  # noqa: SLF001 - a known map
    grid._lower(canopy, np.full(len(canopy), 3.3, np.float32))  # noqa: SLF001
    goal = (9.5, 0.0)
    view = GridView(grid)
    planner = (TangentBug if planner_class == "tangent_bug" else Bug2)(view)

    def follow_descent(x):
        view.set_vehicle_z(3.0 - planner.descent_m)

    view.set_vehicle_z(3.0)
    headings = np.linspace(0.0, 2.0 * np.pi, 90, endpoint=False)
    assert view.exit_distances(*goal, headings, 2.0).min() > planner.config.goal_tolerance_m - 0.1
    step, path = fly(planner, (0.0, 0.0), goal, observe=follow_descent)
    assert step.status is PlanStatus.REACHED, step.reason
    assert 0.0 < planner.descent_m <= planner.config.max_descent_m
    view.set_vehicle_z(3.0 - planner.descent_m)
    assert not any(view.blocked(px, py) for px, py in path)
    planner.set_goal((0.0, 0.0))
    assert planner.descent_m == 0.0  # the next goal is flown at the flight height again
    grid._lower(canopy, np.full(len(canopy), 0.3, np.float32))  # noqa: SLF001
    step, path = fly(planner, (0.0, 0.0), goal, observe=follow_descent)
    assert step.status is PlanStatus.UNREACHABLE

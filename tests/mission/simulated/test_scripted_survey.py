"""The scripted survey's route and the occupancy bench's lawnmower come from the one survey planner and are
the routes they flew before it planned them."""

from __future__ import annotations

import numpy as np
import pytest

from bench.occupancy_sim import lawnmower_poses
from mapping.frames import make_transform, rotation_from_rpy
from mission.simulated.scripted_survey import survey_waypoints
from sim.scenario import load_scenario
from sim.world_config import SurveyAreaConfig


def reference_route(xmin, xmax, ymin, ymax, spacing_m):
    """The scripted survey's route as it was written by hand: lines along x at arange(ymin, ymax, spacing)."""
    points = []
    for i, y in enumerate(np.arange(ymin, ymax + 1e-9, spacing_m)):
        xs = (xmin, xmax) if i % 2 == 0 else (xmax, xmin)
        points.extend([(xs[0], y), (xs[1], y)])
    return np.array(points)


@pytest.mark.parametrize(
    ("area", "spacing_m"),
    [((-45.0, 45.0, -45.0, 45.0), 20.0), ((-10.0, 30.0, -5.0, 12.5), 3.7), ((0.0, 5.0, 0.0, 4.0), 4.0)],
)
def test_scripted_survey_route_is_unchanged(area, spacing_m):
    xmin, xmax, ymin, ymax = area
    route = survey_waypoints(SurveyAreaConfig(xmin_m=xmin, xmax_m=xmax, ymin_m=ymin, ymax_m=ymax), spacing_m)
    expected = reference_route(xmin, xmax, ymin, ymax, spacing_m)
    assert route.shape == expected.shape
    np.testing.assert_allclose(route, expected, rtol=0, atol=1e-9)


def test_default_world_route_is_bit_identical():
    """`sylvan record-survey` on the default world flies exactly the waypoints it flew before."""
    area = load_scenario().world.survey_area
    route = survey_waypoints(area, 20.0)
    assert np.array_equal(route, reference_route(area.xmin_m, area.xmax_m, area.ymin_m, area.ymax_m, 20.0))
    assert route[0].tolist() == [area.xmin_m, area.ymin_m] and len(route) == 10


class SlopedGround:
    @staticmethod
    def terrain_height_m(x, y):
        return 0.1 * x - 0.05 * y


def reference_poses(world, half_side_m=20.0, spacing_m=8.0, step_m=1.0, altitude_m=2.5):
    poses = []
    for k, y in enumerate(np.arange(-half_side_m, half_side_m + 1e-9, spacing_m)):
        xs = np.arange(-half_side_m, half_side_m + 1e-9, step_m)
        yaw = 0.0 if k % 2 == 0 else np.pi
        for x in xs if k % 2 == 0 else xs[::-1]:
            z = world.terrain_height_m(x, y) + altitude_m
            poses.append(make_transform(rotation_from_rpy(0.0, 0.0, yaw), [x, y, z]))
    return poses


@pytest.mark.parametrize("step_m", [1.0, 1.5])
def test_occupancy_bench_lawnmower_poses_are_unchanged(step_m):
    poses = lawnmower_poses(SlopedGround(), step_m=step_m)
    expected = reference_poses(SlopedGround(), step_m=step_m)
    assert len(poses) == len(expected) == 6 * len(np.arange(-20.0, 20.0 + 1e-9, step_m))
    np.testing.assert_array_equal(np.array(poses), np.array(expected))

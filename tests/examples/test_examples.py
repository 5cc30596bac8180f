"""The three example scripts fly what they say: every waypoint reached, no collision, landed at home, the
estimate within bounds (each a short flight in the examples' small forest, 320 x 240 camera, no detector)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from examples import fly_qgc_plan, inspect_point, survey_polygon

pytestmark = pytest.mark.sim

LANDED_AT_HOME_M = 1.5  # horizontal, true position after landing
ATE_BOUND_M = 1.5  # estimate vs truth, world ENU, no alignment


def closest_approach_m(result, xy_m) -> float:
    return float(np.min(np.hypot(*(result.true_positions_m[:, :2] - np.asarray(xy_m)).T)))


def assert_flown_and_home(result, waypoints_xy_m):
    report = result.report
    np.testing.assert_allclose(result.waypoints_xy_m, waypoints_xy_m, atol=0.01)
    assert result.waypoint_status == ("reached",) * len(waypoints_xy_m)
    assert report.waypoints_reached == report.waypoints_total == len(waypoints_xy_m)
    assert report.completed and report.collisions == 0 and not report.crashed and report.failsafe is None
    for xy in waypoints_xy_m:  # the truth, not only the estimate, went there
        assert closest_approach_m(result, xy) < 1.0
    assert result.home_offset_m < LANDED_AT_HOME_M
    assert 0.0 < report.ate_rmse_m < ATE_BOUND_M
    assert (result.report_dir / "report.md").is_file() and (result.report_dir / "report.json").is_file()


def test_survey_polygon_flies_the_lawnmower_line(tmp_path):
    result = survey_polygon.run(tmp_path)
    # One line (the polygon is 2 m wide, lines 4 m apart) along the longest edge, 0.5 m inside the ends.
    assert_flown_and_home(result, [(-6.0, 0.0), (-3.5, 0.0)])
    assert result.report.coverage_fraction > 0.9
    assert result.sightings == [] and result.sightings_summary is None


def test_fly_qgc_plan_flies_the_file_at_its_altitude(tmp_path):
    result = fly_qgc_plan.run(tmp_path)
    assert_flown_and_home(result, [(-3.0, 0.0), (-6.0, 0.0)])
    # 3 m above home (QGC's relative altitude), where the vehicle passes each waypoint.
    assert result.report.altitude_agl_m == 3.0
    for xy in [(-3.0, 0.0), (-6.0, 0.0)]:
        k = int(np.argmin(np.hypot(*(result.true_positions_m[:, :2] - np.asarray(xy)).T)))
        assert result.true_positions_m[k, 2] == pytest.approx(3.0, abs=0.6)


def test_inspect_point_looks_at_the_point_and_comes_back(tmp_path):
    inspection = inspect_point.run(tmp_path, point_xy_m=(-4.0, 0.0))
    assert_flown_and_home(inspection.flight, [(-4.0, 0.0)])
    assert inspection.frames_near_point >= 3 and inspection.nearest_estimate_m < 0.6
    image = cv2.imread(str(inspection.picture))
    assert image is not None and image.shape[:2] == (240, 320) and image.std() > 10

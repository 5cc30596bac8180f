"""Lawnmower coverage, footprint spacing, polygon checks and QGC WPL 110 round trips."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.errors import ConfigError, MissionError
from mapping.frames import LocalTangentPlane
from mission.onboard.survey import (
    MAV_CMD_NAV_TAKEOFF,
    MAV_FRAME_GLOBAL,
    PolygonError,
    Route,
    WaypointFileError,
    WplItem,
    footprint_width_m,
    lawnmower,
    lawnmower_rectangle,
    line_spacing_m,
    lines_to_waypoints,
    point_in_polygon,
    read_qgc_wpl,
    validate_polygon,
    wgs84_polygon_to_enu,
    wpl_route,
    wpl_to_enu,
    write_qgc_wpl,
)

SQUARE = [(0.0, 0.0), (40.0, 0.0), (40.0, 30.0), (0.0, 30.0)]
L_SHAPE = [(0, 0), (40, 0), (40, 10), (10, 10), (10, 30), (0, 30)]


def _coverage(polygon, lines, half_swath):
    """Fraction of a fine sample of the polygon within half a swath of some line."""
    poly = np.asarray(polygon, float)
    xs, ys = np.meshgrid(
        np.linspace(poly[:, 0].min(), poly[:, 0].max(), 60),
        np.linspace(poly[:, 1].min(), poly[:, 1].max(), 60),
    )
    pts = [(x, y) for x, y in zip(xs.ravel(), ys.ravel(), strict=True) if point_in_polygon(poly, x, y)]
    covered = 0
    for p in pts:
        d = min(_dist_to_segment(np.array(p), np.array(ln.start_xy_m), np.array(ln.end_xy_m)) for ln in lines)
        covered += d <= half_swath + 1e-9
    return covered / len(pts)


def _dist_to_segment(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def test_footprint_and_spacing():
    # 3 m AGL, camera 15 deg down: the axis meets the ground at 11.6 m; 90 deg hfov -> 23.2 m swath.
    width = footprint_width_m(3.0, 90.0, 15.0, max_range_m=15.0)
    assert width == pytest.approx(2 * 3.0 / np.sin(np.radians(15.0)), rel=1e-9)
    assert footprint_width_m(10.0, 90.0, 15.0, max_range_m=15.0) == pytest.approx(30.0)  # range-capped
    assert line_spacing_m(20.0, 0.25) == pytest.approx(15.0)
    with pytest.raises(ValueError):
        line_spacing_m(20.0, 1.0)


@pytest.mark.parametrize("polygon", [SQUARE, L_SHAPE])
def test_lawnmower_covers_polygon_and_stays_inside(polygon):
    spacing = 6.0
    lines = lawnmower(polygon, spacing, sweep_angle_rad=0.0)
    assert _coverage(polygon, lines, spacing / 2) > 0.97
    poly = np.asarray(polygon, float)
    for ln in lines:
        mid = 0.5 * (np.array(ln.start_xy_m) + np.array(ln.end_xy_m))
        assert point_in_polygon(poly, *mid)
    # Boustrophedon: consecutive sweeps alternate direction.
    dirs = [np.sign(ln.end_xy_m[0] - ln.start_xy_m[0]) for ln in lines]
    assert dirs[0] != dirs[1]


def test_lawnmower_follows_longest_edge_of_rotated_rectangle():
    angle = np.radians(30.0)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    poly = np.array(SQUARE) @ R.T
    lines = lawnmower(poly, 5.0, inset_m=1.0)
    for ln in lines:
        d = np.subtract(ln.end_xy_m, ln.start_xy_m)
        u = d / np.linalg.norm(d)
        assert abs(u[0] * R[1, 0] - u[1] * R[0, 0]) < 1e-9
        assert np.linalg.norm(d) == pytest.approx(38.0, abs=1e-6)
    assert len(lines) == 6  # 30 m across at 5 m
    assert lines_to_waypoints(lines).shape == (12, 2)


@pytest.mark.parametrize(
    ("polygon", "words"),
    [
        ([], "vertices"),
        ([(0, 0), (1, 1)], "3 distinct"),
        ([(0, 0), (1, 1), (2, 2)], "zero area"),
        ([(0, 0), (10, 10), (10, 0), (0, 10)], "cross"),
        ([(0, 0), (np.nan, 1), (1, 0)], "finite"),
    ],
)
def test_bad_polygons_are_rejected_with_reason(polygon, words):
    with pytest.raises(PolygonError, match=words):
        validate_polygon(polygon, "area")


def test_closing_vertex_is_accepted():
    assert len(validate_polygon([*SQUARE, SQUARE[0]])) == 4


def test_qgc_wpl_round_trip_and_wgs84_polygons(tmp_path):
    home = LocalTangentPlane(46.5, 7.9, 1200.0)
    waypoints = np.array([[0.0, 0.0], [35.0, -12.0], [-20.0, 44.0]])
    write_qgc_wpl(tmp_path / "m.waypoints", waypoints, home, 3.0)
    text = (tmp_path / "m.waypoints").read_text().splitlines()
    assert text[0] == "QGC WPL 110" and len(text) == 5
    items = read_qgc_wpl(tmp_path / "m.waypoints")
    assert items[0].seq == 0 and items[0].altitude_m == pytest.approx(1200.0)
    back = wpl_to_enu(items, home)
    assert np.allclose(back[:, :2], waypoints, atol=0.01)
    assert np.allclose(back[:, 2], 3.0)
    lat_lon = [home.to_wgs84(np.array([x, y, 0.0]))[:2] for x, y in SQUARE]
    assert np.allclose(wgs84_polygon_to_enu(lat_lon, home), SQUARE, atol=0.01)


def test_bad_wpl_files_name_the_line(tmp_path):
    with pytest.raises(WaypointFileError, match="no such file"):
        read_qgc_wpl(tmp_path / "missing")
    (tmp_path / "a").write_text("QGC WPL 120\n")
    with pytest.raises(WaypointFileError, match=":1:"):
        read_qgc_wpl(tmp_path / "a")
    (tmp_path / "b").write_text(
        "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t46.5\t7.9\t1200\t1\n1\t0\t3\t16\t0\t0\n"
    )
    with pytest.raises(WaypointFileError, match=":3: expected 12 fields"):
        read_qgc_wpl(tmp_path / "b")
    (tmp_path / "c").write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t146.5\t7.9\t1200\t1\n")
    with pytest.raises(WaypointFileError, match=":2:"):
        read_qgc_wpl(tmp_path / "c")


def test_survey_errors_are_mission_errors(tmp_path):
    with pytest.raises(MissionError):
        validate_polygon([(0, 0), (1, 1), (2, 2)])
    with pytest.raises(ConfigError) as info:
        read_qgc_wpl(tmp_path / "missing")
    assert isinstance(info.value, MissionError)


def test_wpl_route_keeps_the_waypoints_and_their_height_above_home(tmp_path):
    home = LocalTangentPlane(46.5, 7.9, 1200.0)
    write_qgc_wpl(tmp_path / "m.waypoints", np.array([[5.0, 0.0], [5.0, 8.0]]), home, 4.0)
    items = read_qgc_wpl(tmp_path / "m.waypoints")
    lat, lon, _ = home.to_wgs84(np.array([-2.0, 3.0, 0.0]))
    items += [
        WplItem(3, 0, MAV_FRAME_GLOBAL, 16, (0, 0, 0, 0), lat, lon, 1204.5),  # absolute: 4.5 m above home
        WplItem(4, 0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0), lat, lon, 1210.0),  # left out
    ]
    route, altitudes = wpl_route(items)
    assert route.frame == "wgs84" and len(route.points) == 3
    np.testing.assert_allclose(route.xy_enu_m(home), [(5.0, 0.0), (5.0, 8.0), (-2.0, 3.0)], atol=0.01)
    np.testing.assert_allclose(altitudes, [4.0, 4.0, 4.5], atol=1e-6)
    with pytest.raises(MissionError, match="home position"):
        route.xy_enu_m(None)
    with pytest.raises(WaypointFileError, match="no NAV_WAYPOINT"):
        wpl_route(items[:1])
    with pytest.raises(WaypointFileError, match="home item"):
        wpl_route(items[1:])


def test_enu_route_is_its_points():
    route = Route(((1.0, 2.0), (3.0, -4.0)))
    np.testing.assert_array_equal(route.xy_enu_m(None), [(1.0, 2.0), (3.0, -4.0)])


@pytest.mark.parametrize(("ymin", "ymax", "spacing", "lines"), [(0.0, 20.0, 5.0, 5), (0.0, 21.0, 5.0, 5)])
def test_rectangle_lawnmower_starts_on_the_south_edge(ymin, ymax, spacing, lines):
    result = lawnmower_rectangle(-3.0, 7.0, ymin, ymax, spacing)
    assert len(result) == lines
    ys = [line.start_xy_m[1] for line in result]
    np.testing.assert_allclose(ys, ymin + spacing * np.arange(lines), atol=1e-9)
    assert result[0].start_xy_m[0] == -3.0 and result[0].end_xy_m[0] == 7.0  # the first flown east
    assert result[1].start_xy_m[0] == 7.0 and result[1].end_xy_m[0] == -3.0

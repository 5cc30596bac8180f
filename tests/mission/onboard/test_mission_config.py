"""Mission YAML validation and the pre-flight checks: errors name the field, all before take-off."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mapping.errors import ConfigError, MissionError
from mapping.frames import LocalTangentPlane
from mission.onboard.mission_config import (
    MissionConfig,
    check_mission,
    load_mission,
    mission_from_dict,
)


def test_defaults_and_a_full_file(tmp_path):
    assert MissionConfig().altitude_agl_m == 3.0
    path = tmp_path / "m.yaml"
    path.write_text(
        "area: {frame: enu, vertices: [[0, 0], [30, 0], [30, 20], [0, 20]]}\n"
        "altitude_agl_m: 2.5\nspeed_mps: 1.5\ncatalogue: cat.csv\nstation: udp:127.0.0.1:14650\n"
        "failsafe: {max_duration_s: 300, action: land}\n"
    )
    mission = load_mission(path)
    assert mission.failsafe.action == "land" and mission.failsafe.max_duration_s == 300
    assert mission.polygon_enu(None).shape == (4, 2)


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        ({"area": {"vertices": [[0, 0], [10, 10], [10, 0], [0, 10]]}}, "area.vertices", "cross"),
        ({"area": {"vertices": []}}, "area.vertices", "at least 1"),
        ({"area": {"vertices": [[0, 0], [1, 1], [2, 2]]}}, "area.vertices", "zero area"),
        ({"altitude_agl_m": -3}, "altitude_agl_m", "greater than"),
        ({"speed_mps": "fast"}, "speed_mps", "number"),
        ({"failsafe": {"action": "explode"}}, "failsafe.action", "return"),
        ({"altitud_agl_m": 3}, "altitud_agl_m", "Extra"),
    ],
)
def test_bad_fields_are_named(data, field, words):
    with pytest.raises(MissionError) as info:
        mission_from_dict(data, "m.yaml")
    assert f"m.yaml: field {field}" in str(info.value) and words in str(info.value)


def test_missing_and_non_yaml_files(tmp_path):
    with pytest.raises(MissionError, match="does not exist"):
        load_mission(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("area: [\n")
    with pytest.raises(MissionError, match="not valid YAML"):
        load_mission(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(MissionError, match="mapping"):
        load_mission(tmp_path / "list.yaml")


def test_a_bad_field_in_a_file_names_its_line_and_is_a_config_error(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text("speed_mps: 2.0\nfailsafe:\n  action: explode\n")
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    assert isinstance(info.value, MissionError)
    assert f"{path}:3: field failsafe.action" in str(info.value) and "'explode'" in str(info.value)


def test_wgs84_area_needs_home_and_converts():
    home = LocalTangentPlane(46.5, 7.9, 1200.0)
    corners = [home.to_wgs84(np.array([x, y, 0.0]))[:2] for x, y in [(0, 0), (30, 0), (30, 20), (0, 20)]]
    mission = mission_from_dict({"area": {"frame": "wgs84", "vertices": corners}})
    assert np.allclose(mission.polygon_enu(home), [(0, 0), (30, 0), (30, 20), (0, 20)], atol=0.01)
    with pytest.raises(MissionError, match="home"):
        mission.polygon_enu(None)


def test_waypoints_inside_obstacles_and_below_terrain_are_listed():
    tree = SimpleNamespace(
        kind="tree", position_world_m=np.array([10.0, 0.0, 0.0]), radius_m=2.0, height_m=8.0
    )
    bush = SimpleNamespace(
        kind="bush", position_world_m=np.array([0.0, 5.0, 0.0]), radius_m=0.6, height_m=1.0
    )
    waypoints = np.array([[0.0, 0.0], [10.5, 0.5], [0.0, 5.0]])
    mission = MissionConfig(altitude_reference="home", altitude_agl_m=3.0)
    check_mission(mission, waypoints[[0, 2]], obstacles=[tree, bush])  # flies over the bush
    with pytest.raises(MissionError, match="waypoint 1 .* inside a tree"):
        check_mission(mission, waypoints, obstacles=[tree, bush])

    def hill(x, y):
        return 0.0 if x < 5 else 4.0

    with pytest.raises(MissionError) as info:
        check_mission(mission, waypoints, terrain_height_m=hill, obstacles=[tree])
    text = str(info.value)
    # Both problems are reported at once.
    assert "altitude_agl_m: the leg to waypoint 1" in text and "inside a tree" in text
    # Following the terrain instead, the same altitude clears the hill.
    check_mission(MissionConfig(altitude_agl_m=3.0), waypoints[[0, 2]], terrain_height_m=hill)
    with pytest.raises(MissionError, match="no waypoints"):
        check_mission(mission, np.zeros((0, 2)))


def test_terrain_beyond_the_altitude_limits_is_refused_before_take_off():
    waypoints = np.array([[10.0, 0.0], [30.0, 0.0], [30.0, 10.0]])

    def ridge(x, y):
        return 0.5 * max(0.0, x - 10.0)  # 10 m above home's ground at x = 30 m

    mission = MissionConfig(altitude_agl_m=3.0)
    with pytest.raises(
        MissionError, match=r"\(20.0, 0.0\) lies \+5.0 m from home's ground, beyond the altitude"
    ):
        check_mission(mission, waypoints, terrain_height_m=ridge, max_terrain_offset_m=4.0)
    check_mission(mission, waypoints, terrain_height_m=ridge, max_terrain_offset_m=12.0)
    # at a constant altitude the terrain follower's band does not apply (the leg check does)
    check_mission(
        MissionConfig(altitude_agl_m=15.0, altitude_reference="home"),
        waypoints,
        ridge,
        max_terrain_offset_m=4.0,
    )

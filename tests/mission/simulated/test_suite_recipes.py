"""The suite file's world recipes and speeds: the harder suite of issue 23 expands as documented, and a
suite without them keeps the definition it had (older baselines still compare)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapping.errors import ConfigError
from mission.simulated.suite_config import load_suite, suite_worlds, validate_suite
from mission.simulated.suite_world import harder_world, moving_world, suite_world

ROOT = Path(__file__).resolve().parents[3]


def test_the_harder_suite_flies_every_world_with_both_navigators_at_each_speed():
    config = load_suite(ROOT / "examples/suites/harder.yaml")
    specs = suite_worlds(config)
    assert len(specs) == 30 * 2 * 3
    first = specs[:6]
    assert [s.key for s in first] == [
        f"seed000_{planner}_{v}mps" for planner in ("tangent_bug", "bug2") for v in (2, 4, 6)
    ]
    assert {(s.recipe, s.speed_mps) for s in first} == {("harder", v) for v in (2.0, 4.0, 6.0)}
    assert first[1].mission().speed_mps == 4.0
    survey = config.survey_xy_m
    assert max(x for x, _ in survey) - min(x for x, _ in survey) >= 60.0
    assert max(y for _, y in survey) - min(y for _, y in survey) >= 40.0


def test_the_harder_recipe_spans_the_issues_densities_and_reliefs():
    worlds = [harder_world(seed).world for seed in range(12)]
    assert {w.trees.density_per_ha for w in worlds} == {150.0, 200.0, 250.0, 300.0}
    assert {w.terrain.relief_amplitude_m for w in worlds} == {2.0, 2.5, 3.0}
    area = worlds[0].survey_area
    assert area.xmin_m <= -2.0 and area.xmax_m >= 58.0 and area.ymin_m <= -20.0 and area.ymax_m >= 20.0
    half = worlds[0].terrain.size_m / 2.0
    assert half >= max(abs(area.xmin_m), area.xmax_m, abs(area.ymin_m), area.ymax_m)


def test_a_suite_without_the_new_fields_keeps_its_definition_and_its_worlds():
    config = validate_suite({"worlds": [{"seeds": "0-1"}]})
    assert set(config.definition()) == {
        "worlds",
        "navigators",
        "camera",
        "max_mission_s",
        "survey_xy_m",
        "line_spacing_m",
        "faults",
    }
    specs = suite_worlds(config)
    assert [s.key for s in specs] == ["seed000_tangent_bug", "seed001_tangent_bug"]
    assert specs[0].scenario() == suite_world(0)
    world = (
        specs[0].scenario().world
    )  # the suite's recipe as it was: 60 m, 20 trees/ha at seed 0, 1.5 m relief
    assert (world.terrain.size_m, world.trees.density_per_ha, world.terrain.relief_amplitude_m) == (
        60.0,
        20.0,
        1.5,
    )
    assert specs[0].mission().speed_mps == 2.0
    moving = suite_worlds(validate_suite({"worlds": [{"seeds": "3"}], "world_type": "moving"}))[0]
    assert moving.scenario() == moving_world(3)
    area = moving.scenario().world.survey_area
    area_ha = (area.xmax_m - area.xmin_m) * (area.ymax_m - area.ymin_m) / 1e4
    assert moving.scenario().world.animals.count == round(96.0 * area_ha)  # seed 3: 96 animals per ha


@pytest.mark.parametrize(
    "extra, field",
    [
        ({"recipe": "jungle"}, "recipe"),
        ({"speeds_mps": [4, 4]}, "speeds_mps"),
        ({"speeds_mps": [12]}, "speeds_mps"),
    ],
)
def test_a_bad_recipe_or_speed_is_refused_naming_the_field(extra, field):
    with pytest.raises(ConfigError, match=field):
        validate_suite({"worlds": [{"seeds": "0"}], **extra})

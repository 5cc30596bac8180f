"""World building: config validation, reproducibility, terrain surface, object placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import yaml
from pydantic import ValidationError

from sim.assets import available_species
from sim.world import World
from sim.world_config import WorldConfig

SMALL = {
    "terrain": {"size_m": 40.0, "cell_m": 1.0, "texture_px": 256, "relief_amplitude_m": 1.0},
    "survey_area": {"xmin_m": -15.0, "xmax_m": 15.0, "ymin_m": -15.0, "ymax_m": 15.0},
    "trees": {"density_per_ha": 60.0, "clear_radius_m": 5.0},
    "rocks": {"count": 5},
    "bushes": {"count": 5},
    "specimens": {"count": 6, "include_shared": False},
}


@pytest.fixture(scope="module")
def world():
    w = World.build(WorldConfig.model_validate(SMALL), seed=3)
    yield w
    w.close()


def _summary(w: World) -> list[tuple]:
    return [
        (o.object_id, o.kind, o.species_id, tuple(np.round(o.position_world_m, 9)), o.radius_m, o.height_m)
        for o in w.objects
    ]


def test_same_seed_same_world_and_different_seed_differs(world):
    with World.build(WorldConfig.model_validate(SMALL), seed=3) as again:
        assert _summary(again) == _summary(world)
        np.testing.assert_array_equal(again.heights_m, world.heights_m)
    with World.build(WorldConfig.model_validate(SMALL), seed=4) as other:
        assert not np.allclose(other.heights_m, world.heights_m)
        assert [o.position_world_m[0] for o in other.obstacles()][:5] != [
            o.position_world_m[0] for o in world.obstacles()
        ][:5]


@pytest.mark.parametrize(
    "data, field",
    [
        ({"trees": {"densty_per_ha": 3.0}}, "densty_per_ha"),
        ({"colour": "green"}, "colour"),
        ({"trees": {"density_per_ha": -1.0}}, "density_per_ha"),
        ({"survey_area": {"xmax_m": 100.0}}, "survey_area"),
        ({"trees": {"trunk_radius_m": [0.5, 0.2]}}, "trunk_radius_m"),
        ({"rocks": {"size_m": [2.0, 1.0]}}, "size_m"),
        ({"specimens": {"species": ["sim:unicorn"]}}, "species"),
        ({"terrain": {"size_m": 10.0, "cell_m": 3.0}}, "cell_m"),
        ({"home": {"lat_deg": 95.0}}, "lat_deg"),
    ],
)
def test_bad_config_names_the_field(data, field):
    with pytest.raises(ValidationError) as info:
        WorldConfig.model_validate(data)
    assert field in str(info.value)


def test_default_scenario_file_validates():
    path = Path(__file__).resolve().parents[2] / "sim" / "scenarios" / "default.yaml"
    doc = yaml.safe_load(path.read_text())
    assert doc["seed"] == 7
    config = WorldConfig.model_validate(doc["world"])
    assert config == WorldConfig()  # the file spells out the model defaults


def test_terrain_height_matches_pybullet_ray_cast(world):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-19.5, 19.5, (300, 2))
    starts = [[x, y, 50.0] for x, y in xy]
    ends = [[x, y, -50.0] for x, y in xy]
    hits = p.rayTestBatch(starts, ends, physicsClientId=world.client_id)
    on_terrain = np.array([h[0] == world.terrain_id for h in hits])
    assert on_terrain.sum() > 150  # most rays miss the trees
    z_ray = np.array([h[3][2] for h in hits])[on_terrain]
    z_model = world.terrain_height_m(xy[on_terrain, 0], xy[on_terrain, 1])
    assert np.max(np.abs(z_ray - z_model)) < 0.01
    assert world.terrain_height_m(0.0, 0.0) == pytest.approx(0.0, abs=1e-9)  # home on the ground


def test_objects_placement(world):
    cfg = world.config
    trees = [o for o in world.objects if o.kind == "tree"]
    specimens = [o for o in world.objects if o.kind == "specimen"]
    assert len(trees) >= 0.8 * round(cfg.trees.density_per_ha * 0.16)
    assert len(specimens) == cfg.specimens.count
    for t in trees:
        assert np.hypot(*t.position_world_m[:2]) >= cfg.trees.clear_radius_m
        lo, hi = cfg.trees.canopy_radius_m
        assert lo <= t.radius_m <= hi
    a = cfg.survey_area
    for s in specimens:
        x, y, z = s.position_world_m
        assert a.xmin_m <= x <= a.xmax_m and a.ymin_m <= y <= a.ymax_m
        assert z == pytest.approx(world.terrain_height_m(x, y), abs=1e-9)
        assert cfg.specimens.height_m[0] <= s.height_m <= cfg.specimens.height_m[1]
        for t in trees:  # never inside a tree's footprint
            assert np.hypot(*(s.position_world_m[:2] - t.position_world_m[:2])) > t.radius_m + s.radius_m
    for o in world.objects:
        assert world.object_by_id(o.object_id) is o
    assert world.object_by_id(-1) is None
    assert all(o.kind != "terrain" for o in world.obstacles())


def test_specimens_cover_the_available_species(world):
    builtin = {s.species_id for s in available_species(include_shared=False)}
    assert {"sim:duck", "sim:teddy", "sim:cat"} <= builtin
    ids = {o.species_id for o in world.objects if o.kind == "specimen"}
    assert ids == builtin  # 6 specimens cycle through the 3 built-in species
    assert set(world.species) == ids
    assert all(o.species_id is None for o in world.objects if o.kind != "specimen")


@pytest.mark.data
def test_shared_photos_add_species(shared_data):
    ids = {s.species_id for s in available_species(include_shared=True)}
    assert {"shared:squirrel", "shared:butterfly", "shared:fish", "shared:mandrill", "shared:plant"} <= ids
    assert all(s.source.is_file() for s in available_species(include_shared=True))


def test_world_picture(world, tmp_path):
    import cv2

    from sim.camera import StereoCamera, StereoCameraConfig
    from sim.picture import default_view_pose, write_world_picture

    camera = StereoCamera(StereoCameraConfig(width_px=160, height_px=120), world)
    pose = default_view_pose(world)
    assert pose[2, 3] == pytest.approx(world.terrain_height_m(*pose[:2, 3]) + 12.0)
    out = write_world_picture(world, tmp_path / "sub" / "world.png", camera=camera)
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > image.shape[0] > 400
    right_half = image[:, image.shape[1] // 2 :]
    assert right_half.std() > 20  # the camera view is there, not a blank panel

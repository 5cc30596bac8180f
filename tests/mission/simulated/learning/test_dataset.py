"""The policy dataset: labels against the world's geometry, the expert's choices, seed splits, determinism."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from mapping.errors import DataError, SimulationError
from mapping.tasks import TaskRunner
from mission.onboard.learned import labels
from mission.simulated.learning import dataset
from mission.simulated.learning.expert import RATE_HZ, SPEED_MPS, Expert, level_pose
from mission.simulated.suite_world import suite_world
from sim.rangefinder import horizontal_ranges_m
from sim.world import World
from sim.world_config import WorldConfig
from tests.sim._geometry import ray_to_disc_m

WORLD_SEED = 10003  # a suite world of 53 trees per hectare
SAMPLES = 10


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    out = tmp_path_factory.mktemp("policy_data")
    (path,) = dataset.render_dataset([WORLD_SEED], SAMPLES, out, seed=5, progress=False)
    return path, dataset.load_shards([path])


@pytest.fixture(scope="module")
def world():
    scenario = suite_world(WORLD_SEED)
    w = World.build(scenario.world, scenario.seed)
    yield w
    w.close()


def _terrain_hit_m(world, origin_xyz, heading, max_range):
    s = np.arange(0.0, max_range, 0.01)
    ground = world.terrain_height_m(origin_xyz[0] + s * np.cos(heading), origin_xyz[1] + s * np.sin(heading))
    above = np.flatnonzero(ground >= origin_xyz[2])
    return s[above[0]] if above.size else max_range


def test_arrays_follow_the_label_contract(shard):
    _, data = shard
    n = SAMPLES
    assert set(data) == set(dataset.ARRAYS)
    assert data["image"].shape == data["previous"].shape == (n, 240, 320)
    assert data["image"].dtype == data["previous"].dtype == np.uint8
    assert data["ranges_m"].shape == (n, 3) and data["ranges_m"].dtype == np.float32
    assert np.all((data["ranges_m"] >= 0.0) & (data["ranges_m"] <= labels.MAX_RANGE_M))
    np.testing.assert_array_equal(
        data["collision"], (data["ranges_m"][:, 1] < labels.COLLISION_DISTANCE_M).astype(np.uint8)
    )
    np.testing.assert_array_equal(data["steering"], labels.steering_from_yaw(data["expert_yaw_rad"]))
    np.testing.assert_array_equal(data["lrf_class"], labels.lrf_class_from_yaw(data["expert_yaw_rad"]))
    assert data["lrf_class"].dtype == np.int64 and data["collision"].dtype == np.uint8
    assert np.all(np.abs(data["expert_yaw_rad"]) <= np.pi)
    assert data["T_world_body"].shape == (n, 4, 4) and np.all(data["world_seed"] == WORLD_SEED)
    # Each previous image is another view than the current one (the pose moved 0.2 m).
    assert all(np.any(a != b) for a, b in zip(data["image"], data["previous"], strict=True))


def test_poses_fly_at_the_flight_height_and_touch_nothing(shard, world):
    _, data = shard
    T = data["T_world_body"].astype(float)
    heights = T[:, 2, 3] - world.terrain_height_m(T[:, 0, 3], T[:, 1, 3])
    np.testing.assert_allclose(heights, dataset.FLIGHT_ALTITUDE_AGL_M, atol=1e-4)
    np.testing.assert_allclose(T[:, 2, :3], [[0.0, 0.0, 1.0]] * len(T), atol=1e-6)  # level
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.25, physicsClientId=world.client_id)
    probe = p.createMultiBody(0.0, shape, -1, [0, 0, -100], physicsClientId=world.client_id)
    try:
        for pose in T:
            p.resetBasePositionAndOrientation(
                probe, pose[:3, 3].tolist(), [0, 0, 0, 1], physicsClientId=world.client_id
            )
            for o in world.obstacles():
                assert not p.getClosestPoints(probe, o.object_id, 0.0, physicsClientId=world.client_id)
    finally:
        p.removeBody(probe, physicsClientId=world.client_id)


def test_each_range_lies_between_the_nearest_footprint_and_the_nearest_trunk_ahead(shard, world):
    """Footprints (canopy discs) enclose every obstacle and the terrain can rise: nothing is hit nearer than
    the nearer of the two; every trunk reaches the flight height: nothing farther than the nearest trunk."""
    _, data = shard
    obstacles = world.obstacles()
    trunks = []
    for o in obstacles:
        if o.kind == "tree":
            (cylinder,) = p.getCollisionShapeData(o.object_id, -1, physicsClientId=world.client_id)
            trunks.append((o.position_world_m[:2], cylinder[3][1]))
    offsets = np.linspace(-labels.RANGE_FAN_HALF_WIDTH_RAD, labels.RANGE_FAN_HALF_WIDTH_RAD, 11)
    max_range = labels.MAX_RANGE_M
    tight = 0
    for T, ranges in zip(data["T_world_body"].astype(float), data["ranges_m"], strict=True):
        xy, yaw = T[:2, 3], float(np.arctan2(T[1, 0], T[0, 0]))
        for bearing, measured in zip(labels.RANGE_BEARINGS_RAD, ranges, strict=True):
            headings = yaw + bearing + offsets
            footprint = min(
                ray_to_disc_m(xy, h, o.position_world_m[:2], o.radius_m, max_range)
                for o in obstacles
                for h in headings
            )
            ground = min(_terrain_hit_m(world, T[:3, 3], h, max_range) for h in headings)
            trunk = min(ray_to_disc_m(xy, h, c, r, max_range) for c, r in trunks for h in headings)
            assert min(footprint, ground) - 0.03 <= measured <= min(trunk, ground) + 0.03
            tight += abs(measured - min(trunk, ground)) < 0.03
    assert tight >= 0.5 * data["ranges_m"].size  # most fans read a trunk, the ground or nothing: exactly


def test_render_is_deterministic_resumable_and_seeded(shard, tmp_path):
    path, data = shard
    stamp = path.stat().st_mtime_ns
    assert dataset.render_dataset([WORLD_SEED], SAMPLES, path.parent, seed=5, progress=False) == [path]
    assert path.stat().st_mtime_ns == stamp  # kept, not rendered again
    (again,) = dataset.render_dataset([WORLD_SEED], SAMPLES, tmp_path, seed=5, progress=False)
    assert again.read_bytes() == path.read_bytes()  # the same file, byte for byte
    other = dataset.load_shards([again])
    for name in dataset.ARRAYS:
        np.testing.assert_array_equal(other[name], data[name], err_msg=name)
    (reseeded,) = dataset.render_dataset([WORLD_SEED], 3, tmp_path, seed=6, progress=False)
    assert reseeded.name != again.name
    assert not np.allclose(dataset.load_shards([reseeded])["T_world_body"], data["T_world_body"][:3])


def test_worker_processes_write_the_serial_shards_byte_for_byte(shard, tmp_path):
    seeds = [WORLD_SEED + 1, WORLD_SEED]
    serial = dataset.render_dataset(seeds, SAMPLES, tmp_path / "serial", seed=5, progress=False)
    pooled = dataset.render_dataset(
        seeds, SAMPLES, tmp_path / "pool", seed=5, progress=False, runner=TaskRunner(workers=2)
    )
    assert [p.name for p in pooled] == [p.name for p in serial]
    assert sorted(p.name for p in (tmp_path / "pool").iterdir()) == sorted(p.name for p in serial)  # no tmp
    for a, b in zip(serial, pooled, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert pooled[1].read_bytes() == shard[0].read_bytes()


def test_seed_splits_are_disjoint_and_never_the_benchs():
    splits = [set(dataset.TRAIN_SEEDS), set(dataset.VALIDATION_SEEDS), set(dataset.TEST_SEEDS)]
    for i, a in enumerate(splits):
        assert min(a) >= 10000  # the bench and the suite use 0-999
        for b in splits[i + 1 :]:
            assert not a & b


def test_moving_worlds_where_the_build_has_none_are_a_clear_error(tmp_path, monkeypatch):
    from mission.simulated import suite_world as suite

    monkeypatch.delattr(suite, "moving_world", raising=False)
    with pytest.raises(SimulationError, match="moving"):
        dataset.render_dataset([WORLD_SEED], 2, tmp_path, seed=0, moving=True)
    assert not list(tmp_path.iterdir())


def test_bad_input_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError):
        dataset.render_dataset([WORLD_SEED], 0, tmp_path, seed=0)
    with pytest.raises(DataError):
        dataset.load_shards([])
    bad = tmp_path / "bad.npz"
    np.savez(bad, image=np.zeros((1, 2, 2), np.uint8))
    with pytest.raises(DataError, match="missing"):
        dataset.load_shards([bad])
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="cannot read"):
        dataset.load_shards([tmp_path / "broken.npz"])


# ------------------------------------------------------------------------------------------ the expert
TRUNKS = {
    "terrain": {"size_m": 40.0, "texture_px": 64, "relief_amplitude_m": 0.0},
    "survey_area": {"xmin_m": -15.0, "xmax_m": 15.0, "ymin_m": -15.0, "ymax_m": 15.0},
    "trees": {"density_per_ha": 0.0},
    "rocks": {"count": 0},
    "bushes": {"count": 0},
    "specimens": {"count": 0},
}


@pytest.fixture(scope="module")
def one_trunk():
    """A flat world with a single tree at (5, 0): a 0.3 m trunk, its canopy well above the flight height."""
    w = World.build(WorldConfig.model_validate(TRUNKS), seed=0)
    cid = w.client_id
    trunk = p.createCollisionShape(p.GEOM_CYLINDER, radius=0.3, height=6.0, physicsClientId=cid)
    body = p.createMultiBody(0.0, trunk, -1, [5.0, 0.0, 2.5], physicsClientId=cid)
    from sim.world import WorldObject

    w._add(WorldObject(body, "tree", None, np.array([5.0, 0.0, 0.0]), 0.3, 5.5))
    yield w
    w.close()


def test_the_expert_turns_away_from_a_trunk_dead_ahead_and_flies_straight_when_clear(one_trunk):
    expert = Expert(one_trunk, 0.25, dataset.FLIGHT_ALTITUDE_AGL_M)
    ahead = expert.heading_change_rad(level_pose(2.5, 0.0, 1.5, 0.0), (15.0, 0.0))
    assert ahead is not None and abs(ahead) > labels.LRF_TURN_THRESHOLD_RAD
    assert labels.lrf_class_from_yaw(ahead) != 1
    # The direction it turns to passes the trunk inflated by 0.25 + 0.35 m (0.9 m in all) by the side.
    assert 2.5 * np.sin(abs(ahead)) >= 0.9 - 0.1
    for yaw in (0.0, 0.4, -1.0):
        clear = expert.heading_change_rad(
            level_pose(-5.0, 5.0, 1.5, yaw), (-5.0 + 12 * np.cos(yaw), 5.0 + 12 * np.sin(yaw))
        )
        assert clear == pytest.approx(0.0, abs=1e-9)
    # Off to one side of the goal bearing: the clear-way expert turns toward the goal.
    assert expert.heading_change_rad(level_pose(-5.0, 5.0, 1.5, 0.5), (7.0, 5.0)) == pytest.approx(
        -0.5, abs=1e-9
    )


def test_an_expert_flight_goes_round_the_trunk_at_the_flight_speed_and_yaw_rate(one_trunk):
    expert = Expert(one_trunk, 0.25, dataset.FLIGHT_ALTITUDE_AGL_M)
    flight = expert.fly((0.0, 0.0), (10.0, 0.3))
    xy = flight.T_world_body[:, :2, 3]
    assert flight.status.value == "reached" and np.linalg.norm(xy[-1] - (10.0, 0.3)) < 1.0
    np.testing.assert_allclose(np.linalg.norm(np.diff(xy, axis=0), axis=1), SPEED_MPS / RATE_HZ, atol=1e-9)
    assert min(np.hypot(*(xy - (5.0, 0.0)).T)) >= 0.3 + 0.25  # never touches the trunk
    yaw = np.arctan2(flight.T_world_body[:, 1, 0], flight.T_world_body[:, 0, 0])
    rate = np.abs(np.angle(np.exp(1j * np.diff(yaw)))) * RATE_HZ
    assert rate.max() <= np.radians(60.0) + 1e-9
    assert np.abs(flight.expert_yaw_rad).max() > labels.LRF_TURN_THRESHOLD_RAD  # it did turn


# ------------------------------------------------------------------------------------- walking animals
def _moving_world_or_skip():
    from mission.simulated import suite_world as suite

    if not hasattr(suite, "moving_world"):
        pytest.skip("this build has no moving worlds")
    return suite.moving_world


MOVING_SEED = 10014  # 36 animals among 34 trees per hectare


@pytest.fixture(scope="module")
def moving_samples():
    """A moving world's drawn samples (no renders) and the same world without its animals."""
    from mission.simulated.learning.poses import PoseSampler

    scenario = _moving_world_or_skip()(MOVING_SEED)
    static = suite_world(MOVING_SEED)
    with World.build(scenario.world, scenario.seed) as world, World.build(static.world, static.seed) as bare:
        assert world.animals
        sampler = PoseSampler(world, 0.25, dataset.FLIGHT_ALTITUDE_AGL_M, np.random.default_rng(2))
        samples = sampler.draw(30)
        yield world, bare, sampler, samples


def test_in_a_moving_world_the_ranges_see_the_animals_where_they_are_then(moving_samples):
    world, bare, sampler, samples = moving_samples
    assert len(set(samples.t_ns.tolist())) > 10  # the samples are spread over the animals' time
    cid = world.client_id
    probe = p.createMultiBody(
        0.0,
        p.createCollisionShape(p.GEOM_SPHERE, radius=0.25, physicsClientId=cid),
        -1,
        [0, 0, -100],
        physicsClientId=cid,
    )
    shortened = 0
    try:
        for T, t_ns in zip(samples.T_world_body, samples.t_ns, strict=True):
            args = (labels.RANGE_BEARINGS_RAD, labels.RANGE_FAN_HALF_WIDTH_RAD, labels.MAX_RANGE_M)
            world.move_animals(int(t_ns))
            with_animals = horizontal_ranges_m(world, T, *args)
            without = horizontal_ranges_m(bare, T, *args)
            assert np.all(with_animals <= without + 1e-5)  # the animals only add obstacles
            shortened += int(np.sum(with_animals < without - 0.05))
            # No pose touches an animal where it stands at the pose's time.
            p.resetBasePositionAndOrientation(probe, T[:3, 3].tolist(), [0, 0, 0, 1], physicsClientId=cid)
            assert not any(
                p.getClosestPoints(probe, a.object_id, 0.0, physicsClientId=cid) for a in world.animals
            )
    finally:
        p.removeBody(probe, physicsClientId=cid)
    assert shortened >= 3


def test_the_expert_goes_round_an_animal_ahead_it_ignores_in_a_static_world(moving_samples):
    world, bare, sampler, _ = moving_samples
    static_expert = Expert(bare, 0.25, dataset.FLIGHT_ALTITUDE_AGL_M)
    expert = sampler.expert
    found = 0
    for t_ns in range(0, 60_000_000_000, 2_000_000_000):
        footprints = world.animal_footprints(t_ns)
        for animal in footprints:
            centre = animal.position_world_m[:2]
            others = [o.position_world_m[:2] for o in footprints if o is not animal]
            if others and np.min(np.linalg.norm(np.array(others) - centre, axis=1)) < 5.0:
                continue  # in a herd the expert may fly a gap between two animals: one animal alone here
            for approach in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
                u = np.array([np.cos(approach), np.sin(approach)])
                xy, goal = centre - 2.5 * u, centre + 8.0 * u
                T = level_pose(*xy, 1.5, approach)
                if static_expert.heading_change_rad(T, goal) != 0.0:
                    continue  # something static in the way: not this test's case
                turn = expert.heading_change_rad(T, goal, t_ns)
                if turn is None or not static_expert.free(xy) or not expert.free(xy):
                    continue
                assert abs(turn) > labels.LRF_TURN_THRESHOLD_RAD
                found += 1
        if found >= 3:
            break
    assert found >= 3

"""Walking animals: free seeded paths, motion as a pure function of time, no change to animal-free worlds,
collisions with the vehicle, and what the camera sees."""

from __future__ import annotations

import hashlib

import numpy as np
import pybullet as p
import pytest
from pydantic import ValidationError

from mapping.frames import make_transform, rotation_from_rpy
from mapping.messages import StereoFrame
from mission.simulated.suite_world import moving_world, suite_world
from sim.animals import AnimalPath
from sim.camera import StereoCamera
from sim.controller import PositionSetpoint
from sim.picture import default_view_pose
from sim.simulator import Simulator
from sim.world import World
from sim.world_config import WorldConfig

# Digests of suite_world(3) at 160x120 (objects, and a stereo frame from a low view) on main before animals
# existed: a world without animals must stay exactly that world. The frame's was taken again when the terrain
# came to be drawn in tiles with crops of its texture (sim/render_culling.py: the same depth and
# segmentation, colours changed by texture-coordinate rounding only, tests/sim/test_render_culling.py).
SUITE3_OBJECTS_SHA256 = "1bcc29aa6aef6967ddde5fc3b4798cb9523600a4aaa0a9eba2da1d259fdce475"
SUITE3_FRAME_SHA256 = "e8f9a20a24f19d5a9850ed4f59f3fd5367b85bc3f51d5c7a51a811b48a53e226"


def with_animals(scenario, **animals):
    w = scenario.world
    world = w.model_copy(update={"animals": w.animals.model_copy(update=animals)})
    return scenario.model_copy(update={"world": world})


def object_digest(world: World) -> str:
    digest = hashlib.sha256()
    for o in world.objects:
        pos, q = p.getBasePositionAndOrientation(o.object_id, physicsClientId=world.client_id)
        fields = (o.object_id, o.kind, o.radius_m, o.height_m, tuple(o.position_world_m), pos, q)
        digest.update(repr(fields).encode())
    return digest.hexdigest()


def frame_digest(world: World, camera_config) -> str:
    rendered = StereoCamera(camera_config, world).render(default_view_pose(world, altitude_m=1.5))
    digest = hashlib.sha256()
    for a in (rendered.image_left, rendered.image_right, rendered.segmentation_left, rendered.depth_left_m):
        digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def dense_worlds():
    """Three moving worlds, two of them at the densest forest (120 trees/ha), 12 animals each."""
    worlds = [World.build(moving_world(seed, 160, 120, per_ha=48.0).world, seed) for seed in (9, 19, 4)]
    yield worlds
    for w in worlds:
        w.close()


def test_count_zero_is_the_world_it_was():
    scenario = suite_world(3, 160, 120)
    assert scenario.world.animals.count == 0
    with World.build(scenario.world, 3) as world:
        assert world.animals == []
        assert object_digest(world) == SUITE3_OBJECTS_SHA256
        assert frame_digest(world, scenario.camera) == SUITE3_FRAME_SHA256


def test_adding_animals_moves_no_static_object():
    plain, moving = suite_world(3, 160, 120), moving_world(3, 160, 120)
    with World.build(plain.world, 3) as a, World.build(moving.world, 3) as b:
        assert len(b.animals) == moving.world.animals.count > 0
        static_a = [(o.object_id, o.kind, tuple(o.position_world_m), o.radius_m) for o in a.obstacles()]
        static_b = [(o.object_id, o.kind, tuple(o.position_world_m), o.radius_m) for o in b.obstacles()]
        assert static_a == static_b  # obstacles() lists the static obstacles only
        assert all(o.kind != "animal" for o in b.obstacles())


def test_moving_world_count_follows_the_density():
    for seed, count in ((3, 24), (13, 36), (23, 48)):
        assert moving_world(seed).world.animals.count == count


def test_paths_keep_off_trunks_and_ground_obstacles(dense_worlds):
    """Walk every animal round its whole loop: its body never touches a trunk, rock or bush (pybullet's
    exact contact query), stays inside the survey area and off the home clearing."""
    for world in dense_worlds:
        assert len(world.animals) == 12
        cfg, area = world.config.animals, world.config.survey_area
        static = world.obstacles()
        centres = np.array([o.position_world_m[:2] for o in static])
        for animal in world.animals:
            path = animal.path
            steps = np.linspace(0.0, path.length_m / path.speed_mps, int(path.length_m / 0.2), endpoint=False)
            for t_s in steps:
                t_ns = round(t_s * 1e9)
                xy, heading = path.pose_at(t_ns)
                assert np.hypot(*xy) >= cfg.clear_radius_m
                assert area.xmin_m <= xy[0] <= area.xmax_m and area.ymin_m <= xy[1] <= area.ymax_m
                animal.place(world.client_id, xy, heading, world.terrain_height_m(*xy))
                near = np.flatnonzero(np.hypot(*(centres - xy).T) < animal.shape.footprint_radius_m + 3.5)
                for i in near:
                    # A tree: its trunk (the base link) only; canopies hang above most animals.
                    kwargs = {"linkIndexB": -1} if static[i].kind == "tree" else {}
                    contact = p.getClosestPoints(
                        animal.object_id, static[i].object_id, 0.0, physicsClientId=world.client_id, **kwargs
                    )
                    assert not contact, (
                        f"seed {world.seed}: animal {animal.object_id} touches {static[i].kind}"
                    )


def test_motion_is_continuous_at_the_configured_speed(dense_worlds):
    world = dense_worlds[0]
    lo, hi = world.config.animals.speed_mps
    dt_ns = 5_000_000  # the IMU period
    for animal in world.animals:
        path = animal.path
        assert lo <= path.speed_mps <= hi
        t_ns = np.arange(0, 20_000_000_000, dt_ns)
        xy = np.array([path.pose_at(t)[0] for t in t_ns])
        steps_m = np.hypot(*np.diff(xy, axis=0).T)
        # Never a jump; along a straight stretch exactly the speed (a corner cuts the chord a little).
        assert steps_m.max() <= path.speed_mps * dt_ns * 1e-9 + 1e-9
        assert np.median(steps_m) == pytest.approx(path.speed_mps * dt_ns * 1e-9, rel=1e-6)
        # The walk loops: one lap later the animal is back where it was.
        lap_ns = path.length_m / path.speed_mps * 1e9
        for t in (0, 3_300_000_000):
            np.testing.assert_allclose(path.pose_at(t)[0], path.pose_at(round(t + lap_ns))[0], atol=1e-6)


def test_same_seed_same_animals_and_pure_in_time():
    scenario = moving_world(13, 160, 120)
    with World.build(scenario.world, 13) as a, World.build(scenario.world, 13) as b:
        times = [0, 1_234_567_890, 60_000_000_000]
        # Moving one world's animals about in between changes nothing: poses depend only on t_ns.
        b.move_animals(7_000_000_000)
        for t in times:
            pa, ha = a.animal_poses(t)
            pb, hb = b.animal_poses(t)
            np.testing.assert_array_equal(pa, pb)
            np.testing.assert_array_equal(ha, hb)
        b.move_animals(times[1])
        footprints = b.animal_footprints(times[1])
        for animal, footprint in zip(b.animals, footprints, strict=True):
            pos, _ = p.getBasePositionAndOrientation(animal.object_id, physicsClientId=b.client_id)
            np.testing.assert_allclose(pos[:2], footprint.position_world_m[:2], atol=1e-9)
            assert footprint.kind == "animal" and b.object_by_id(animal.object_id).kind == "animal"
    with World.build(moving_world(14, 160, 120).world, 14) as c:
        assert not np.allclose(c.animal_poses(times[1])[0][:3], pa[:3])  # another seed, other animals


def test_bad_animal_config_names_the_field():
    for data, field in (
        ({"animals": {"height_m": [2.0, 1.0]}}, "height_m"),
        ({"animals": {"vertices": [2, 5]}}, "vertices"),
        ({"animals": {"count": -1}}, "count"),
        ({"animals": {"legs": 4}}, "legs"),
    ):
        with pytest.raises(ValidationError) as info:
            WorldConfig.model_validate(data)
        assert field in str(info.value)
    with pytest.raises(ValueError, match="3 corners"):
        AnimalPath(np.zeros((2, 2)), 1.0, 0.0)


def mid_side_ns(path: AnimalPath, not_before_ns: int = 0, min_side_m: float = 6.0) -> int:
    """The first time from ``not_before_ns`` the animal is half way along a side of its loop at least
    ``min_side_m`` long (so it walks straight for a while before and after)."""
    closed = np.vstack([path.vertices_xy_m, path.vertices_xy_m[:1]])
    lengths = np.hypot(*np.diff(closed, axis=0).T)
    assert lengths.max() >= min_side_m
    lap_ns = path.length_m / path.speed_mps * 1e9
    times = []
    for side in np.flatnonzero(lengths >= min_side_m):
        arc_m = lengths[:side].sum() + lengths[side] / 2.0
        t_ns = (arc_m - path.phase_m) % path.length_m / path.speed_mps * 1e9
        times.append(t_ns + np.ceil(max(not_before_ns - t_ns, 0) / lap_ns) * lap_ns)
    return round(min(times))


def body_origin_world_m(world: World, animal, t_ns: int) -> np.ndarray:
    xy, _ = animal.path.pose_at(t_ns)
    return np.array([*xy, world.terrain_height_m(*xy) + animal.shape.origin_above_ground_m])


def origin_pixel_and_face_depth(camera: StereoCamera, T_world_body, origin_world_m, toward_xy, half_length_m):
    """Where the animal's body origin projects, and the depth of the ray through it where it meets the
    torso's front face (the face ``half_length_m`` from the origin toward ``toward_xy``)."""
    T_world_cam = T_world_body @ camera.rig.cam0.T_body_cam
    origin_cam = (np.linalg.inv(T_world_cam) @ np.append(origin_world_m, 1.0))[:3]
    u, v = camera.rig.cam0.project(origin_cam)[0]
    eye = T_world_cam[:3, 3]
    ahead = toward_xy - origin_world_m[:2]
    ahead /= np.hypot(*ahead)
    along = float((eye[:2] - origin_world_m[:2]) @ ahead)  # camera's distance in front of the origin
    return u, v, (1.0 - half_length_m / along) * origin_cam[2]


def facing_view(world: World, animal, t_ns: int, distance_m: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """A body pose (T_world_body) ``distance_m`` ahead of the animal at ``t_ns``, 1 m up, facing it; and
    the eye's xy."""
    xy, heading = animal.path.pose_at(t_ns)
    eye_xy = xy + distance_m * np.array([np.cos(heading), np.sin(heading)])
    T_world_body = make_transform(
        rotation_from_rpy(0.0, 0.0, heading + np.pi), [*eye_xy, world.terrain_height_m(*eye_xy) + 1.0]
    )
    return T_world_body, eye_xy


def test_camera_sees_an_animal_in_front_where_it_is(dense_worlds):
    world = dense_worlds[2]
    camera = StereoCamera(moving_world(world.seed, 160, 120).camera, world)
    animal = world.animals[0]
    # Half way along a long side of its loop, and a camera 4 m ahead of the animal, facing it.
    t_ns = mid_side_ns(animal.path)
    world.move_animals(t_ns)
    T_world_body, eye_xy = facing_view(world, animal, t_ns)
    rendered = camera.render(T_world_body, right=False)
    mask = rendered.segmentation_left == animal.object_id
    assert mask.sum() >= 200
    # It is rendered where its pose says: its body origin's pixel shows its front face at the right depth.
    origin = body_origin_world_m(world, animal, t_ns)
    u, v, depth_m = origin_pixel_and_face_depth(
        camera, T_world_body, origin, eye_xy, animal.shape.torso_half_m[0]
    )
    col, row = round(u), round(v)
    assert mask[row, col]
    assert rendered.depth_left_m[row, col] == pytest.approx(depth_m, abs=0.03)
    # Ten seconds later it has walked on (>= 4 m) and is no longer there.
    world.move_animals(t_ns + 10_000_000_000)
    later = camera.render(T_world_body, right=False).segmentation_left
    assert (later == animal.object_id).sum() < mask.sum() / 4


def test_parallel_right_image_sees_the_animals_where_the_parent_does(dense_worlds):
    """The right image rendered in the child process (its own copy of the world) shows the animals at the
    parent's time."""
    world = dense_worlds[2]
    config = moving_world(world.seed, 160, 120).camera
    serial = StereoCamera(config, world)
    parallel = StereoCamera(config.model_copy(update={"parallel_right_image": True}), world)
    try:
        animal = world.animals[1]
        t_ns = mid_side_ns(animal.path, 30_000_000_000)
        world.move_animals(t_ns)
        T_world_body, _ = facing_view(world, animal, t_ns)
        a, b = serial.render(T_world_body), parallel.render(T_world_body)
        assert (a.segmentation_left == animal.object_id).sum() >= 200
        np.testing.assert_array_equal(a.image_right, b.image_right)
    finally:
        parallel.close()


def test_an_animal_walking_into_a_hovering_vehicle_is_a_collision():
    """The vehicle hovers facing an animal that walks into it: a collision of kind "animal", and every frame
    shows the animal where it is at that frame's time (render and contact checks see one world)."""
    scenario = with_animals(suite_world(0, 96, 72), count=1, speed_mps=(1.0, 1.0), height_m=(1.6, 1.6))
    with Simulator(scenario) as simulator:
        world = simulator.world
        (animal,) = world.animals
        # Wait where the animal will be at t >= 8 s (mid-side: it comes straight on), far from there while
        # the vehicle takes off (4 s).
        arrive_ns = mid_side_ns(animal.path, 8_000_000_000)
        point, heading = animal.path.pose_at(arrive_ns)
        early = [animal.path.pose_at(t)[0] for t in range(0, 4_000_000_000, 100_000_000)]
        assert min(np.hypot(*(np.array(early) - point).T)) > 3.0
        simulator.reset_on_ground(*point, yaw_rad=heading + np.pi)  # facing the oncoming animal
        hover_z = world.terrain_height_m(*point) + 0.7
        simulator.set_setpoint(PositionSetpoint(np.array([*point, hover_z]), heading + np.pi))
        frames = []
        deadline_ns = arrive_ns + 2_000_000_000
        while not simulator.collisions and simulator.t_ns < deadline_ns:
            T_world_body = simulator.state.T_world_body.copy()  # the pose a frame of this step is rendered at
            frames += [(m, T_world_body) for m in simulator.step() if isinstance(m, StereoFrame)]
        assert len(simulator.collisions) == 1
        collision = simulator.collisions[0]
        assert collision.kind == "animal" and collision.object_id == animal.object_id
        assert collision.speed_mps < 0.3  # hovering: the animal walked into the vehicle
        # The torso's front (or the head, higher up) meets the sphere.
        radius_m = scenario.vehicle.radius_m
        earliest_ns = arrive_ns - (animal.shape.nose_m + radius_m + 0.2) * 1e9
        latest_ns = arrive_ns - (animal.shape.torso_half_m[0] + radius_m - 0.2) * 1e9
        assert earliest_ns <= collision.t_ns <= latest_ns
        # The frames of the last 2 s before the touch: the animal at the depth its pose at that t gives.
        camera = simulator.camera
        checked = 0
        for frame, T_world_body in frames:
            if frame.t_ns < collision.t_ns - 2_000_000_000:
                continue
            origin = body_origin_world_m(world, animal, frame.t_ns)
            u, v, depth_m = origin_pixel_and_face_depth(
                camera, T_world_body, origin, point, animal.shape.torso_half_m[0]
            )
            col, row = round(u), round(v)
            if not (0 <= col < 96 and 0 <= row < 72):
                continue  # too close to see its middle
            assert frame.segmentation_left[row, col] == animal.object_id
            assert frame.depth_left_m[row, col] == pytest.approx(depth_m, abs=0.03)
            checked += 1
        assert checked >= 10

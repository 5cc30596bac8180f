"""Stereo camera: calibration matches the rendered geometry, depth, stereo alignment, segmentation boxes."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from pydantic import ValidationError

from mapping.frames import invert_transform, make_transform, rotation_from_rpy, transform_points
from sim.camera import StereoCamera, StereoCameraConfig, boxes_from_segmentation
from sim.scenario import load_scenario
from sim.world import World
from sim.world_config import WorldConfig

from .test_world import SMALL

W, H = 320, 240
MARKER_Z = 30.0  # markers float far above the trees, against the sky


@pytest.fixture(scope="module")
def world():
    w = World.build(WorldConfig.model_validate(SMALL), seed=5)
    yield w
    w.close()


@pytest.fixture(scope="module")
def level_camera(world):
    return StereoCamera(StereoCameraConfig(width_px=W, height_px=H, pitch_down_deg=0.0), world)


def _box(world: World, centre, half, rgba=(1, 0, 0, 1)) -> int:
    cid = world.client_id
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba), physicsClientId=cid)
    return p.createMultiBody(0, -1, vis, list(centre), physicsClientId=cid)


def _sphere(world: World, centre, radius_m: float) -> int:
    cid = world.client_id
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=radius_m, rgbaColor=[1, 0, 0, 1], physicsClientId=cid)
    return p.createMultiBody(0, -1, vis, list(centre), physicsClientId=cid)


@pytest.fixture(scope="module")
def markers(world):
    """Red spheres at known places in front of a level body at (0, 0, MARKER_Z) facing +x (east).

    Spheres, because the centroid of a sphere's image is its projected centre to well under 0.1 px here.
    """
    centres = np.array(
        [[6.0, 0.0, 0.0], [5.0, 2.5, 1.5], [7.0, -4.0, -2.0], [4.0, 1.5, -1.2], [6.5, -1.0, 3.0]]
    )
    centres[:, 2] += MARKER_Z
    ids = [_sphere(world, c, 0.2) for c in centres]
    return centres, ids


def _pose(x=0.0, y=0.0, z=MARKER_Z, yaw=0.0, pitch=0.0):
    return make_transform(rotation_from_rpy(0.0, pitch, yaw), [x, y, z])


def test_config_validation():
    with pytest.raises(ValidationError, match="rate_hz"):
        StereoCameraConfig(rate_hz=50.0)
    with pytest.raises(ValidationError, match="widht_px"):
        StereoCameraConfig.model_validate({"widht_px": 10})
    with pytest.raises(ValidationError, match="far_m"):
        StereoCameraConfig(near_m=5.0, far_m=1.0)


def test_rig_is_rectified(level_camera):
    rig = level_camera.rig
    np.testing.assert_allclose(rig.T_cam0_cam1[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rig.T_cam0_cam1[:3, 3], [0.12, 0.0, 0.0], atol=1e-12)
    cam0 = rig.cam0
    assert cam0.fx_px == pytest.approx(W / 2)  # 90 deg hfov
    # TinyRenderer's pixel grid (see sim.camera): measured, then pinned here and by the projection test.
    assert (cam0.cx_px, cam0.cy_px) == (W / 2, H / 2 - 1)
    # Pitched rig: the optical axis points forward and down by the pitch.
    pitched = StereoCamera(StereoCameraConfig(pitch_down_deg=15.0), level_camera.world).rig.cam0
    z_axis_body = pitched.T_body_cam[:3, 2]
    np.testing.assert_allclose(
        z_axis_body, [np.cos(np.radians(15)), 0.0, -np.sin(np.radians(15))], atol=1e-12
    )


def _red_centroids(image: np.ndarray, expected_px: np.ndarray, radius: int = 14) -> np.ndarray:
    r, g, b = (image[..., k].astype(int) for k in range(3))
    red = (r > 80) & (g < 60) & (b < 60)
    out = []
    for u, v in expected_px:
        u0, v0 = int(round(u)), int(round(v))
        window = np.zeros_like(red)
        window[max(v0 - radius, 0) : v0 + radius + 1, max(u0 - radius, 0) : u0 + radius + 1] = True
        rows, cols = np.nonzero(red & window)
        assert len(rows) > 3, f"no marker near {u0, v0}"
        out.append([cols.mean(), rows.mean()])
    return np.array(out)


def test_projection_depth_and_stereo_alignment(level_camera, markers):
    centres, ids = markers
    T_world_body = _pose()
    frame = level_camera.render(T_world_body)
    rig = level_camera.rig
    T_cam0_world = invert_transform(T_world_body @ rig.cam0.T_body_cam)
    T_cam1_world = invert_transform(T_world_body @ rig.cam1.T_body_cam)
    p_cam0 = transform_points(T_cam0_world, centres)
    uv0 = rig.cam0.project(p_cam0)
    uv1 = rig.cam1.project(transform_points(T_cam1_world, centres))
    # Segmentation centroids of each marker land on the projected centre.
    for body, expected in zip(ids, uv0, strict=True):
        rows, cols = np.nonzero(frame.segmentation_left == body)
        assert len(rows) > 3
        np.testing.assert_allclose([cols.mean(), rows.mean()], expected, atol=0.5)
    # The same for colour in both images; rows agree and disparity is f * B / Z.
    c0 = _red_centroids(frame.image_left, uv0)
    c1 = _red_centroids(frame.image_right, uv1)
    np.testing.assert_allclose(c0, uv0, atol=0.5)
    np.testing.assert_allclose(c1, uv1, atol=0.5)
    np.testing.assert_allclose(c0[:, 1], c1[:, 1], atol=0.5)
    disparity = c0[:, 0] - c1[:, 0]
    np.testing.assert_allclose(disparity, rig.cam0.fx_px * rig.baseline_m / p_cam0[:, 2], atol=0.5)
    # Sky is inf depth and -1 segmentation.
    assert frame.segmentation_left[0, 0] == -1 and np.isinf(frame.depth_left_m[0, 0])


def test_depth_on_a_box_face(world, level_camera):
    # A 2 m cube whose west face (x = 8 m) faces the camera squarely: optical z on the face is 8 - x_cam.
    body = _box(world, [9.0, -20.0, MARKER_Z], [1.0, 1.0, 1.0], rgba=(0.2, 0.4, 0.9, 1))
    T_world_body = _pose(y=-20.0)
    frame = level_camera.render(T_world_body, right=False)
    assert frame.image_right is None
    face = frame.segmentation_left == body
    assert face.sum() > 500
    x_cam = (T_world_body @ level_camera.rig.cam0.T_body_cam)[0, 3]
    z_true = 8.0 - x_cam
    depth = frame.depth_left_m[face]
    assert np.median(np.abs(depth - z_true)) < 0.005 * z_true
    assert np.percentile(np.abs(depth - z_true), 95) < 0.01 * z_true


def test_terrain_depth_matches_ray_cast(world):
    cam = StereoCamera(StereoCameraConfig(width_px=160, height_px=120, pitch_down_deg=45.0), world)
    T_world_body = _pose(x=-2.0, y=3.0, z=8.0, yaw=0.7)
    frame = cam.render(T_world_body, right=False)
    T_world_cam = T_world_body @ cam.rig.cam0.T_body_cam
    K_inv = np.linalg.inv(cam.rig.cam0.K)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(60):
        u, v = int(rng.integers(10, 150)), int(rng.integers(10, 110))
        if frame.segmentation_left[v, u] != world.terrain_id:
            continue
        ray_cam = K_inv @ [u, v, 1.0]
        end = transform_points(T_world_cam, ray_cam * 200.0)
        hit = p.rayTest(T_world_cam[:3, 3].tolist(), end.tolist(), physicsClientId=world.client_id)[0]
        if hit[0] != world.terrain_id:
            continue
        z_true = (invert_transform(T_world_cam) @ [*hit[3], 1.0])[2]
        assert frame.depth_left_m[v, u] == pytest.approx(z_true, rel=0.005)
        checked += 1
    assert checked > 20


def test_rendering_is_reproducible(world):
    config = StereoCameraConfig(width_px=96, height_px=72)
    pose = _pose(x=-10.0, y=-10.0, z=6.0, yaw=0.8, pitch=0.2)
    with World.build(WorldConfig.model_validate(SMALL), seed=5) as twin:
        a = StereoCamera(config, twin).render(pose)
    with World.build(WorldConfig.model_validate(SMALL), seed=5) as twin:
        b = StereoCamera(config, twin).render(pose)
    np.testing.assert_array_equal(a.image_left, b.image_left)
    np.testing.assert_array_equal(a.image_right, b.image_right)
    np.testing.assert_array_equal(a.depth_left_m, b.depth_left_m)
    np.testing.assert_array_equal(a.segmentation_left, b.segmentation_left)
    assert a.image_left.std() > 20  # textured, not a flat colour


def test_specimen_boxes_have_the_right_species(world):
    cam = StereoCamera(StereoCameraConfig(width_px=W, height_px=H, pitch_down_deg=20.0), world)
    specimens = [o for o in world.objects if o.kind == "specimen"]
    seen = set()
    for s in specimens:
        # Stand 3 m west of the specimen, 1.5 m up, looking east at it.
        pose = _pose(*(s.position_world_m[:2] - [3.0, 0.0]), s.position_world_m[2] + 1.5)
        frame = cam.render(pose, right=False)
        boxes = boxes_from_segmentation(frame.segmentation_left, world, min_pixels=30)
        mine = [b for b in boxes if b[0] == s.object_id]
        if not mine:  # hidden behind a rock or bush from this side
            continue
        object_id, species_id, x0, y0, x1, y1, count = mine[0]
        assert species_id == s.species_id
        assert 0 <= x0 <= x1 < W and 0 <= y0 <= y1 < H and count <= (x1 - x0 + 1) * (y1 - y0 + 1)
        T_cam_world = invert_transform(pose @ cam.rig.cam0.T_body_cam)
        top = s.position_world_m + [0.0, 0.0, 0.5 * s.height_m]
        u, v = cam.rig.cam0.project(transform_points(T_cam_world, top))[0]
        assert x0 - 1 <= u <= x1 + 1 and y0 - 1 <= v <= y1 + 1
        for b in boxes:
            assert world.object_by_id(b[0]).species_id == b[1]
        seen.add(s.species_id)
    assert len(seen) >= 2


def test_segmentation_maps_to_world_objects(world):
    cam = StereoCamera(StereoCameraConfig(width_px=160, height_px=120, pitch_down_deg=10.0), world)
    frame = cam.render(_pose(x=-18.0, y=-18.0, z=3.0, yaw=np.pi / 4), right=False)
    ids = set(np.unique(frame.segmentation_left).tolist()) - {-1}
    kinds = {world.object_by_id(i).kind for i in ids}
    assert "tree" in kinds and "terrain" in kinds


def test_parallel_right_image_matches_serial_render():
    """The child-process right image is the same image the parent renders itself."""
    scenario = load_scenario(seed=11)
    world = World.build(scenario.world, scenario.seed)
    serial = StereoCamera(scenario.camera.model_copy(update={"width_px": 160, "height_px": 120}), world)
    parallel = StereoCamera(
        scenario.camera.model_copy(update={"width_px": 160, "height_px": 120, "parallel_right_image": True}),
        world,
    )
    try:
        T_world_body = np.eye(4)
        T_world_body[:3, 3] = [0.0, 0.0, 6.0]
        for yaw in (0.0, 1.0):
            T_world_body[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
            a, b = serial.render(T_world_body), parallel.render(T_world_body)
            np.testing.assert_array_equal(a.image_right, b.image_right)
            np.testing.assert_array_equal(a.image_left, b.image_left)
            assert a.image_right.std() > 5  # a real view, not a blank image
    finally:
        parallel.close()
        world.close()

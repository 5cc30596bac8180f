"""Culled renders: the terrain tiles are pybullet's heightfield, and hiding what a view cannot see changes no
pixel."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from mapping.frames import make_transform, rotation_from_rpy
from sim.assets import terrain_texture
from sim.camera import StereoCamera, StereoCameraConfig
from sim.render_culling import ViewCuller, terrain_tiles
from sim.view_render import render_view
from sim.world import World
from sim.world_config import WorldConfig

from .test_world import SMALL

W, H = 320, 240
# SMALL with walking animals and the shared species meshes too.
WORLD = {**SMALL, "specimens": {"count": 8, "include_shared": True}, "animals": {"count": 4}}


@pytest.fixture(scope="module")
def world():
    w = World.build(WorldConfig.model_validate(WORLD), seed=7)
    yield w
    w.close()


@pytest.fixture(scope="module")
def camera(world):
    return StereoCamera(StereoCameraConfig(width_px=W, height_px=H), world)


def _poses(world: World, count: int, seed: int = 1) -> list[np.ndarray]:
    """Body poses over the terrain: low and tilted like a flight, and some high looking down."""
    rng = np.random.default_rng(seed)
    half = world.config.terrain.size_m / 2.0
    poses = []
    for k in range(count):
        x, y = rng.uniform(-0.8 * half, 0.8 * half, 2)
        high = k % 4 == 0
        z = float(world.terrain_height_m(x, y)) + (rng.uniform(10.0, 30.0) if high else rng.uniform(1.0, 6.0))
        pitch = 0.8 if high else rng.uniform(-0.3, 0.3)
        R = rotation_from_rpy(rng.uniform(-0.2, 0.2), pitch, rng.uniform(-np.pi, np.pi))
        poses.append(make_transform(R, np.array([x, y, z])))
    return poses


def _render_everything(camera: StereoCamera, T_world_body: np.ndarray):
    """The left image, depth (metres) and segmentation with every part of the world shown."""
    c = camera.config
    T_world_cam = T_world_body @ camera.rig.cam0.T_body_cam
    rgb, z_m, seg = render_view(camera.world, T_world_cam, camera.rig.cam0, c.near_m, c.far_m, cull=False)
    return rgb, z_m.astype(np.float32), seg


def test_culled_renders_are_the_whole_scenes_renders(world, camera):
    hidden = []
    for k, T in enumerate(_poses(world, 16)):
        world.move_animals(k * 700_000_000)
        culled = camera.render(T, right=False)
        hidden.append(int((~world._culler._shown).sum()))
        rgb, depth, seg = _render_everything(camera, T)
        np.testing.assert_array_equal(culled.image_left, rgb)
        np.testing.assert_array_equal(culled.depth_left_m, depth)
        np.testing.assert_array_equal(culled.segmentation_left, seg)
    # It hides something: most of the parts lie outside a low, level view.
    assert np.median(hidden) > 0.4 * len(world._culler._shown)


def test_terrain_pixels_keep_the_terrains_id(world, camera):
    T = make_transform(rotation_from_rpy(0.0, 0.6, 0.0), np.array([0.0, 0.0, 8.0]))
    seg = camera.render(T, right=False).segmentation_left
    ground = seg == world.terrain_id
    assert ground.mean() > 0.3
    assert set(np.unique(seg).tolist()) <= {-1} | {o.object_id for o in world.objects}


def test_tiles_draw_pybullets_heightfield(world, camera):
    """The tiles against pybullet's own heightfield visual (the base, shown, with the tiles hidden): the same
    depth, and the same colours but for texture-coordinate rounding."""
    cid = world.client_id
    texture = p.loadTexture(
        str(terrain_texture(world.seed, world.config.terrain.texture_px)), physicsClientId=cid
    )
    poses = _poses(world, 8, seed=2)
    tiles = [camera.render(T, right=False) for T in poses]
    world.show_all()
    tiles_body = world._tiles_id
    links = range(p.getNumJoints(tiles_body, physicsClientId=cid))
    for link in links:
        p.changeVisualShape(tiles_body, link, rgbaColor=[1, 1, 1, 0], physicsClientId=cid)
    p.changeVisualShape(
        world.terrain_id, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=cid
    )
    try:
        differ = 0
        for T, tiled in zip(poses, tiles, strict=True):
            rgb, depth, _ = _render_everything(camera, T)
            np.testing.assert_array_equal(tiled.depth_left_m, depth)
            differ += int((tiled.image_left != rgb).sum())
        assert differ <= 1e-4 * len(poses) * rgb.size
    finally:
        p.changeVisualShape(world.terrain_id, -1, rgbaColor=[1, 1, 1, 0], physicsClientId=cid)
        for link in links:
            p.changeVisualShape(tiles_body, link, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)


def test_tiles_cover_the_grid_once_and_their_crops_the_texture():
    heights = np.random.default_rng(0).normal(size=(41, 41))
    tiles = terrain_tiles(heights, 0.5, 256)
    assert sum(len(t.vertices_m) for t in tiles) == 40 * 40 * 2 * 3
    assert all(
        np.allclose(np.linalg.norm(t.normals, axis=1), 1.0) and (t.normals[:, 2] > 0).all() for t in tiles
    )
    covered = np.zeros((256, 256), int)
    for t in tiles:
        c0, c1, r0, r1 = t.texture_crop_px
        covered[r0:r1, c0:c1] += 1
        assert ((t.uvs >= 0.0) & (t.uvs <= 1.0)).all()
    assert (covered >= 1).all() and (covered <= 4).all()  # neighbours share at most their edge texels
    big = terrain_tiles(np.zeros((301, 301)), 1.0, 2048)
    assert len(big) <= 127  # pybullet keeps at most 127 links of a body


def test_a_sphere_just_outside_the_view_is_hidden_and_one_touching_it_shown():
    cid = p.connect(p.DIRECT)
    try:
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.5, physicsClientId=cid)
        body = p.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=cid)
        cull = ViewCuller(cid, [(((body, -1),), np.zeros(3), 0.5)])
        # The sphere 10 m ahead of the camera and offset along x: its edge 0.5 m outside a 45 deg side plane
        # at 12 m (hidden), its centre on that plane at 10.5 m (the margins keep it), on the axis at 0.
        tan_half = 1.0
        for offset, shown in ((12.0, False), (10.5, True), (0.0, True)):
            T = make_transform(np.eye(3), np.array([-offset, 0.0, -10.0]))
            cull.show_only_visible(T, tan_half, tan_half, 0.1, 100.0)
            alpha = p.getVisualShapeData(body, physicsClientId=cid)[0][7][3]
            assert (alpha == 1.0) == shown
        T = make_transform(np.eye(3), np.array([0.0, 0.0, 2.0]))  # the sphere behind the camera
        cull.show_only_visible(T, tan_half, tan_half, 0.1, 100.0)
        assert p.getVisualShapeData(body, physicsClientId=cid)[0][7][3] == 0.0
    finally:
        p.disconnect(cid)

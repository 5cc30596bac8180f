"""The simulated survey world: textured terrain, trees, rocks, bushes, species specimens and walking animals.

A :class:`World` owns its own pybullet DIRECT client and is built reproducibly from a :class:`WorldConfig`
(:mod:`sim.world_config`) and a seed: the same pair gives the same objects (same body ids, same poses) and
the same rendered images.

Animals (:mod:`sim.animals`, none unless ``animals.count`` > 0) are the only things that move: they are built
last, from their own random stream, so they change no other object's id or pose; :meth:`World.move_animals`
puts them where they are at a simulated time (renders, contact queries and ray casts see them where the last
call put them), and :meth:`World.obstacles` keeps listing the static obstacles only.

Frames: world is local ENU in metres, origin at the home point on the ground (the terrain height at the
origin is 0), z up.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet as p

from sim import animals as animals_mod
from sim import assets
from sim.animals import Animal
from sim.assets import SpeciesInfo
from sim.bodies import fixed_pair_body
from sim.render_culling import ViewCuller, terrain_tiles
from sim.world_config import WorldConfig

logger = logging.getLogger(__name__)

ObjectKind = Literal["terrain", "tree", "rock", "bush", "specimen", "animal"]


@dataclass(slots=True)
class WorldObject:
    """One thing in the world, as ground truth for planners, collision checks and detection labels.

    Attributes:
        object_id: pybullet body unique id (what segmentation images hold).
        kind: "terrain", "tree", "rock", "bush", "specimen" or "animal".
        species_id: the species, for specimens only.
        position_world_m: (3,) ENU point where the object stands on the ground (its footprint centre); for an
            animal, where it stood at the last :meth:`World.move_animals`.
        radius_m: footprint radius, metres (a tree's canopy radius, the most a planner must keep clear of).
        height_m: top of the object above ``position_world_m[2]``, metres.
        ground_radius_m: footprint radius at the ground, metres: a tree's trunk radius; None for the others
            (their ``radius_m``).
    """

    object_id: int
    kind: ObjectKind
    species_id: str | None
    position_world_m: np.ndarray
    radius_m: float
    height_m: float
    ground_radius_m: float | None = None


class World:
    """A built world; use :meth:`World.build`. Call :meth:`close` (or use it as a context manager)."""

    def __init__(self, client_id: int, config: WorldConfig, seed: int) -> None:
        self.client_id = client_id
        self.config = config
        self.seed = seed
        self.objects: list[WorldObject] = []
        self.animals: list[Animal] = []
        self.animals_t_ns = 0  # the simulated time the animals' bodies stand at
        self.species: dict[str, SpeciesInfo] = {}
        self._by_id: dict[int, WorldObject] = {}
        self.heights_m = np.zeros((0, 0))  # (ny, nx) grid heights, row j = y, column i = x
        self._textures: dict[str, int] = {}
        self._culler: ViewCuller | None = None
        self._tiles_id: int | None = None  # the terrain tiles' body, once built

    # ------------------------------------------------------------------------------------------ building
    @classmethod
    def build(cls, config: WorldConfig, seed: int) -> World:
        """Connects a pybullet DIRECT client and builds the world from ``default_rng(seed)``."""
        client_id = p.connect(p.DIRECT)
        world = cls(client_id, config, seed)
        try:
            rng = np.random.default_rng(seed)
            world._build_terrain(rng)
            world._build_trees(rng)
            world._build_scatter(rng, "rock")
            world._build_scatter(rng, "bush")
            world._build_specimens(rng)
            world._build_animals()
        except Exception:
            world.close()
            raise
        kinds = ("tree", "rock", "bush", "specimen", "animal")
        counts = {k: sum(o.kind == k for o in world.objects) for k in kinds}
        logger.info("built world seed=%d: %s", seed, counts)
        return world

    def _texture(self, key: str, path) -> int:
        if key not in self._textures:
            self._textures[key] = p.loadTexture(str(path), physicsClientId=self.client_id)
        return self._textures[key]

    def _add(self, obj: WorldObject) -> WorldObject:
        self.objects.append(obj)
        self._by_id[obj.object_id] = obj
        return obj

    def _build_terrain(self, rng: np.random.Generator) -> None:
        cfg = self.config.terrain
        n = round(cfg.size_m / cfg.cell_m) + 1
        self._n = n
        self._half_m = cfg.size_m / 2.0
        axis = np.linspace(-self._half_m, self._half_m, n)
        x, y = np.meshgrid(axis, axis)
        # Sum of random plane waves with wavelengths around the configured one: smooth, gentle hills.
        heights = np.zeros_like(x)
        waves = 12
        for _ in range(waves):
            wavelength = cfg.relief_wavelength_m * rng.uniform(0.5, 2.0)
            direction = rng.uniform(0.0, 2.0 * np.pi)
            phase = rng.uniform(0.0, 2.0 * np.pi)
            k = 2.0 * np.pi / wavelength
            heights += np.cos(k * (np.cos(direction) * x + np.sin(direction) * y) + phase)
        heights *= cfg.relief_amplitude_m / np.sqrt(waves / 2.0)
        heights -= heights[n // 2, n // 2]  # home on the ground at z = 0
        self.heights_m = heights
        shape = p.createCollisionShape(
            p.GEOM_HEIGHTFIELD,
            meshScale=[cfg.cell_m, cfg.cell_m, 1.0],
            heightfieldData=heights.ravel().tolist(),
            numHeightfieldRows=n,
            numHeightfieldColumns=n,
            heightfieldTextureScaling=n - 1,
            physicsClientId=self.client_id,
        )
        # Bullet centres the heightfield's height range on the body origin.
        z_mid = 0.5 * (heights.min() + heights.max())
        body = p.createMultiBody(
            0, shape, -1, [0.0, 0.0, z_mid], [0, 0, 0, 1], physicsClientId=self.client_id
        )
        texture = self._texture("terrain", assets.terrain_texture(self.seed, cfg.texture_px))
        p.changeVisualShape(
            body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=self.client_id
        )
        self.terrain_id = body
        self._add(WorldObject(body, "terrain", None, np.zeros(3), self._half_m * np.sqrt(2.0), 0.0))

    def _sample_free(
        self,
        rng: np.random.Generator,
        bounds: tuple[float, float, float, float],
        radius_m: float,
        clear_radius_m: float,
        spacing: float = 1.0,
        tries: int = 200,
    ) -> np.ndarray | None:
        """Uniform xy in bounds, outside the home clear zone and not overlapping placed obstacles."""
        xmin, xmax, ymin, ymax = bounds
        for _ in range(tries):
            xy = np.array([rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)])
            if np.hypot(*xy) < clear_radius_m + radius_m:
                continue
            if all(
                np.hypot(*(xy - o.position_world_m[:2])) >= spacing * (radius_m + o.radius_m)
                for o in self.obstacles()
            ):
                return xy
        return None

    def _terrain_bounds(self, margin_m: float) -> tuple[float, float, float, float]:
        h = self._half_m - margin_m
        return (-h, h, -h, h)

    def _mesh_body(self, scale_xyz, texture: int, rgba, position, q_xyzw, with_collision: bool = True) -> int:
        mesh = str(assets.ellipsoid_mesh())
        cid = self.client_id
        vis = p.createVisualShape(p.GEOM_MESH, fileName=mesh, meshScale=list(scale_xyz), physicsClientId=cid)
        col = (
            p.createCollisionShape(p.GEOM_MESH, fileName=mesh, meshScale=list(scale_xyz), physicsClientId=cid)
            if with_collision
            else -1
        )
        body = p.createMultiBody(0, col, vis, list(position), list(q_xyzw), physicsClientId=cid)
        p.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=list(rgba), physicsClientId=cid)
        return body

    def _build_trees(self, rng: np.random.Generator) -> None:
        cfg = self.config.trees
        area_ha = self.config.terrain.size_m**2 / 1e4
        count = int(round(cfg.density_per_ha * area_ha))
        cid = self.client_id
        bark = self._texture("bark", assets.surface_texture("bark", self.seed))
        leaves = self._texture("leaves", assets.surface_texture("leaves", self.seed + 1))
        mesh = str(assets.ellipsoid_mesh())
        placed = 0
        for _ in range(count):
            trunk_r = rng.uniform(*cfg.trunk_radius_m)
            trunk_h = rng.uniform(*cfg.trunk_height_m)
            canopy_r = rng.uniform(*cfg.canopy_radius_m)
            canopy_h = canopy_r * rng.uniform(1.1, 1.6)  # vertical semi-axis
            tint = rng.uniform(0.8, 1.0, 3)
            xy = self._sample_free(rng, self._terrain_bounds(canopy_r), canopy_r, cfg.clear_radius_m, 0.7)
            if xy is None:
                continue
            z0 = float(self.terrain_height_m(*xy))
            sink = 0.5  # the trunk starts below ground so slopes never show a gap
            trunk_len = trunk_h + sink
            trunk_vis = p.createVisualShape(
                p.GEOM_CYLINDER, radius=trunk_r, length=trunk_len, physicsClientId=cid
            )
            trunk_col = p.createCollisionShape(
                p.GEOM_CYLINDER, radius=trunk_r, height=trunk_len, physicsClientId=cid
            )
            scale = [canopy_r, canopy_r, canopy_h]
            canopy_vis = p.createVisualShape(p.GEOM_MESH, fileName=mesh, meshScale=scale, physicsClientId=cid)
            canopy_col = p.createCollisionShape(
                p.GEOM_MESH, fileName=mesh, meshScale=scale, physicsClientId=cid
            )
            base_z = z0 - sink + trunk_len / 2.0
            # The canopy's centre sits a little below the trunk top, so the trunk disappears into it.
            canopy_offset = trunk_len / 2.0 + 0.6 * canopy_h
            body = fixed_pair_body(
                cid,
                (trunk_col, trunk_vis),
                (canopy_col, canopy_vis),
                [xy[0], xy[1], base_z],
                [0, 0, canopy_offset],
            )
            p.changeVisualShape(body, -1, textureUniqueId=bark, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
            p.changeVisualShape(body, 0, textureUniqueId=leaves, rgbaColor=[*tint, 1.0], physicsClientId=cid)
            height = trunk_h + 0.6 * canopy_h + canopy_h
            self._add(
                WorldObject(body, "tree", None, np.array([xy[0], xy[1], z0]), canopy_r, height, trunk_r)
            )
            placed += 1
        if placed < count:
            logger.warning("placed %d of %d trees: the terrain is too crowded", placed, count)

    def _build_scatter(self, rng: np.random.Generator, kind: Literal["rock", "bush"]) -> None:
        cfg = self.config.rocks if kind == "rock" else self.config.bushes
        texture = self._texture(kind, assets.surface_texture(kind, self.seed + (2 if kind == "rock" else 3)))
        clear = self.config.trees.clear_radius_m / 2.0
        for _ in range(cfg.count):
            size = rng.uniform(*cfg.size_m)
            if kind == "rock":
                semi = (
                    size
                    / 2.0
                    * np.array([rng.uniform(0.8, 1.2), rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.7)])
                )
                sink = 0.3 * semi[2]
            else:
                semi = (
                    size
                    / 2.0
                    * np.array([rng.uniform(0.9, 1.2), rng.uniform(0.9, 1.2), rng.uniform(0.7, 1.0)])
                )
                sink = 0.2 * semi[2]
            yaw = rng.uniform(0.0, 2.0 * np.pi)
            tint = rng.uniform(0.8, 1.0, 3)
            radius = float(semi[:2].max())
            xy = self._sample_free(rng, self._terrain_bounds(radius), radius, clear)
            if xy is None:
                continue
            z0 = float(self.terrain_height_m(*xy))
            q = p.getQuaternionFromEuler([0.0, 0.0, yaw])
            body = self._mesh_body(semi, texture, [*tint, 1.0], [xy[0], xy[1], z0 + semi[2] - sink], q)
            self._add(WorldObject(body, kind, None, np.array([xy[0], xy[1], z0]), radius, 2 * semi[2] - sink))

    def _build_specimens(self, rng: np.random.Generator) -> None:
        cfg = self.config.specimens
        species = assets.available_species(include_shared=cfg.include_shared)
        if cfg.species is not None:
            by_id = {s.species_id: s for s in species}
            missing = [s for s in cfg.species if s not in by_id]
            if missing:
                raise ValueError(f"specimens.species: {missing} not available on this machine")
            species = [by_id[s] for s in cfg.species]
        if not species or cfg.count == 0:
            return
        order = [species[i % len(species)] for i in range(cfg.count)]
        order = [order[i] for i in rng.permutation(len(order))]
        a = self.config.survey_area
        for info in order:
            height = rng.uniform(*cfg.height_m)
            yaw = rng.uniform(0.0, 2.0 * np.pi)
            body_kwargs = self._specimen_shapes(info, height)
            radius = body_kwargs.pop("radius_m")
            xy = self._sample_free(rng, (a.xmin_m, a.xmax_m, a.ymin_m, a.ymax_m), radius, 3.0, 1.2)
            if xy is None:
                logger.warning("no free place for a %s specimen", info.species_id)
                continue
            z0 = float(self.terrain_height_m(*xy))
            body = self._place_specimen(info, body_kwargs, xy, z0, yaw)
            self.species[info.species_id] = info
            self._add(
                WorldObject(body, "specimen", info.species_id, np.array([xy[0], xy[1], z0]), radius, height)
            )

    def _specimen_shapes(self, info: SpeciesInfo, height_m: float) -> dict:
        if info.kind == "photo":
            w_px, h_px = assets.image_size_px(info.source)
            width = height_m * w_px / h_px
            half = np.array([width / 2.0, width / 2.0, height_m / 2.0])
            return {"half": half, "radius_m": float(np.hypot(*half[:2]))}
        lo, hi = assets.mesh_bounds(info.source)
        if info.mesh_up_axis == "y":  # rotate +90 deg about x: mesh y -> world z, mesh z -> world -y
            lo, hi = np.array([lo[0], -hi[2], lo[1]]), np.array([hi[0], -lo[2], hi[1]])
        scale = height_m / (hi[2] - lo[2])
        half = (hi - lo) * scale / 2.0
        return {
            "scale": scale,
            "lo": lo * scale,
            "hi": hi * scale,
            "half": half,
            "radius_m": float(np.hypot(*half[:2])),
        }

    def _place_specimen(self, info: SpeciesInfo, shapes: dict, xy, z0: float, yaw: float) -> int:
        cid = self.client_id
        half = shapes["half"]
        q_yaw = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        if info.kind == "photo":
            vis = p.createVisualShape(
                p.GEOM_MESH, fileName=str(assets.box_mesh()), meshScale=list(2.0 * half), physicsClientId=cid
            )
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
            body = p.createMultiBody(
                0, col, vis, [xy[0], xy[1], z0 + half[2] - 0.05], q_yaw, physicsClientId=cid
            )
            texture = self._texture(info.species_id, assets.photo_texture(info))
            p.changeVisualShape(
                body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=cid
            )
            return body
        # Mesh: the visual mesh is placed so that its bounding box centre sits over xy and its bottom on
        # the ground; the collision box matches those bounds.
        scale, lo, hi = shapes["scale"], shapes["lo"], shapes["hi"]
        centre = (lo + hi) / 2.0
        q_up = p.getQuaternionFromEuler([np.pi / 2.0, 0.0, 0.0]) if info.mesh_up_axis == "y" else [0, 0, 0, 1]
        # Visual frame offset: the mesh origin relative to the box centre, in the body frame.
        vis = p.createVisualShape(
            p.GEOM_MESH,
            fileName=str(info.source),
            meshScale=[scale] * 3,
            visualFramePosition=list(-centre),
            visualFrameOrientation=q_up,
            rgbaColor=list(info.mesh_rgba),
            physicsClientId=cid,
        )
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
        body = p.createMultiBody(0, col, vis, [xy[0], xy[1], z0 + half[2] - 0.03], q_yaw, physicsClientId=cid)
        return body

    def _build_animals(self) -> None:
        if self.config.animals.count == 0:
            return  # draws nothing: the world is the one it was before animals existed
        static = self.obstacles()
        a = self.config.survey_area
        self.animals = animals_mod.build_animals(
            self.client_id,
            self.config.animals,
            animals_mod.animals_rng(self.seed),
            (a.xmin_m, a.xmax_m, a.ymin_m, a.ymax_m),
            np.array([o.position_world_m[:2] for o in static]).reshape(-1, 2),
            np.array([o.radius_m if o.ground_radius_m is None else o.ground_radius_m for o in static]),
            self._texture("fur", assets.surface_texture("fur", self.seed + 4)),
        )
        for footprint in self.animal_footprints(0):
            self._add(footprint)
        self.move_animals(0)

    # ------------------------------------------------------------------------------------------- animals
    def animal_poses(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Where the animals are at simulated time ``t_ns`` (pure: moves nothing).

        Returns:
            (N, 3) ENU ground points under the body origins (metres) and (N,) headings (ENU yaw, radians), in
            the order of :attr:`animals`.
        """
        if not self.animals:
            return np.zeros((0, 3)), np.zeros(0)
        poses = [animal.path.pose_at(t_ns) for animal in self.animals]
        xy = np.array([xy for xy, _ in poses])
        z = np.atleast_1d(self.terrain_height_m(xy[:, 0], xy[:, 1]))
        return np.column_stack([xy, z]), np.array([heading for _, heading in poses])

    def move_animals(self, t_ns: int) -> None:
        """Puts every animal's body (and its :class:`WorldObject` position) where it is at ``t_ns``; renders,
        contact checks and ray casts after this see the world at that time."""
        points, headings = self.animal_poses(t_ns)
        for animal, point, heading in zip(self.animals, points, headings, strict=True):
            animal.place(self.client_id, point[:2], float(heading), float(point[2]))
            self._by_id[animal.object_id].position_world_m = point
        self.animals_t_ns = int(t_ns)

    def animal_footprints(self, t_ns: int) -> list[WorldObject]:
        """The animals at ``t_ns`` as ground truth for planners and labels: one new :class:`WorldObject`
        (kind "animal", footprint circle round the body origin) each; moves nothing."""
        points, _ = self.animal_poses(t_ns)
        return [
            WorldObject(a.object_id, "animal", None, point, a.shape.footprint_radius_m, a.shape.height_m)
            for a, point in zip(self.animals, points, strict=True)
        ]

    # ------------------------------------------------------------------------------------------ rendering
    def show_only_visible(
        self, T_world_cam: np.ndarray, tan_half_h: float, tan_half_v: float, near_m: float, far_m: float
    ) -> None:
        """Hides the terrain tiles and static objects a camera cannot see (see :mod:`sim.render_culling`);
        call before each render, with that render's view. The images are those of the whole world.

        Args:
            T_world_cam: 4x4 pose of the camera (optical frame) in the world.
            tan_half_h, tan_half_v: tangents of the half fields of view, horizontal and vertical.
            near_m, far_m: the clip planes.
        """
        if self._culler is None:
            tiles = self._build_render_tiles()
            static = [o.object_id for o in self.obstacles()]
            self._culler = ViewCuller.of_bodies(self.client_id, static, tiles)
        self._culler.show_only_visible(T_world_cam, tan_half_h, tan_half_v, near_m, far_m)

    def _build_render_tiles(self) -> list[tuple[tuple[tuple[int, int], ...], np.ndarray, float]]:
        """Draws the terrain as tiles from now on (see :mod:`sim.render_culling`): one visual-only body whose
        links are the tiles, built at the first culled render (a world that never renders never pays for
        it), and the heightfield itself hidden. Returns the tiles as culling parts."""
        cfg, cid = self.config.terrain, self.client_id
        tiles = terrain_tiles(self.heights_m, cfg.cell_m, cfg.texture_px)
        visuals = [
            p.createVisualShape(
                p.GEOM_MESH,
                vertices=t.vertices_m.tolist(),
                indices=list(range(len(t.vertices_m))),
                uvs=t.uvs.tolist(),
                normals=t.normals.tolist(),
                physicsClientId=cid,
            )
            for t in tiles
        ]
        k = len(tiles)
        terrain_origin, _ = p.getBasePositionAndOrientation(self.terrain_id, physicsClientId=cid)
        body = p.createMultiBody(
            0,
            -1,
            -1,
            terrain_origin,  # the tiles' vertices are in the heightfield's frame
            [0, 0, 0, 1],
            linkMasses=[0] * k,
            linkCollisionShapeIndices=[-1] * k,
            linkVisualShapeIndices=visuals,
            linkPositions=[[0.0, 0.0, 0.0]] * k,
            linkOrientations=[[0, 0, 0, 1]] * k,
            linkInertialFramePositions=[[0, 0, 0]] * k,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * k,
            linkParentIndices=[0] * k,
            linkJointTypes=[p.JOINT_FIXED] * k,
            linkJointAxis=[[0, 0, 1]] * k,
            physicsClientId=cid,
        )
        for link, tile in enumerate(tiles):
            crop = assets.terrain_texture_crop(self.seed, cfg.texture_px, tile.texture_crop_px)
            texture = p.loadTexture(str(crop), physicsClientId=cid)
            p.changeVisualShape(
                body, link, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=cid
            )
        p.changeVisualShape(self.terrain_id, -1, rgbaColor=[1, 1, 1, 0], physicsClientId=cid)
        self._tiles_id = body
        return [(((body, link),), t.centre_m, t.radius_m) for link, t in enumerate(tiles)]

    def segmentation_ids(self, segmentation: np.ndarray) -> np.ndarray:
        """A segmentation image (int32 body ids) with the terrain tiles' body read as the terrain's id, in
        place; returns it."""
        if self._tiles_id is not None:
            segmentation[segmentation == self._tiles_id] = self.terrain_id
        return segmentation

    def show_all(self) -> None:
        """Shows everything :meth:`show_only_visible` hid (before a render from elsewhere that does not
        cull)."""
        if self._culler is not None:
            self._culler.show_all()

    # ------------------------------------------------------------------------------------------- queries
    def object_by_id(self, body_id: int) -> WorldObject | None:
        """The object a pybullet body id (e.g. a segmentation value) belongs to, or None (sky: -1)."""
        return self._by_id.get(int(body_id))

    def obstacles(self) -> list[WorldObject]:
        """The static obstacles: trees, rocks, bushes and specimens (not the terrain, not the animals: see
        :meth:`animal_footprints`)."""
        return [o for o in self.objects if o.kind not in ("terrain", "animal")]

    def terrain_height_m(self, x_m, y_m):
        """Terrain height (ENU z, metres) at ENU (x, y), exactly the surface pybullet collides with.

        Bullet splits each grid cell along the diagonal from (i+1, j) to (i, j+1); the height is linear on
        each of the two triangles. Points outside the terrain are clamped to its edge.

        Args:
            x_m, y_m: scalars or arrays of the same shape, metres.

        Returns:
            float for scalar input, else an array of the input shape.
        """
        cell = self.config.terrain.cell_m
        if np.ndim(x_m) == 0 and np.ndim(y_m) == 0:
            return self._terrain_height_at(float(x_m), float(y_m))
        fx = (np.clip(np.asarray(x_m, dtype=float), -self._half_m, self._half_m) + self._half_m) / cell
        fy = (np.clip(np.asarray(y_m, dtype=float), -self._half_m, self._half_m) + self._half_m) / cell
        i = np.clip(np.floor(fx).astype(int), 0, self._n - 2)
        j = np.clip(np.floor(fy).astype(int), 0, self._n - 2)
        u, v = fx - i, fy - j
        h = self.heights_m
        h00, h10, h01, h11 = h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]
        lower = u + v <= 1.0
        z = np.where(
            lower,
            h00 + u * (h10 - h00) + v * (h01 - h00),
            h11 + (1.0 - u) * (h01 - h11) + (1.0 - v) * (h10 - h11),
        )
        return z

    def _terrain_height_at(self, x_m: float, y_m: float) -> float:
        """:meth:`terrain_height_m` of one point, the same operations in Python floats (the physics asks
        for one point each step, where numpy's per-call overhead was most of the cost)."""
        half, cell, last = self._half_m, self.config.terrain.cell_m, self._n - 2
        fx = (min(max(x_m, -half), half) + half) / cell
        fy = (min(max(y_m, -half), half) + half) / cell
        i = min(max(math.floor(fx), 0), last)
        j = min(max(math.floor(fy), 0), last)
        u, v = fx - i, fy - j
        h = self.heights_m
        h00, h10, h01, h11 = float(h[j, i]), float(h[j, i + 1]), float(h[j + 1, i]), float(h[j + 1, i + 1])
        if u + v <= 1.0:
            return h00 + u * (h10 - h00) + v * (h01 - h00)
        return h11 + (1.0 - u) * (h01 - h11) + (1.0 - v) * (h10 - h11)

    def close(self) -> None:
        """Disconnects the pybullet client (idempotent)."""
        if self.client_id >= 0 and p.isConnected(self.client_id):
            p.disconnect(self.client_id)
        self.client_id = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

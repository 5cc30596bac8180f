"""What TinyRenderer draws: the terrain in tiles, and everything outside the view hidden.

TinyRenderer shades every triangle of every visual shape in the scene, in view or not, so a render's cost has
a part that grows with the whole world's triangles (a 120 m terrain of 1 m cells is 28,800 of them) beside
the part that grows with the pixels. Two things cut the first part without changing an image:

- the terrain is drawn as square tiles (the links of one visual-only body, built at the first culled render,
  so a world that never renders never builds them), each the very triangles, flat normals and texture
  coordinates of pybullet's own heightfield visual over its cells, with the crop of the texture under it;
  the heightfield stays the collision surface and is no longer drawn. ``World.segmentation_ids`` reads the
  tiles' body id in a segmentation image as the terrain's.
- before each render, :class:`ViewCuller` hides (alpha 0, which TinyRenderer skips) every tile and static
  object whose bounding sphere lies wholly outside the view frustum, and shows again what comes back in.
  The test is conservative (spheres from the collision AABBs, a margin on the radius and on the field of
  view), so the pixels are those of the whole scene. Walking animals are never hidden.

Frames: world ENU, metres; cameras OpenCV optical (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

TILE_CELLS = 12  # grid cells along a terrain tile's side, at least: small enough to cull, few enough links
MAX_TILES_PER_SIDE = 11  # pybullet keeps at most 127 links of a body

# The frustum test's slack: each sphere grows by this (metres) and this fraction of its radius, and the
# field of view's half-angle tangents by this fraction, so rounding never hides a visible part.
MARGIN_M = 0.05
MARGIN_RADIUS = 0.05
MARGIN_FOV = 0.05


@dataclass(frozen=True, slots=True)
class TerrainTile:
    """One tile of a heightfield's visual mesh.

    Attributes:
        vertices_m: (3 T, 3) vertices in the terrain body's frame (ENU axes, origin at the middle of the
            heights' range, where Bullet puts a heightfield's), three per triangle (flat shading needs them
            unshared).
        normals: (3 T, 3) unit face normals, one per vertex.
        uvs: (3 T, 2) texture coordinates within the tile's crop of the terrain's texture.
        texture_crop_px: (col0, col1, row0, row1): the crop, columns and rows of the texture image (ends
            excluded).
        centre_m: (3,) ENU centre of the tile's bounding box.
        radius_m: half the bounding box's diagonal.
    """

    vertices_m: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    texture_crop_px: tuple[int, int, int, int]
    centre_m: np.ndarray
    radius_m: float


def terrain_tiles(heights_m: np.ndarray, cell_m: float, texture_px: int) -> list[TerrainTile]:
    """The heightfield's visual mesh cut into square tiles of :data:`TILE_CELLS` cells or more (at most
    :data:`MAX_TILES_PER_SIDE` along a side; the last row and column of tiles take the remainder), row by row
    from -y, -x.

    The mesh is pybullet's: each cell split along the diagonal from grid point (i + 1, j) to (i, j + 1), face
    normals ``(a - b) x (a - c)``, and texture coordinates ``1 - i / (n - 1)``, ``1 - j / (n - 1)`` of the
    whole terrain's texture. TinyRenderer keeps a copy of a texture per visual shape, so each tile gets the
    crop of the texture under it (``texture_crop_px``) and coordinates within that crop, which pick the
    texels the whole texture's coordinates pick.

    Args:
        heights_m: (n, n) grid heights, ENU z, row j = y, column i = x; grid point (i, j) at
            ``(-half + i cell, -half + j cell)`` with ``half = (n - 1) cell / 2``.
        cell_m: grid spacing, metres.
        texture_px: side of the terrain's square texture, pixels.
    """
    n = heights_m.shape[0]
    tile_cells = max(TILE_CELLS, -(-(n - 1) // MAX_TILES_PER_SIDE))
    # Bullet stores the heights as float32 and centres their range on the body origin.
    h32 = heights_m.astype(np.float32).astype(float)
    origin_z = 0.5 * (h32.min() + h32.max())
    starts = range(0, n - 1, tile_cells)
    return [
        _tile(
            h32,
            cell_m,
            origin_z,
            texture_px,
            (i0, min(i0 + tile_cells, n - 1)),
            (j0, min(j0 + tile_cells, n - 1)),
        )
        for j0 in starts
        for i0 in starts
    ]


def _tile(
    h32: np.ndarray,
    cell_m: float,
    origin_z: float,
    texture_px: int,
    cols: tuple[int, int],
    rows: tuple[int, int],
) -> TerrainTile:
    n = h32.shape[0]
    half = (n - 1) * cell_m / 2.0
    i, j = np.meshgrid(np.arange(*cols), np.arange(*rows))
    i, j = i.ravel(), j.ravel()
    # Two triangles per cell: (i, j), (i+1, j), (i, j+1) and (i+1, j), (i+1, j+1), (i, j+1).
    ti = np.stack([i, i + 1, i, i + 1, i + 1, i], axis=1).reshape(-1, 3)
    tj = np.stack([j, j, j + 1, j, j + 1, j + 1], axis=1).reshape(-1, 3)
    tri = np.stack([-half + ti * cell_m, -half + tj * cell_m, h32[tj, ti] - origin_z], axis=-1)  # (T, 3, 3)
    normal = np.cross(tri[:, 0] - tri[:, 1], tri[:, 0] - tri[:, 2])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    u, crop_u = _crop_coordinates(1.0 - ti.ravel() / (n - 1), texture_px, flip=False)
    # v counts image rows from the bottom (OpenGL's convention, TinyRenderer's too).
    v, crop_v = _crop_coordinates(1.0 - tj.ravel() / (n - 1), texture_px, flip=True)
    vertices = tri.reshape(-1, 3)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return TerrainTile(
        vertices,
        np.repeat(normal, 3, axis=0),
        np.stack([u, v], axis=1),
        (*crop_u, *crop_v),
        (lo + hi) / 2.0 + [0.0, 0.0, origin_z],
        float(np.linalg.norm(hi - lo)) / 2.0,
    )


def _crop_coordinates(uv: np.ndarray, size_px: int, flip: bool) -> tuple[np.ndarray, tuple[int, int]]:
    """Texture coordinates ``uv`` of a whole texture ``size_px`` wide, as coordinates within the crop of the
    texels they span, and that crop (first texel, one past the last, in image order)."""
    texel = (1.0 - uv if flip else uv) * size_px
    first = int(np.floor(texel.min()))
    last = min(size_px, max(first + 1, int(np.ceil(texel.max()))))
    local = (texel - first) / (last - first)
    return (1.0 - local if flip else local), (first, last)


class ViewCuller:
    """Hides the parts of a pybullet scene that a view cannot see, and shows them again when it can.

    A part is one bounding sphere and the visual links it covers (hidden together). The culler owns the
    alpha of those links: nothing else may change their colour while it is in use.

    Args:
        client_id: the pybullet client.
        parts: one entry per part: ((body, link), ...) and the sphere's ENU centre (m) and radius (m).
    """

    def __init__(
        self, client_id: int, parts: list[tuple[tuple[tuple[int, int], ...], np.ndarray, float]]
    ) -> None:
        self._client = client_id
        self._links = [links for links, _, _ in parts]
        self._centres = np.array([c for _, c, _ in parts], dtype=float).reshape(-1, 3)
        self._radii = np.array([r for _, _, r in parts], dtype=float) * (1.0 + MARGIN_RADIUS) + MARGIN_M
        rgba = {}
        for links in self._links:
            for body, _ in links:
                if body not in rgba:
                    rgba[body] = {
                        d[1]: list(d[7]) for d in p.getVisualShapeData(body, physicsClientId=client_id)
                    }
        self._rgba = [[rgba[body][link] for body, link in links] for links in self._links]
        self._shown = np.ones(len(parts), dtype=bool)

    @classmethod
    def of_bodies(cls, client_id: int, bodies: list[int], extra_parts=()) -> ViewCuller:
        """A culler with one part per body (all its links, the sphere round their collision AABBs), and
        ``extra_parts`` as given."""
        parts = list(extra_parts)
        for body in bodies:
            links = tuple(range(-1, p.getNumJoints(body, physicsClientId=client_id)))
            boxes = np.array([p.getAABB(body, link, physicsClientId=client_id) for link in links])
            lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
            parts.append(
                (tuple((body, link) for link in links), (lo + hi) / 2.0, float(np.linalg.norm(hi - lo)) / 2.0)
            )
        return cls(client_id, parts)

    def show_only_visible(
        self, T_world_cam: np.ndarray, tan_half_h: float, tan_half_v: float, near_m: float, far_m: float
    ) -> None:
        """Shows the parts whose sphere may reach into the view and hides the others.

        Args:
            T_world_cam: 4x4 pose of the camera (optical frame) in the world.
            tan_half_h, tan_half_v: tangents of the half fields of view, horizontal and vertical.
            near_m, far_m: the clip planes' distances along the optical axis.
        """
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        c = (self._centres - t) @ R  # part centres in the camera frame
        r = self._radii
        visible = (c[:, 2] > near_m - r) & (c[:, 2] < far_m + r)
        for tan_half, axis in ((tan_half_h, 0), (tan_half_v, 1)):
            slope = tan_half * (1.0 + MARGIN_FOV)
            # Distance beyond each side plane x = +-z tan (or y), outward positive.
            beyond = (np.abs(c[:, axis]) - slope * c[:, 2]) / np.hypot(1.0, slope)
            visible &= beyond < r
        self._show(visible)

    def show_all(self) -> None:
        """Shows every part (for renders from outside :meth:`show_only_visible`'s views)."""
        self._show(np.ones_like(self._shown))

    def _show(self, shown: np.ndarray) -> None:
        """Gives each part whose state changes its colour back (shown) or alpha 0 (hidden)."""
        for k in np.flatnonzero(shown != self._shown):
            for (body, link), rgba in zip(self._links[k], self._rgba[k], strict=True):
                colour = rgba if shown[k] else [*rgba[:3], 0.0]
                p.changeVisualShape(body, link, rgbaColor=colour, physicsClientId=self._client)
        self._shown = shown

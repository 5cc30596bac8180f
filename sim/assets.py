"""Assets for the simulated world: the species registry, procedural textures and low-poly meshes.

Everything the default world needs comes from installed packages (pybullet_data meshes, scikit-image sample
photos) or is generated here from a seed, so a fresh clone builds its world without ``../shared``. When the
shared data folder holds ``species-images/``, its real photos add more species.

Generated files are cached under :func:`mapping.paths.cache_dir` keyed by a hash of their parameters, so
the same parameters always give the same file, and parallel processes never see a half-written file
(written to a temporary name, then renamed).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pybullet_data
import skimage.data

from mapping.paths import cache_dir, shared_data_dir

logger = logging.getLogger(__name__)

PYBULLET_DATA = Path(pybullet_data.getDataPath())
SKIMAGE_DATA = Path(skimage.data.__file__).resolve().parent

_ASSET_VERSION = 1  # bump when a generator changes, so stale cache files are not reused


# ------------------------------------------------------------------------------------------------ species
@dataclass(frozen=True, slots=True)
class SpeciesInfo:
    """One species the simulator can place as a specimen.

    Attributes:
        species_id: stable id, ``"sim:<name>"`` for built-in assets, ``"shared:<name>"`` for shared photos.
        scientific_name: Latin binomial (or the closest honest label for a toy asset).
        common_name: English name.
        kind: ``"mesh"`` (a textured 3D mesh) or ``"photo"`` (a photo on the faces of a box).
        source: the mesh (.obj) or photo file.
        mesh_up_axis: for meshes, the mesh's own up axis ("y" or "z"); the world is z-up.
        mesh_rgba: colour multiplied with the mesh's texture (meshes without a texture get this colour).
    """

    species_id: str
    scientific_name: str
    common_name: str
    kind: Literal["mesh", "photo"]
    source: Path
    mesh_up_axis: Literal["y", "z"] = "z"
    mesh_rgba: tuple[float, float, float, float] = field(default=(1.0, 1.0, 1.0, 1.0))


_BUILTIN_SPECIES = (
    SpeciesInfo("sim:duck", "Anas platyrhynchos", "mallard duck", "mesh", PYBULLET_DATA / "duck.obj", "y"),
    SpeciesInfo(
        "sim:teddy",
        "Ursus arctos",
        "brown bear (toy)",
        "mesh",
        PYBULLET_DATA / "teddy2_VHACD_CHs.obj",
        "y",
        (0.55, 0.35, 0.2, 1.0),
    ),
    SpeciesInfo("sim:cat", "Felis catus", "domestic cat", "photo", SKIMAGE_DATA / "chelsea.png"),
)

# file name in shared_data_dir()/species-images -> (species_id, scientific name, common name)
_SHARED_SPECIES = {
    "squirrel_cls.jpg": ("shared:squirrel", "Sciurus vulgaris", "red squirrel"),
    "butterfly.jpg": ("shared:butterfly", "Lepidoptera sp.", "butterfly"),
    "HappyFish.jpg": ("shared:fish", "Actinopterygii sp.", "fish"),
    "baboon.jpg": ("shared:mandrill", "Mandrillus sphinx", "mandrill"),
    "plant_alphamat.jpg": ("shared:plant", "Plantae sp.", "flowering plant"),
    # chelsea.png there is the same photo as scikit-image's, already the built-in "sim:cat".
}


def available_species(include_shared: bool = True) -> list[SpeciesInfo]:
    """The species this machine can place, built-in ones first, in a fixed order.

    Args:
        include_shared: also list the photos of ``shared_data_dir()/species-images`` when that folder exists.

    Returns:
        The species, ordered by built-in first then by shared file name, so a seed gives the same world.
    """
    species = [s for s in _BUILTIN_SPECIES if s.source.is_file()]
    if include_shared:
        folder = shared_data_dir() / "species-images"
        if folder.is_dir():
            for name in sorted(_SHARED_SPECIES):
                path = folder / name
                if path.is_file():
                    species_id, scientific, common = _SHARED_SPECIES[name]
                    species.append(SpeciesInfo(species_id, scientific, common, "photo", path))
    return species


def mesh_bounds(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (min (3,), max (3,)) of the vertices of a Wavefront OBJ, in its own units."""
    vertices = [
        [float(v) for v in line.split()[1:4]]
        for line in path.read_text().splitlines()
        if line.startswith("v ")
    ]
    points = np.asarray(vertices, dtype=float)
    return points.min(axis=0), points.max(axis=0)


def image_size_px(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, pixels."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return int(image.shape[1]), int(image.shape[0])


# ------------------------------------------------------------------------------------------------ caching
def cached_file(kind: str, params: dict, suffix: str, write: Callable[[Path], None]) -> Path:
    """Returns the cache file for (kind, params), calling ``write(tmp_path)`` first if it does not exist.

    Args:
        kind: short name used as the file name prefix.
        params: JSON-serialisable parameters; their hash keys the file.
        suffix: file suffix with its dot, e.g. ``".png"``.
        write: writes the file to the path it is given.
    """
    key = json.dumps({"kind": kind, "version": _ASSET_VERSION, **params}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    path = cache_dir() / "sim" / f"{kind}-{digest}{suffix}"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{suffix}")
        write(tmp)
        os.replace(tmp, path)
        logger.debug("generated %s", path)
    return path


def _write_png(image_rgb: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        if not cv2.imwrite(str(path), np.ascontiguousarray(image_rgb[..., ::-1])):
            raise OSError(f"cannot write {path}")

    return write


# ------------------------------------------------------------------------------------------------- noise
def fractal_noise(rng: np.random.Generator, size_px: int, base_cells: int, octaves: int) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (size_px, size_px) float32, non-periodic.

    Args:
        rng: generator the random grids are drawn from.
        size_px: output side, pixels.
        base_cells: cells across the coarsest octave (its feature size is size_px / base_cells).
        octaves: number of octaves, each twice as fine and half as strong as the one before.
    """
    total = np.zeros((size_px, size_px), np.float32)
    weight = 0.0
    for k in range(octaves):
        cells = min(base_cells * 2**k, size_px)
        grid = rng.random((cells + 1, cells + 1), dtype=np.float32)
        total += 0.5**k * cv2.resize(grid, (size_px, size_px), interpolation=cv2.INTER_CUBIC)
        weight += 0.5**k
    total /= weight
    lo, hi = np.percentile(total, [1, 99])
    return np.clip((total - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def _tile(gray: np.ndarray, size_px: int, rng: np.random.Generator) -> np.ndarray:
    """Tiles a grey photo to size_px with random flips per tile, as float in [0, 1] around mean 0.5."""
    tile = gray.astype(np.float32) / 255.0
    n = -(-size_px // tile.shape[0])
    rows = []
    for _ in range(n):
        row = []
        for _ in range(n):
            t = tile[:: rng.choice([-1, 1]), :: rng.choice([-1, 1])]
            row.append(t.T if rng.random() < 0.5 else t)
        rows.append(np.concatenate(row, axis=1))
    out = np.concatenate(rows, axis=0)[:size_px, :size_px]
    return out - out.mean() + 0.5


def _colourise(weights: list[np.ndarray], palette: list[tuple[int, int, int]]) -> np.ndarray:
    colour = np.zeros(weights[0].shape + (3,), np.float32)
    for w, rgb in zip(weights, palette, strict=True):
        colour += w[..., None] * np.asarray(rgb, np.float32)
    return colour


# ---------------------------------------------------------------------------------------------- textures
def terrain_texture(seed: int, size_px: int = 2048) -> Path:
    """A grass / dry-grass / soil / gravel ground texture, strong and non-repeating at every scale.

    Multi-octave noise decides where each ground type lies and modulates brightness; scikit-image's grass
    and gravel photos (tiled with random flips) add the photographic fine detail stereo matching needs.

    Args:
        seed: generator seed.
        size_px: side of the square texture, pixels.

    Returns:
        Path of the cached PNG.
    """

    def write(path: Path) -> None:
        rng = np.random.default_rng(seed)
        grass = _tile(skimage.data.grass(), size_px, rng)
        gravel = _tile(skimage.data.gravel(), size_px, rng)
        soil_mask = fractal_noise(rng, size_px, 6, 5)
        dry_mask = fractal_noise(rng, size_px, 10, 5)
        bright = fractal_noise(rng, size_px, 24, 6)
        fine = rng.random((size_px, size_px), dtype=np.float32)
        soil = np.clip((soil_mask - 0.62) * 6.0, 0.0, 1.0)
        dry = np.clip((dry_mask - 0.45) * 3.0, 0.0, 1.0) * (1.0 - soil)
        green = 1.0 - soil - dry
        colour = _colourise([green, dry, soil], [(78, 112, 44), (150, 140, 84), (112, 92, 70)])
        detail = np.where(soil > 0.5, gravel, grass)
        colour *= (0.55 + 0.9 * detail)[..., None] * (0.7 + 0.6 * bright)[..., None]
        colour *= (0.9 + 0.2 * fine)[..., None]
        _write_png(np.clip(colour, 0, 255).astype(np.uint8))(path)

    return cached_file("terrain", {"seed": seed, "size_px": size_px}, ".png", write)


def terrain_texture_crop(seed: int, size_px: int, crop_px: tuple[int, int, int, int]) -> Path:
    """A crop of :func:`terrain_texture` (cached PNG path): columns ``crop_px[0]:crop_px[1]``, rows
    ``crop_px[2]:crop_px[3]`` of the image."""

    def write(path: Path) -> None:
        image = cv2.imread(str(terrain_texture(seed, size_px)), cv2.IMREAD_COLOR)
        c0, c1, r0, r1 = crop_px
        if not cv2.imwrite(str(path), np.ascontiguousarray(image[r0:r1, c0:c1])):
            raise OSError(f"cannot write {path}")

    params = {"seed": seed, "size_px": size_px, "crop_px": list(crop_px)}
    return cached_file("terrain-crop", params, ".png", write)


def surface_texture(
    kind: Literal["bark", "leaves", "rock", "bush", "fur"], seed: int, size_px: int = 512
) -> Path:
    """Procedural texture for tree trunks, canopies, rocks, bushes or animals' fur (cached PNG path)."""

    def write(path: Path) -> None:
        rng = np.random.default_rng(seed)
        blotch = fractal_noise(rng, size_px, 8, 5)
        fine = fractal_noise(rng, size_px, 64, 3)
        if kind == "bark":
            # Vertical furrows: noise stretched along v (the cylinder's axis in pybullet's UV layout).
            stripes = cv2.resize(fractal_noise(rng, size_px, 32, 4)[:, : size_px // 16], (size_px, size_px))
            shade = 0.45 + 0.55 * (0.6 * stripes + 0.4 * fine)
            colour = _colourise([np.ones_like(shade)], [(105, 78, 55)]) * shade[..., None]
        elif kind == "rock":
            gravel = _tile(skimage.data.gravel(), size_px, rng)
            shade = 0.5 + 0.5 * (0.5 * gravel + 0.3 * blotch + 0.2 * fine)
            colour = _colourise([np.ones_like(shade)], [(150, 145, 135)]) * shade[..., None]
        elif kind == "fur":
            # Brown coat with dark patches and short hair strokes: texture enough for stereo matching.
            strokes = cv2.resize(fractal_noise(rng, size_px, 96, 2)[:, : size_px // 8], (size_px, size_px))
            patches = np.clip((blotch - 0.55) * 4.0, 0.0, 1.0)
            shade = 0.45 + 0.55 * (0.5 * strokes + 0.3 * fine + 0.2 * blotch)
            colour = _colourise([1.0 - patches, patches], [(176, 132, 86), (92, 66, 44)]) * shade[..., None]
        else:
            base = (52, 96, 34) if kind == "leaves" else (70, 90, 38)
            leaf = rng.random((size_px // 4, size_px // 4), dtype=np.float32)
            leaf = cv2.resize(leaf, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
            shade = 0.35 + 0.9 * (0.4 * leaf + 0.35 * blotch + 0.25 * fine)
            yellow = np.clip((blotch - 0.6) * 3.0, 0.0, 1.0)
            colour = _colourise([1.0 - yellow, yellow], [base, (120, 130, 50)]) * shade[..., None]
        _write_png(np.clip(colour, 0, 255).astype(np.uint8))(path)

    return cached_file(kind, {"seed": seed, "size_px": size_px}, ".png", write)


def photo_texture(species: SpeciesInfo, size_px: int = 256) -> Path:
    """A photo species' picture resized to a square power-of-two texture (cached PNG path)."""

    def write(path: Path) -> None:
        image = cv2.imread(str(species.source), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read species photo {species.source}")
        image = cv2.resize(image, (size_px, size_px), interpolation=cv2.INTER_AREA)
        # A dark frame makes the box edges (and so the specimen's outline) easy to match in stereo.
        cv2.rectangle(image, (0, 0), (size_px - 1, size_px - 1), (20, 20, 20), max(2, size_px // 64))
        if not cv2.imwrite(str(path), image):
            raise OSError(f"cannot write {path}")

    params = {"source": str(species.source), "mtime": species.source.stat().st_mtime_ns, "size_px": size_px}
    return cached_file("photo", params, ".png", write)


# ------------------------------------------------------------------------------------------------ meshes
def ellipsoid_mesh(segments: int = 12, rings: int = 8) -> Path:
    """A low-poly unit UV sphere OBJ with texture coordinates; scale it per axis for ellipsoids."""

    def write(path: Path) -> None:
        lines = ["# unit UV sphere, generated by sylvan sim.assets"]
        for i in range(rings + 1):
            theta = np.pi * i / rings
            for j in range(segments + 1):
                phi = 2.0 * np.pi * j / segments
                x, y, z = np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)
                lines.append(f"v {x:.6f} {y:.6f} {z:.6f}")
                lines.append(f"vn {x:.6f} {y:.6f} {z:.6f}")
                lines.append(f"vt {2.0 * j / segments:.6f} {1.0 - i / rings:.6f}")
        for i in range(rings):
            for j in range(segments):
                a = i * (segments + 1) + j + 1
                b, c, d = a + segments + 1, a + segments + 2, a + 1
                for tri in ((a, b, c), (a, c, d)):
                    if len({tuple(np.round(_vertex(k, segments, rings), 6)) for k in tri}) == 3:
                        lines.append("f " + " ".join(f"{k}/{k}/{k}" for k in tri))
        path.write_text("\n".join(lines) + "\n")

    return cached_file("ellipsoid", {"segments": segments, "rings": rings}, ".obj", write)


def _vertex(index_1based: int, segments: int, rings: int) -> np.ndarray:
    i, j = divmod(index_1based - 1, segments + 1)
    theta, phi = np.pi * i / rings, 2.0 * np.pi * j / segments
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])


def box_mesh() -> Path:
    """A unit cube OBJ (-0.5..0.5) whose every face shows the whole texture upright (u right, v up).

    pybullet's own box primitive maps only part of a texture to some faces; photo specimens need the whole
    photo on each side.
    """

    def write(path: Path) -> None:
        # Each face: centre normal n, right axis r, up axis u (as seen from outside).
        faces = [
            ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
            ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
            ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
            ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
            ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
            ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
        ]
        lines = ["# unit cube, generated by sylvan sim.assets"]
        for f, (n, r, u) in enumerate(faces):
            n, r, u = (np.asarray(a, float) for a in (n, r, u))
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                v = 0.5 * n + (du - 0.5) * r + (dv - 0.5) * u
                lines.append(f"v {v[0]:.3f} {v[1]:.3f} {v[2]:.3f}")
                lines.append(f"vt {du:.1f} {dv:.1f}")
            lines.append(f"vn {n[0]:.0f} {n[1]:.0f} {n[2]:.0f}")
            a = 4 * f + 1
            lines.append(f"f {a}/{a}/{f + 1} {a + 1}/{a + 1}/{f + 1} {a + 2}/{a + 2}/{f + 1}")
            lines.append(f"f {a}/{a}/{f + 1} {a + 2}/{a + 2}/{f + 1} {a + 3}/{a + 3}/{f + 1}")
        path.write_text("\n".join(lines) + "\n")

    return cached_file("box", {}, ".obj", write)

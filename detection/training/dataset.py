"""Detection datasets rendered from seeded simulator worlds, written in the YOLO txt layout.

Layout (readable by Ultralytics and most YOLO tools)::

    root/data.yaml                 path, train/val/test image folders, names, nc (+ Sylvan keys)
    root/images/<split>/<name>.jpg RGB views, 640x480 by default
    root/labels/<split>/<name>.txt one line per box: ``class cx cy w h`` normalised to [0, 1]
    root/meta/<split>.jsonl        per image: world seed, camera pose, per box range (m) and visibility

The split is fixed by the world seed (:func:`split_for_seed`): seeds >= ``TEST_SEED_START`` are test worlds,
are never rendered into train or val; within the rest, every fifth seed is validation. Two real-photo species
(``NOVEL_SPECIES``) are left out of the train and val worlds, so the novelty check can be scored on them.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pybullet as p
import yaml
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm

from mapping.calibration import PinholeCamera
from mapping.config import read_yaml
from mapping.tasks import TaskRunner
from sim import assets
from sim.camera import StereoCameraConfig, boxes_from_segmentation, rig_from_config
from sim.view_render import render_view
from sim.world import World
from sim.world_config import (
    ScatterConfig,
    SpecimensConfig,
    SurveyAreaConfig,
    TerrainConfig,
    WorldConfig,
)

logger = logging.getLogger(__name__)

TEST_SEED_START = 10_000
NOVEL_SPECIES = ("shared:fish", "shared:plant")
SPLITS = ("train", "val", "test")


def split_for_seed(seed: int) -> str:
    """The split a world seed belongs to: ``"test"`` (>= 10000), ``"val"`` (seed % 5 == 4) or ``"train"``."""
    if seed < 0:
        raise ValueError(f"seed {seed} must be >= 0")
    if seed >= TEST_SEED_START:
        return "test"
    return "val" if seed % 5 == 4 else "train"


def all_species_ids() -> list[str]:
    """Every species this machine can place, in the fixed order of ``sim.assets.available_species``."""
    return [s.species_id for s in assets.available_species(include_shared=True)]


def training_species_ids() -> list[str]:
    """Species the detector is trained on and the catalogue knows: all available minus ``NOVEL_SPECIES``."""
    return [s for s in all_species_ids() if s not in NOVEL_SPECIES]


class RenderConfig(BaseModel):
    """How views are sampled (metres, degrees, pixels)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # 640x480: near the ZED 2i's smallest mode (VGA, 672x376). The detector sees it letterboxed to its
    # 320 px input; the crop network cuts each box from the full-resolution frame, where a far specimen has
    # twice the pixels across (validation worlds 29-49, the shipped networks: mAP 0.945 on 320x240 renders,
    # 0.958 on 640x480).
    width_px: int = Field(640, ge=32, le=1280)
    height_px: int = Field(480, ge=32, le=960)
    hfov_deg: float = Field(90.0, gt=10.0, lt=170.0)
    range_m: tuple[float, float] = (3.0, 25.0)
    eye_height_m: tuple[float, float] = (1.0, 8.0)
    views_per_world: int = Field(60, ge=1)
    specimens_per_world: int = Field(16, ge=0)
    min_pixels: int = Field(40, ge=1)  # visible pixels of a labelled specimen: 10 at 320x240
    min_visibility: float = Field(0.3, ge=0.0, le=1.0)
    # Specimens farther than this are a few pixels: they go to ``ignore_xyxy`` (neither positive nor negative)
    max_label_range_m: float = Field(30.0, gt=0.0)
    jpeg_quality: int = Field(92, ge=50, le=100)

    def at_resolution(self, width_px: int, height_px: int) -> RenderConfig:
        """The same views from a camera of another resolution (same field of view), labelling the same
        specimens: ``min_pixels`` scales with the pixel count."""
        scale = width_px * height_px / (self.width_px * self.height_px)
        return RenderConfig.model_validate(  # validated (model_copy would not check the new size)
            {
                **self.model_dump(),
                "width_px": width_px,
                "height_px": height_px,
                "min_pixels": max(1, round(self.min_pixels * scale)),
            }
        )


@dataclass(slots=True)
class View:
    """One rendered view with its labels.

    Attributes:
        image_rgb: (H, W, 3) uint8.
        depth_m: (H, W) float32 optical z (inf for sky).
        boxes_xyxy: (N, 4) float pixel boxes (x0, y0, x1, y1), exclusive right/bottom edge.
        species: N species ids.
        range_m: N distances from the camera to each specimen's centre.
        visibility: N visible fractions (visible pixels / estimated unoccluded pixels).
        ignore_xyxy: (M, 4) boxes of specimens too far or too hidden to label (don't-care regions).
        T_world_cam: 4x4 camera (optical) pose in the world (ENU).
    """

    image_rgb: np.ndarray
    depth_m: np.ndarray
    boxes_xyxy: np.ndarray
    species: list[str]
    range_m: list[float]
    visibility: list[float]
    ignore_xyxy: np.ndarray
    T_world_cam: np.ndarray


def world_config_for_split(split: str, specimens: int = 16) -> WorldConfig:
    """A compact world dense with specimens; train/val worlds leave ``NOVEL_SPECIES`` out."""
    species = all_species_ids() if split == "test" else training_species_ids()
    return WorldConfig(
        terrain=TerrainConfig(size_m=80.0, texture_px=1024),
        survey_area=SurveyAreaConfig(xmin_m=-30.0, xmax_m=30.0, ymin_m=-30.0, ymax_m=30.0),
        rocks=ScatterConfig(count=15, size_m=(0.4, 1.4)),
        bushes=ScatterConfig(count=20, size_m=(0.5, 1.3)),
        specimens=SpecimensConfig(count=specimens, species=species),
    )


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """T_world_cam of an optical camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


class ViewRenderer:
    """Renders labelled views of one world with pybullet's TinyRenderer, with varied light.

    Args:
        world: the built world.
        config: view sampling settings.
    """

    def __init__(self, world: World, config: RenderConfig) -> None:
        self.world = world
        self.config = config
        cam = StereoCameraConfig(
            width_px=config.width_px, height_px=config.height_px, hfov_deg=config.hfov_deg
        )
        self.camera: PinholeCamera = rig_from_config(cam).cam0
        self._near, self._far = cam.near_m, cam.far_m

    def render(self, T_world_cam: np.ndarray, rng: np.random.Generator | None = None) -> View:
        """Renders the view from an optical camera pose; ``rng`` varies the light (None: default light)."""
        c = self.config
        light = {}
        if rng is not None:
            elevation, azimuth = rng.uniform(0.25, 1.45), rng.uniform(0.0, 2.0 * math.pi)
            light = {
                "lightDirection": [
                    math.cos(elevation) * math.cos(azimuth),
                    math.cos(elevation) * math.sin(azimuth),
                    math.sin(elevation),
                ],
                "lightColor": rng.uniform(0.75, 1.0, 3).tolist(),
                "lightAmbientCoeff": float(rng.uniform(0.35, 0.75)),
                "lightDiffuseCoeff": float(rng.uniform(0.3, 0.7)),
                "lightSpecularCoeff": float(rng.uniform(0.0, 0.2)),
            }
        rgb, z, seg = render_view(self.world, T_world_cam, self.camera, self._near, self._far, **light)
        boxes, species, ranges, vis, ignore = [], [], [], [], []
        eye = T_world_cam[:3, 3]
        T_cam_world = np.linalg.inv(T_world_cam)
        for body_id, species_id, x0, y0, x1, y1, count in boxes_from_segmentation(
            seg, self.world, c.min_pixels
        ):
            obj = self.world.object_by_id(body_id)
            centre = obj.position_world_m + np.array([0.0, 0.0, obj.height_m / 2.0])
            expected = self._expected_pixels(T_cam_world, obj)
            visibility = min(1.0, count / max(expected, 1.0))
            range_m = float(np.linalg.norm(centre - eye))
            if visibility < c.min_visibility or range_m > c.max_label_range_m:
                ignore.append([x0, y0, x1 + 1, y1 + 1])
                continue
            boxes.append([x0, y0, x1 + 1, y1 + 1])
            species.append(species_id)
            ranges.append(range_m)
            vis.append(float(visibility))
        return View(
            rgb,
            z.astype(np.float32),
            np.asarray(boxes, float).reshape(-1, 4),
            species,
            ranges,
            vis,
            np.asarray(ignore, float).reshape(-1, 4),
            T_world_cam,
        )

    def _expected_pixels(self, T_cam_world: np.ndarray, obj) -> float:
        """Rough unoccluded silhouette area (px): the projected footprint-cylinder box times a fill factor."""
        r, h = obj.radius_m / math.sqrt(2.0), obj.height_m
        corners = np.array([[sx * r, sy * r, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, h)])
        pts = (T_cam_world[:3, :3] @ (corners + obj.position_world_m).T).T + T_cam_world[:3, 3]
        if np.any(pts[:, 2] < 0.05):
            return 1.0
        u = self.camera.fx_px * pts[:, 0] / pts[:, 2] + self.camera.cx_px
        v = self.camera.fy_px * pts[:, 1] / pts[:, 2] + self.camera.cy_px
        u = np.clip(u, 0, self.config.width_px)
        v = np.clip(v, 0, self.config.height_px)
        info = self.world.species.get(obj.species_id)
        fill = 0.75 if info is not None and info.kind == "photo" else 0.45
        return float((u.max() - u.min()) * (v.max() - v.min()) * fill)

    def sample_pose(
        self, rng: np.random.Generator, target_obj=None, range_m: float | None = None
    ) -> np.ndarray:
        """A random camera pose looking roughly at a specimen (target off-centre, some roll)."""
        c = self.config
        specimens = [o for o in self.world.objects if o.kind == "specimen"]
        obj = target_obj if target_obj is not None else specimens[rng.integers(len(specimens))]
        target = obj.position_world_m + np.array([0.0, 0.0, obj.height_m / 2.0])
        # Range drawn uniformly in sqrt space: a little more weight on far, small targets.
        d = range_m if range_m is not None else float(rng.uniform(*np.sqrt(c.range_m)) ** 2)
        for _ in range(20):
            az = rng.uniform(0.0, 2.0 * math.pi)
            dz = float(rng.uniform(*c.eye_height_m)) - obj.height_m / 2.0
            horiz = math.sqrt(max(d * d - dz * dz, 0.25))
            eye = target + np.array([horiz * math.cos(az), horiz * math.sin(az), dz])
            ground = float(self.world.terrain_height_m(eye[0], eye[1]))
            if eye[2] < ground + 0.8:
                eye[2] = ground + 0.8
            hit = p.rayTest(eye.tolist(), target.tolist(), physicsClientId=self.world.client_id)[0]
            if hit[0] in (-1, obj.object_id) or hit[2] > 0.7:
                break
        # Aim off the target so it appears anywhere in the frame.
        half_h = math.atan(c.width_px / 2 / self.camera.fx_px) * 0.75
        half_v = math.atan(c.height_px / 2 / self.camera.fy_px) * 0.75
        T = look_at(eye, target, float(rng.normal(0.0, math.radians(5.0))))
        aim = T[:3, :3] @ np.array(
            [math.tan(rng.uniform(-half_h, half_h)), math.tan(rng.uniform(-half_v, half_v)), 1.0]
        )
        return look_at(eye, eye + aim, float(rng.normal(0.0, math.radians(5.0))))


def yolo_lines(boxes_xyxy: np.ndarray, class_ids: list[int], width_px: int, height_px: int) -> list[str]:
    """YOLO label lines ``class cx cy w h`` (normalised) for pixel boxes."""
    lines = []
    for (x0, y0, x1, y1), k in zip(boxes_xyxy, class_ids, strict=True):
        cx, cy = (x0 + x1) / 2 / width_px, (y0 + y1) / 2 / height_px
        lines.append(f"{k} {cx:.6f} {cy:.6f} {(x1 - x0) / width_px:.6f} {(y1 - y0) / height_px:.6f}")
    return lines


def read_yolo_labels(
    path: Path, width_px: int, height_px: int, num_classes: int
) -> tuple[np.ndarray, np.ndarray]:
    """Reads a YOLO label file -> (boxes_xyxy (N, 4) pixels, class ids (N,)); errors name the line."""
    boxes, classes = [], []
    text = path.read_text() if path.is_file() else ""
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            k, cx, cy, w, h = int(fields[0]), *(float(f) for f in fields[1:5])
        except (ValueError, IndexError) as error:
            raise ValueError(f"{path}:{n}: expected 'class cx cy w h', got {line!r}") from error
        if (
            len(fields) != 5
            or not 0 <= k < num_classes
            or min(cx, cy, w, h) < 0
            or max(cx, cy, w, h) > 1.0001
        ):
            raise ValueError(f"{path}:{n}: bad YOLO label {line!r}")
        boxes.append(
            [
                (cx - w / 2) * width_px,
                (cy - h / 2) * height_px,
                (cx + w / 2) * width_px,
                (cy + h / 2) * height_px,
            ]
        )
        classes.append(k)
    return np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(classes, np.int64)


class EncodedView(NamedTuple):
    """One view as its files hold it.

    Attributes:
        name: the file stem (``w00012_0003``).
        jpeg: the image file's bytes.
        label_text: the YOLO label file's text (one line per box).
        meta_line: the view's line of ``meta/<split>.jsonl`` (with its newline).
    """

    name: str
    jpeg: bytes
    label_text: str
    meta_line: str


def render_world_views(seed: int, config: RenderConfig) -> list[EncodedView]:
    """The ``config.views_per_world`` views of world ``seed``, encoded: a pure function of (seed, config).

    Raises:
        OSError: a view cannot be encoded as JPEG.
    """
    index = {s: i for i, s in enumerate(all_species_ids())}
    views = []
    with World.build(world_config_for_split(split_for_seed(seed), config.specimens_per_world), seed) as world:
        renderer = ViewRenderer(world, config)
        rng = np.random.default_rng([seed, 6])
        for k in range(config.views_per_world):
            view = renderer.render(renderer.sample_pose(rng), rng)
            name = f"w{seed:05d}_{k:04d}"
            ok, jpg = cv2.imencode(
                ".jpg", view.image_rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality]
            )
            if not ok:
                raise OSError(f"cannot encode {name}")
            lines = yolo_lines(
                view.boxes_xyxy, [index[s] for s in view.species], config.width_px, config.height_px
            )
            meta = {
                "name": name,
                "seed": seed,
                "species": view.species,
                "range_m": view.range_m,
                "visibility": view.visibility,
                "ignore_xyxy": view.ignore_xyxy.tolist(),
            }
            views.append(
                EncodedView(
                    name, jpg.tobytes(), "".join(line + "\n" for line in lines), json.dumps(meta) + "\n"
                )
            )
    return views


def build_dataset(
    root: Path,
    seeds: list[int],
    config: RenderConfig | None = None,
    progress: bool = True,
    runner: TaskRunner | None = None,
) -> dict[str, int]:
    """Renders views of each seeded world into ``root`` in the YOLO layout.

    Whichever ``runner`` renders the worlds, this process writes them in the order of ``seeds``, so the
    files (the ``meta`` lines' order included) are the serial run's, byte for byte.

    Args:
        root: output folder (created; existing images of the same names are overwritten, ``meta`` lines
            are appended).
        seeds: world seeds; each goes to the split :func:`split_for_seed` gives it.
        config: view settings.
        progress: show a tqdm bar.
        runner: where the worlds render (:class:`~mapping.tasks.TaskRunner`: worker processes, Ray tasks);
            None: one after another in this process.

    Returns:
        Number of images written per split.

    Raises:
        ConfigError, SimulationError, TaskError: as :meth:`mapping.tasks.TaskRunner.map`.
    """
    config = config or RenderConfig()
    runner = runner or TaskRunner()
    root = Path(root)
    names = all_species_ids()
    counts = dict.fromkeys(SPLITS, 0)
    worlds = runner.map(functools.partial(render_world_views, config=config), seeds)  # checks before writing
    for split in SPLITS:
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
    (root / "meta").mkdir(exist_ok=True)
    bar = tqdm(total=len(seeds) * config.views_per_world, disable=not progress, desc="render", unit="view")
    with contextlib.closing(worlds), bar:
        for seed, views in zip(seeds, worlds, strict=True):
            split = split_for_seed(seed)
            with (root / "meta" / f"{split}.jsonl").open("a") as meta:
                for view in views:
                    (root / "images" / split / f"{view.name}.jpg").write_bytes(view.jpeg)
                    (root / "labels" / split / f"{view.name}.txt").write_text(view.label_text)
                    meta.write(view.meta_line)
                    counts[split] += 1
                    bar.update()
    data = {
        "path": str(root.resolve()),
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "nc": len(names),
        "names": dict(enumerate(names)),
        "sylvan_novel_species": list(NOVEL_SPECIES),
        "sylvan_image_size": [config.width_px, config.height_px],
    }
    (root / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    logger.info("dataset %s: %s", root, counts)
    return counts


def load_data_yaml(root: Path) -> dict:
    """Reads and checks ``root/data.yaml``; raises ValueError naming what is missing."""
    path = Path(root) / "data.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a YOLO dataset folder")
    data, _ = read_yaml(path)
    if not isinstance(data, dict) or "names" not in data:
        raise ValueError(f"{path}: no 'names' key")
    names = data["names"]
    data["names"] = [names[i] for i in sorted(names)] if isinstance(names, dict) else list(names)
    return data

"""``sylvan bench detection --seeds A-B``: the shipped detector and catalogue check on never-trained worlds.

Renders ``views`` labelled views of each test world (all species, the held-out ``NOVEL_SPECIES`` included),
runs the shipped detector with its crop network (``detection.runtime.crops``) and the shipped catalogue, and
prints, on its LAST line::

    map50=<mAP@0.5, catalogue species> novelty_auroc=<AUROC, chosen method> latency_ms=<median, 1 thread>

Earlier lines give recall at 5-20 m, the AUROC of every open-set score, the georeferencing error at 10 m
(sim stereo pair, SGBM depth), the parameter count and where AP goes (recall per box size, species swaps:
:mod:`detection.training.evaluation`, which also gives the mAP rule). Seeds the shipped detector was trained
or calibrated on are refused.

The shipped catalogue (``detection/weights/catalogue.sqlite``) is rebuilt by :func:`build_reference_catalogue`
(``python -m detection.training.bench --build-catalogue``): reference crops rendered in training worlds,
embeddings by the shipped detector's crop network, thresholds calibrated on validation worlds.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from detection.runtime.catalogue import Catalogue
from detection.runtime.checkpoints import (
    default_catalogue_path,
    default_crop_weights_path,
    default_weights_path,
    load_checkpoint,
)
from detection.runtime.crops import load_crop_checkpoint
from detection.runtime.detector import SpeciesDetector
from detection.runtime.network import count_parameters
from detection.runtime.novelty import METHODS, NoveltyChecker, calibrate_threshold, embed_reference
from detection.runtime.spotter import Spotter
from detection.training.dataset import (
    NOVEL_SPECIES,
    RenderConfig,
    ViewRenderer,
    split_for_seed,
    world_config_for_split,
)
from detection.training.evaluation import format_breakdown, match_known, score_views
from mapping.cli_args import parse_seed_range, parse_wxh
from mapping.frames import LocalTangentPlane, rotation_from_rpy
from mapping.messages import NavState
from sim import assets
from sim.camera import StereoCamera, StereoCameraConfig
from sim.world import World

logger = logging.getLogger(__name__)

REFERENCE_SEEDS = (0, 1, 2, 3, 5, 6)  # training worlds: the reference crops come from them
CALIBRATION_SEEDS = (4, 9, 14, 19, 24)  # validation worlds (never trained on, only known species)


def render_views(seeds: list[int], views: int, split: str = "test", camera_px: tuple[int, int] | None = None):
    """Yields (seed, View) for ``views`` sampled views of each world (the dataset's sampler and light), from
    the dataset's camera or one of ``camera_px`` (width, height)."""
    config = RenderConfig(views_per_world=views)
    if camera_px is not None:
        config = config.at_resolution(*camera_px)
    for seed in seeds:
        with World.build(world_config_for_split(split, config.specimens_per_world), seed) as world:
            renderer = ViewRenderer(world, config)
            rng = np.random.default_rng([seed, 7])
            for _ in range(views):
                yield seed, renderer.render(renderer.sample_pose(rng), rng)


def build_reference_catalogue(
    path: Path, detector: SpeciesDetector, per_species: int = 8, calibration_views: int = 30
) -> Path:
    """Writes the catalogue of the training species: reference crops, embeddings and calibrated thresholds."""
    path = Path(path)
    if path.exists():
        path.unlink()
    names = {s.species_id: s for s in assets.available_species()}
    wanted = [s for s in names if s not in NOVEL_SPECIES]
    crops: dict[str, list[bytes]] = {s: [] for s in wanted}
    config = RenderConfig()
    for seed in REFERENCE_SEEDS:
        with World.build(world_config_for_split("train", config.specimens_per_world), seed) as world:
            renderer = ViewRenderer(world, config)
            rng = np.random.default_rng([seed, 8])
            for obj in (o for o in world.objects if o.kind == "specimen"):
                if len(crops[obj.species_id]) >= per_species:
                    continue
                view = renderer.render(renderer.sample_pose(rng, obj, float(rng.uniform(5.0, 12.0))), rng)
                for box, species, vis in zip(view.boxes_xyxy, view.species, view.visibility, strict=True):
                    if species == obj.species_id and vis > 0.6:
                        x0, y0, x1, y1 = box
                        m = max(x1 - x0, y1 - y0)
                        crop = view.image_rgb[
                            int(max(0, y0 - m)) : int(y1 + m), int(max(0, x0 - m)) : int(x1 + m)
                        ]
                        crops[species].append(cv2.imencode(".jpg", crop[:, :, ::-1].copy())[1].tobytes())
                        break
    with Catalogue.open(path) as catalogue:
        for species_id, images in crops.items():
            info = names[species_id]
            catalogue.add_species(species_id, info.scientific_name, info.common_name, "species")
            for k, data in enumerate(images):
                image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
                try:
                    embedding = embed_reference(detector, image)
                except ValueError:
                    logger.warning("no detection in reference crop %d of %s", k, species_id)
                    embedding = None
                catalogue.add_image(species_id, data, embedding, detector.version, f"render:{species_id}:{k}")
        checker = NoveltyChecker.from_catalogue(catalogue, detector.version)
        known = {m: [] for m in METHODS}
        for _, view in render_views(list(CALIBRATION_SEEDS), calibration_views, split="val"):
            dets = detector.detect_one(view.image_rgb)
            match = match_known(view, dets)
            for result, j in zip(checker.match(dets), match, strict=True):
                if j >= 0:
                    for m in METHODS:
                        known[m].append(result.scores[m])
        for m in METHODS:
            catalogue.set_threshold(detector.version, m, calibrate_threshold(np.array(known[m])))
    return path


def measure_latency_ms(detector: SpeciesDetector, image_rgb: np.ndarray, repeats: int = 30) -> float:
    """Median wall time (ms) of one detect_one call (letterbox + network + NMS) on one CPU thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(3):
            detector.detect_one(image_rgb)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            detector.detect_one(image_rgb)
            times.append(time.perf_counter() - t)
    finally:
        torch.set_num_threads(threads)
    return float(np.median(times) * 1e3)


def georeference_fixes(
    detector: SpeciesDetector,
    seeds: list[int],
    range_m: float = 10.0,
    cam_config: StereoCameraConfig | None = None,
    per_world: int = 6,
) -> list[tuple[float, float]]:
    """(horizontal error, stated 1-sigma) (m) of Spotter.georeference with SGBM depth, per specimen seen.

    The camera (default: the sim's 640x480 stereo pair), level, ``range_m`` from each of the first
    ``per_world`` specimens of each world; the fix is of the smallest kept box holding the specimen's
    projected centre (a specimen not detected, or without depth, gives no fix).
    """
    fixes = []
    cam_config = cam_config or StereoCameraConfig()
    for seed in seeds:
        with World.build(world_config_for_split("test"), seed) as world:
            camera = StereoCamera(cam_config, world)
            cam0 = camera.rig.cam0
            spotter = Spotter(
                detector, NoveltyChecker([], np.zeros((0, 1))), camera.rig, LocalTangentPlane(46.5, 7.9, 1200)
            )
            rng = np.random.default_rng([seed, 9])
            for obj in [o for o in world.objects if o.kind == "specimen"][:per_world]:
                centre = obj.position_world_m + [0, 0, obj.height_m / 2]
                az = rng.uniform(0, 2 * math.pi)
                eye = centre + np.array([range_m * math.cos(az), range_m * math.sin(az), 0.0])
                eye[2] = max(eye[2], float(world.terrain_height_m(eye[0], eye[1])) + 1.0)
                yaw = math.atan2(centre[1] - eye[1], centre[0] - eye[0])
                # Body pitched up by the camera's tilt, so the camera looks level; the camera at ``eye``.
                R = rotation_from_rpy(0.0, -math.radians(cam_config.pitch_down_deg), yaw)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, eye - R @ cam0.T_body_cam[:3, 3]
                pair = camera.render(T)
                dets = detector.detect_one(pair.image_left)
                boxes = dets.boxes_xyxy[dets.scores >= spotter.config.min_score]  # those the Spotter keeps
                u, v = cam0.project((np.linalg.inv(T @ cam0.T_body_cam) @ np.append(centre, 1.0))[:3])[0]
                holding = [b for b in boxes if b[0] <= u <= b[2] and b[1] <= v <= b[3]]
                if not holding:
                    continue
                box = min(holding, key=lambda b: (b[2] - b[0]) * (b[3] - b[1]))
                fix = spotter.georeference(pair, NavState(0, T, np.zeros(3)), box)
                if fix.position_world_m is not None:
                    error = float(np.linalg.norm((fix.position_world_m - centre)[:2]))
                    fixes.append((error, fix.sigma_m))
            camera.close()
    return fixes


def refuse_trained_seeds(seeds: list[int], weights: Path, crop_weights: Path | None = None) -> None:
    """Raises ValueError if a seed trained either network or built or calibrated the catalogue."""
    _, ckpt = load_checkpoint(weights)
    _, crop_ckpt = load_crop_checkpoint(crop_weights or default_crop_weights_path())
    trained = set(ckpt.get("train_seeds", [])) | set(REFERENCE_SEEDS) | set(CALIBRATION_SEEDS)
    trained |= set(crop_ckpt.get("train_seeds", []))
    if not ckpt.get("train_seeds") or not crop_ckpt.get("train_seeds"):
        trained |= {s for s in seeds if split_for_seed(s) == "train"}
    refused = sorted(set(seeds) & trained)
    if refused:
        raise ValueError(
            f"seeds {refused[:10]} were used to train or calibrate the shipped detector; "
            "bench on others (e.g. 10000-10004)"
        )


def run(
    seeds: list[int],
    views: int = 40,
    weights: Path | None = None,
    catalogue_path: Path | None = None,
    method: str | None = None,
    georeference: bool = True,
    crop_weights: Path | None = None,
    camera_px: tuple[int, int] | None = None,
) -> dict:
    """Runs the detection bench; returns the figures (see the module docstring). ``camera_px``: render the
    views at this (width, height) instead of the dataset's 640x480 (320x240: the flight's camera)."""
    weights = Path(weights or default_weights_path())
    refuse_trained_seeds(seeds, weights, crop_weights)
    detector = SpeciesDetector.load(weights, crop_weights)
    with Catalogue.open(catalogue_path or default_catalogue_path(), create=False) as catalogue:
        checker = NoveltyChecker.from_catalogue(catalogue, detector.version, method or "distance")
    if not checker.species_ids:
        raise ValueError(f"the catalogue has no embeddings for detector {detector.version}: rebuild it")
    figures = score_views(detector, checker, render_views(seeds, views, camera_px=camera_px))
    frame = figures.pop("first_frame")
    figures["novelty_method"] = checker.method
    figures["params"] = count_parameters(detector.model) + (
        count_parameters(detector.embedder.model) if detector.embedder else 0
    )
    figures["model_version"] = detector.version
    figures["novelty_auroc"] = figures["auroc"][checker.method]
    # The target is per 320x320 frame: the first view squeezed to that size.
    square = cv2.resize(frame, (320, 320)) if frame is not None else np.zeros((320, 320, 3), np.uint8)
    figures["latency_ms"] = measure_latency_ms(detector, square)
    if georeference:
        errors = [error for error, _ in georeference_fixes(detector, seeds[:2])]
        figures["georef_error_10m_median_m"] = float(np.median(errors)) if errors else float("nan")
        figures["georef_error_10m_p90_m"] = float(np.quantile(errors, 0.9)) if errors else float("nan")
        figures["georef_samples"] = len(errors)
    return figures


def format_figures(f: dict) -> list[str]:
    lines = [f"model {f['model_version']}  params={f['params']}"]
    lines.append("ap50 " + " ".join(f"{s}={a:.3f}" for s, a in sorted(f["ap50_per_species"].items())))
    lines.append(f"recall_5_20m={f['recall_5_20m']:.3f}")
    lines += format_breakdown(f)
    lines.append(
        "auroc "
        + " ".join(f"{m}={a:.3f}" for m, a in f["auroc"].items())
        + f" (known={f['num_known_detections']} novel={f['num_novel_detections']})"
    )
    if "georef_samples" in f:
        lines.append(
            f"georef_10m median={f['georef_error_10m_median_m']:.2f} m"
            f" p90={f['georef_error_10m_p90_m']:.2f} m"
            f" n={f['georef_samples']}"
        )
    lines.append(
        f"map50={f['map50']:.3f} novelty_auroc={f['novelty_auroc']:.3f} latency_ms={f['latency_ms']:.1f}"
    )
    return lines


def add_bench_subcommand(bench_subparsers) -> None:
    """Registers ``detection`` under an existing ``sylvan bench`` subparsers object."""
    parser = bench_subparsers.add_parser(
        "detection", help="detector + catalogue check on never-trained worlds"
    )
    parser.add_argument(
        "--seeds", type=parse_seed_range, default="10000-10004", help="world seeds, 'A-B' or 'A,B,C'"
    )
    parser.add_argument("--views", type=int, default=40, help="views per world")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--crop-weights", type=Path, default=None, help="crop network (default: shipped)")
    parser.add_argument("--catalogue", type=Path, default=None)
    parser.add_argument("--method", choices=METHODS, default=None)
    parser.add_argument("--no-georeference", action="store_true")
    parser.add_argument("--camera-px", type=parse_wxh, default=None, help="render at WxH (default 640x480)")
    parser.set_defaults(func=_main)


def add_subcommand(subparsers) -> None:
    """Registers ``sylvan bench detection`` (if ``bench`` exists already, use add_bench_subcommand)."""
    bench = subparsers.add_parser("bench", help="benchmarks")
    add_bench_subcommand(bench.add_subparsers(dest="bench", required=True))


def _main(args: argparse.Namespace) -> int:
    figures = run(
        args.seeds,
        args.views,
        args.weights,
        args.catalogue,
        args.method,
        not args.no_georeference,
        args.crop_weights,
        args.camera_px,
    )
    for line in format_figures(figures):
        print(line)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    if "--build-catalogue" in sys.argv:
        print(build_reference_catalogue(default_catalogue_path(), SpeciesDetector.load()))
    else:
        p = argparse.ArgumentParser(prog="python -m detection.training.bench")
        add_subcommand(p.add_subparsers(dest="command", required=True))
        a = p.parse_args(["bench", "detection", *sys.argv[1:]])
        sys.exit(a.func(a))

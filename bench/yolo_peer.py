"""An off-the-shelf peer: YOLOv8n from scratch (Ultralytics) beside Sylvan's detector on the same worlds.

Usage (in the dev-only ``.venv-yolo``; ``make bench-yolo`` builds it and runs this)::

    .venv-yolo/bin/python bench/yolo_peer.py --work out/yolo-work --epochs 50 --cpu-minutes 150
    .venv-yolo/bin/python bench/yolo_peer.py --work out/yolo-work --score-only RUN/weights/last.pt

Steps, each skipped when its output is already in ``--work``:

1. Renders Sylvan's own training data, the worlds and views of ``python -m detection.training.reproduce``
   (training worlds 0-49 without the validation seeds, ``--train-views`` each; validation worlds,
   ``--val-views`` each), with :func:`detection.training.dataset.build_dataset`.
2. Writes it as an Ultralytics dataset: the images symlinked, the labels remapped to the shipped detector's
   training classes (:func:`yolo_label_rows`), a ``data.yaml``. Ultralytics has no don't-care boxes: the
   far or mostly hidden specimens Sylvan ignores in training are plain background here.
3. Trains ``yolov8n.yaml`` from scratch (``pretrained=False``, nothing downloaded; Ultralytics' defaults
   otherwise: its optimizer choice, mosaic, 1 torch thread on 2 cores) on the CPU for ``--epochs`` or until
   ``--cpu-minutes`` of CPU time (this process and its children) or ``--wall-minutes`` are spent, whichever
   comes first. When the budget cannot hold ``--epochs``, the learning-rate schedule is fitted to the epochs
   it can hold after each epoch (as Ultralytics' own ``time=`` does with wall time, which ``--wall-minutes``
   is), and mosaic closes for the last fifth of them (the default's 10 of 50). A run found there resumes
   from ``last.pt``. Each epoch's Ultralytics validation mAP@0.5 goes to ``curve.json``.
4. Scores both detectors in one run on the views ``sylvan bench detection`` renders by default (test worlds
   10000-10004, 40 views each), by Sylvan's rule (:class:`detection.training.evaluation.SpeciesAP`: IoU 0.5,
   novel species and don't-care boxes ignored): the shipped detector through its catalogue check, as the
   detection bench does, YOLO by its own class head. Latency: the median ms per 320x320 frame (the first
   ``--latency-frames`` views squeezed to that size, as the bench does) on one CPU thread, both detectors
   timed in turn on the same frames.

The last lines printed, one per detector::

    <name> map50=<mAP@0.5> latency_ms=<median, 1 thread> params=<n>

Ultralytics is AGPL-3.0: only this script imports it, never Sylvan's code, and it is no runtime dependency.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from detection.training.dataset import RenderConfig, build_dataset, split_for_seed
from detection.training.training_set import TrainingSet

logger = logging.getLogger(__name__)

TRAIN_WORLDS = range(50)  # the worlds of detection.training.reproduce
TEST_SEEDS = list(range(10_000, 10_005))  # sylvan bench detection's default
LATENCY_PX = 320  # the detection bench times a 320x320 frame


def yolo_label_rows(
    boxes_xyxy: np.ndarray, class_ids: np.ndarray, width_px: int, height_px: int
) -> np.ndarray:
    """Ultralytics label rows ``class cx cy w h`` (normalised to [0, 1]) from pixel boxes.

    Args:
        boxes_xyxy: (N, 4) pixel boxes (x0, y0, x1, y1), exclusive right/bottom edge, as Sylvan labels them.
        class_ids: (N,) class index of each box.
        width_px: image width.
        height_px: image height.

    Returns:
        (N, 5) float64 rows; boxes are clipped to the image first.
    """
    boxes = np.asarray(boxes_xyxy, float).reshape(-1, 4)
    boxes = np.clip(boxes, 0.0, [width_px, height_px, width_px, height_px])
    rows = np.empty((len(boxes), 5))
    rows[:, 0] = np.asarray(class_ids).reshape(-1)
    rows[:, 1] = (boxes[:, 0] + boxes[:, 2]) / 2 / width_px
    rows[:, 2] = (boxes[:, 1] + boxes[:, 3]) / 2 / height_px
    rows[:, 3] = (boxes[:, 2] - boxes[:, 0]) / width_px
    rows[:, 4] = (boxes[:, 3] - boxes[:, 1]) / height_px
    return rows


def xyxy_from_yolo_rows(rows: np.ndarray, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`yolo_label_rows`: (boxes_xyxy (N, 4) pixels, class ids (N,))."""
    rows = np.asarray(rows, float).reshape(-1, 5)
    cx, cy = rows[:, 1] * width_px, rows[:, 2] * height_px
    w, h = rows[:, 3] * width_px, rows[:, 4] * height_px
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1), rows[:, 0].astype(np.int64)


def format_rows(rows: np.ndarray) -> str:
    """The text of one Ultralytics label file."""
    return "".join(f"{int(r[0])} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} {r[4]:.6f}\n" for r in rows)


def render_sylvan_data(root: Path, train_views: int, val_views: int) -> Path:
    """Renders the training and validation worlds of ``reproduce`` into ``root`` (Sylvan's layout)."""
    root = Path(root)
    done = root / "rendered.json"  # data.yaml is written after each split: not a sign that both are there
    if not done.is_file():
        val = [s for s in TRAIN_WORLDS if split_for_seed(s) == "val"]
        train = [s for s in TRAIN_WORLDS if split_for_seed(s) == "train"]
        counts = build_dataset(root, val, RenderConfig(views_per_world=val_views))
        counts["train"] = build_dataset(root, train, RenderConfig(views_per_world=train_views))["train"]
        done.write_text(json.dumps({"views": counts, "train_views": train_views, "val_views": val_views}))
    return root


def write_yolo_dataset(sylvan_root: Path, out_root: Path, class_names: tuple[str, ...]) -> Path:
    """Writes the train and val splits of a Sylvan dataset as an Ultralytics dataset; returns its data.yaml.

    Images are symlinked; each label file holds the boxes of the species in ``class_names``, renumbered
    in that order (boxes of other species, and Sylvan's don't-care boxes, are left out).
    """
    import yaml

    from detection.training.dataset import load_data_yaml

    out_root = Path(out_root)
    width, height = load_data_yaml(sylvan_root).get("sylvan_image_size", [640, 480])
    for split in ("train", "val"):
        images, labels = out_root / "images" / split, out_root / "labels" / split
        images.mkdir(parents=True, exist_ok=True)
        labels.mkdir(parents=True, exist_ok=True)
        data = TrainingSet(sylvan_root, split, class_names)
        for path, boxes, classes in zip(data.paths, data.boxes, data.classes, strict=True):
            link = images / path.name
            if not link.exists():
                link.symlink_to(path.resolve())
            rows = yolo_label_rows(boxes, classes, width, height)
            (labels / f"{path.stem}.txt").write_text(format_rows(rows))
        logger.info("yolo dataset %s: %d images", split, len(data))
    spec = {
        "path": str(out_root.resolve()),
        "train": "images/train",
        "val": "images/val",
        "names": dict(enumerate(class_names)),
    }
    (out_root / "data.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    return out_root / "data.yaml"


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and its children, live or ended."""
    import psutil

    me = psutil.Process()
    t = me.cpu_times()
    total = t.user + t.system + t.children_user + t.children_system
    for child in me.children(recursive=True):
        try:
            c = child.cpu_times()
            total += c.user + c.system
        except psutil.NoSuchProcess:
            pass
    return total


def offline_ultralytics(config_dir: Path) -> None:
    """Points Ultralytics' settings at ``config_dir`` and turns off everything that reaches the network."""
    config_dir.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("YOLO_CONFIG_DIR", str(config_dir))
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    from ultralytics import settings

    off = ("sync", "clearml", "comet", "dvc", "mlflow", "raytune", "tensorboard", "wandb", "vscode_msg")
    settings.update({**{k: False for k in off if k in settings}, "weights_dir": str(config_dir / "weights")})
    settings.update({"datasets_dir": str(config_dir / "datasets"), "runs_dir": str(config_dir / "runs")})


class Budget:
    """Ultralytics callbacks: the per-epoch validation curve, CPU time, and the stop at the CPU budget.

    The CPU seconds of earlier sessions of the same run are kept in ``curve.json`` beside the weights, so a
    resumed run counts them too.
    """

    def __init__(self, log_path: Path, cpu_minutes: float, max_epochs: int, threads: int | None) -> None:
        self.log_path = log_path
        self.budget_s = cpu_minutes * 60.0
        self.max_epochs = max_epochs
        self.threads = threads
        self.close_mosaic = 10  # Ultralytics' default
        self.stopping = False
        self.log = json.loads(log_path.read_text()) if log_path.is_file() else {"epochs": [], "cpu_s": 0.0}
        self.session_start = cpu_seconds()
        self.wall_start = time.time()
        self.carried_s = float(self.log["cpu_s"])

    def used_s(self) -> float:
        return self.carried_s + cpu_seconds() - self.session_start

    def on_train_start(self, trainer) -> None:
        import torch

        # Ultralytics trains on cpu_count - 1 threads (1 on 2 cores) and loads data in the same process.
        if self.threads:
            torch.set_num_threads(self.threads)
        logger.info("training on %d torch threads", torch.get_num_threads())

    def on_fit_epoch_end(self, trainer) -> None:
        used = self.used_s()
        metrics = getattr(trainer, "metrics", {}) or {}
        if self.stopping:  # the loop has ended: this is Ultralytics' final validation of best.pt
            self.log["best_val_map50"] = float(metrics.get("metrics/mAP50(B)", float("nan")))
            self.log_path.write_text(json.dumps(self.log, indent=1))
            return
        self.log["epochs"].append(
            {
                "epoch": int(trainer.epoch) + 1,
                "val_map50": float(metrics.get("metrics/mAP50(B)", float("nan"))),
                "val_map50_95": float(metrics.get("metrics/mAP50-95(B)", float("nan"))),
                "cpu_min": used / 60.0,
                "wall_min_session": (time.time() - self.wall_start) / 60.0,
            }
        )
        self.log["cpu_s"] = used
        self.log["scheduled_epochs"] = int(trainer.epochs)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log_path.write_text(json.dumps(self.log, indent=1))
        done = int(trainer.epoch) + 1
        per_epoch = used / max(len(self.log["epochs"]), 1)
        fits = int(self.budget_s // per_epoch) if per_epoch > 0 else trainer.epochs
        logger.info(
            "epoch %d/%d val mAP50 %.3f, %.1f CPU-min used of %.0f",
            done, trainer.epochs, self.log["epochs"][-1]["val_map50"], used / 60, self.budget_s / 60,
        )  # fmt: skip
        target = min(fits, self.max_epochs)  # time= (the wall-clock limit) may have set more than asked
        if done < trainer.epochs and target < trainer.epochs:
            # As Ultralytics' time= does: the schedule (lr decay, mosaic closing) ends at the last epoch
            # that fits, rather than being cut off high.
            trainer.epochs = trainer.args.epochs = max(target, done + 1)
            trainer._setup_scheduler()
            trainer.scheduler.last_epoch = trainer.epoch
        # Mosaic off for the last fifth of the run (the default's 10 of 50): once the run is shortened, 10
        # closed epochs of 8 would leave mosaic for none.
        trainer.args.close_mosaic = min(self.close_mosaic, max(1, round(trainer.epochs / 5)))
        if used + per_epoch > self.budget_s * 1.02:
            logger.info("CPU budget spent after epoch %d", done)
            trainer.stop = True
        self.stopping = bool(trainer.stop)


def train_yolo(
    data_yaml: Path,
    run_dir: Path,
    epochs: int,
    cpu_minutes: float,
    imgsz: int = 320,
    batch: int = 16,
    workers: int = 1,
    wall_minutes: float | None = None,
    threads: int | None = None,
    seed: int = 0,
) -> Path:
    """Trains YOLOv8n from its config (no pretrained weights) on the CPU; returns the best checkpoint path
    (``last.pt`` if none). A run in ``run_dir`` with a ``last.pt`` resumes.

    Args:
        epochs: the most epochs; fewer when ``cpu_minutes`` (or ``wall_minutes``) cannot hold them.
        cpu_minutes: CPU-time budget (all threads and workers), over every session of the run.
        wall_minutes: also stop by this wall-clock time of this session (Ultralytics' ``time=``).
        threads: torch threads of the training (default: Ultralytics' choice, cpu_count - 1).
    """
    from ultralytics import YOLO

    run_dir = Path(run_dir)
    last = run_dir / "weights" / "last.pt"
    budget = Budget(run_dir / "curve.json", cpu_minutes, epochs, threads)
    best = run_dir / "weights" / "best.pt"
    if "best_val_map50" in budget.log or budget.used_s() >= budget.budget_s:
        logger.info("run %s has ended (or spent its CPU budget): nothing to train", run_dir)
        return best if best.is_file() else last
    resume = last.is_file()
    model = YOLO(str(last) if resume else "yolov8n.yaml")
    model.add_callback("on_fit_epoch_end", budget.on_fit_epoch_end)
    model.add_callback("on_train_start", budget.on_train_start)
    args = dict(
        data=str(data_yaml),
        epochs=epochs,
        imgsz=imgsz,
        batch=batch,
        workers=workers,
        device="cpu",
        pretrained=False,
        amp=False,
        plots=False,
        seed=seed,
        deterministic=False,
        project=str(run_dir.parent),
        name=run_dir.name,
        exist_ok=True,
        verbose=False,
    )
    if wall_minutes:
        args["time"] = wall_minutes / 60.0
    if resume:
        model.train(resume=True)
    else:
        model.train(**args)
    return best if best.is_file() else last


class YoloSpecies:
    """An Ultralytics model behind Sylvan's view of a detector: boxes, species and scores of one RGB frame."""

    def __init__(self, weights: Path, imgsz: int = 320, conf: float = 0.001, iou: float = 0.7) -> None:
        from ultralytics import YOLO

        self.model = YOLO(str(weights))
        self.names = self.model.names
        self.imgsz, self.conf, self.iou = imgsz, conf, iou

    def detect(self, image_rgb: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray]:
        # Ultralytics takes numpy frames as BGR (OpenCV's order), as it read its training images.
        result = self.model.predict(
            np.ascontiguousarray(image_rgb[:, :, ::-1]),
            imgsz=self.imgsz, conf=self.conf, iou=self.iou, device="cpu", verbose=False, max_det=300,
        )[0]  # fmt: skip
        boxes = result.boxes
        species = [self.names[int(k)] for k in boxes.cls.numpy()]
        return boxes.xyxy.numpy().astype(float), species, boxes.conf.numpy().astype(float)

    def params(self) -> int:
        return sum(p.numel() for p in self.model.model.parameters())


def median_latency_ms(detectors: dict, frames: list[np.ndarray], repeats: int = 5) -> dict[str, float]:
    """Median ms per call of each ``name -> callable(frame)`` on one torch thread, timed in turn per frame."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    times = {name: [] for name in detectors}
    try:
        with torch.inference_mode():
            for fn in detectors.values():
                for _ in range(3):
                    fn(frames[0])
            for frame in frames:
                for name, fn in detectors.items():
                    for _ in range(repeats):
                        t = time.perf_counter()
                        fn(frame)
                        times[name].append(time.perf_counter() - t)
    finally:
        torch.set_num_threads(threads)
    return {name: float(np.median(t) * 1e3) for name, t in times.items()}


def score_side_by_side(
    yolo_weights: Path, seeds: list[int], views: int, imgsz: int = 320, latency_frames: int = 10
) -> dict[str, dict]:
    """mAP@0.5 (Sylvan's rule), median latency and parameters of the shipped detector and YOLO, one run."""
    import cv2

    from detection.runtime.catalogue import Catalogue
    from detection.runtime.checkpoints import default_catalogue_path
    from detection.runtime.detector import SpeciesDetector
    from detection.runtime.network import count_parameters
    from detection.runtime.novelty import NoveltyChecker
    from detection.training.bench import render_views
    from detection.training.evaluation import SpeciesAP, score_views

    sylvan = SpeciesDetector.load()
    with Catalogue.open(default_catalogue_path(), create=False) as catalogue:
        checker = NoveltyChecker.from_catalogue(catalogue, sylvan.version, "distance")
    yolo = YoloSpecies(yolo_weights, imgsz)
    logger.info("rendering %d views of test worlds %s", views * len(seeds), seeds)
    test_views = list(render_views(seeds, views))
    for _, view in test_views:
        view.depth_m = None  # not scored; 1.2 MB a view
    figures = {"sylvan": score_views(sylvan, checker, test_views)}
    figures["sylvan"].pop("first_frame")
    figures["sylvan"]["params"] = count_parameters(sylvan.model) + (
        count_parameters(sylvan.embedder.model) if sylvan.embedder else 0
    )
    ap = SpeciesAP(sorted(checker.species_ids))
    for _, view in test_views:
        ap.add(view, *yolo.detect(view.image_rgb))
    figures["yolov8n"] = {"map50": ap.mean(), "ap50_per_species": ap.aps(), "params": yolo.params()}
    frames = [cv2.resize(v.image_rgb, (LATENCY_PX, LATENCY_PX)) for _, v in test_views[:latency_frames]]
    latency = median_latency_ms({"sylvan": sylvan.detect_one, "yolov8n": yolo.detect}, frames)
    for name, ms in latency.items():
        figures[name]["latency_ms"] = ms
    return figures


def run(
    work: Path,
    epochs: int = 50,
    cpu_minutes: float = 150.0,
    train_views: int = 100,
    val_views: int = 40,
    imgsz: int = 320,
    batch: int = 16,
    workers: int = 1,
    views: int = 40,
    score_only: Path | None = None,
    wall_minutes: float | None = None,
    threads: int | None = None,
) -> dict:
    """Renders, converts, trains and scores (see the module docstring); returns the figures per detector,
    with the training curve and CPU time under ``yolov8n``."""
    from detection.runtime.detector import SpeciesDetector

    work = Path(work)
    offline_ultralytics(work / "ultralytics-config")
    run_dir = work / "runs" / "yolov8n"
    if score_only is None:
        sylvan_data = render_sylvan_data(work / "sylvan-data", train_views, val_views)
        data_yaml = work / "yolo-data" / "data.yaml"
        if not data_yaml.is_file():
            data_yaml = write_yolo_dataset(
                sylvan_data, work / "yolo-data", SpeciesDetector.load().class_names
            )
        weights = train_yolo(
            data_yaml, run_dir, epochs, cpu_minutes, imgsz, batch, workers, wall_minutes, threads
        )
    else:
        weights = Path(score_only)
    figures = score_side_by_side(weights, TEST_SEEDS, views, imgsz)
    curve = run_dir / "curve.json"
    if curve.is_file():
        log = json.loads(curve.read_text())
        figures["yolov8n"]["curve"] = [(e["epoch"], e["val_map50"]) for e in log["epochs"]]
        figures["yolov8n"]["cpu_minutes"] = log["cpu_s"] / 60.0
    figures["yolov8n"]["weights"] = str(weights)
    return figures


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    parser = argparse.ArgumentParser(description="YOLOv8n from scratch beside Sylvan's detector")
    parser.add_argument(
        "--work", type=Path, default=Path("out/yolo-work"), help="data and runs (out/ is ignored by git)"
    )
    parser.add_argument("--epochs", type=int, default=50)
    parser.add_argument("--cpu-minutes", type=float, default=150.0, help="CPU-time budget of the training")
    parser.add_argument(
        "--wall-minutes", type=float, default=None, help="also stop the training by this wall-clock time"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: Ultralytics')")
    parser.add_argument("--train-views", type=int, default=100, help="views per training world")
    parser.add_argument("--val-views", type=int, default=40, help="views per validation world")
    parser.add_argument("--imgsz", type=int, default=320, help="YOLO input (Sylvan's detector: 320)")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--views", type=int, default=40, help="views per test world")
    parser.add_argument(
        "--score-only", type=Path, default=None, help="score these YOLO weights, train nothing"
    )
    args = parser.parse_args()
    figures = run(
        args.work, args.epochs, args.cpu_minutes, args.train_views, args.val_views, args.imgsz,
        args.batch, args.workers, args.views, args.score_only, args.wall_minutes, args.threads,
    )  # fmt: skip
    yolo = figures["yolov8n"]
    if "curve" in yolo:
        logger.info("YOLO val mAP50 per epoch: %s", " ".join(f"{e}:{m:.3f}" for e, m in yolo["curve"]))
        logger.info("YOLO training CPU time: %.1f min", yolo["cpu_minutes"])
    for name in ("sylvan", "yolov8n"):
        f = figures[name]
        print(f"{name} map50={f['map50']:.3f} latency_ms={f['latency_ms']:.1f} params={f['params']}")


if __name__ == "__main__":
    main()

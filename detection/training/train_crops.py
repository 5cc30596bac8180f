"""Training the crop network (:mod:`detection.runtime.crops`) on crops cut from a rendered YOLO dataset (CPU).

Mining (:func:`mine`): for every image of a split, at its own and at half resolution (as the flight's 320x240
camera sees it, :func:`detection.training.training_set.half_resolution`), the labelled boxes are positives of
their species; the shipped detector is run at a low objectness threshold (``miner_threshold``) and each of its
boxes with IoU of at least ``positive_iou`` to a labelled box is a positive too (the detector's own
localisation errors), each overlapping no labelled or don't-care box (IoU under ``background_iou``) is a
``background`` sample (trunks, canopy, rocks, terrain the detector fires on). Every sample is stored as a
``patch_px`` square of ``PATCH_CONTEXT`` times the box's long side, wider than the crop, so training can
jitter the box inside it.

Training (:func:`run`): class-balanced batches (``background_fraction`` of background), random box scale and
shift, flip, HSV jitter, blur, grey occlusion; cross-entropy of the cosine classifier (with a CosFace margin)
plus GIoU of the refined box; AdamW with a cosine schedule. Every draw of step k comes from
``default_rng([seed, k])``: the run is deterministic.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm

from detection.runtime.crops import (
    BACKGROUND,
    CropNet,
    CropNetConfig,
    box_from_window,
    box_to_window,
    crop_box,
    save_crop_checkpoint,
    window_of,
)
from detection.runtime.detector import SpeciesDetector
from detection.runtime.postprocess import box_iou
from detection.runtime.preprocess import PAD_VALUE, to_tensor
from detection.training.dataset import NOVEL_SPECIES, load_data_yaml
from detection.training.train_detector import giou
from detection.training.training_set import TrainingSet, half_resolution, hsv_jitter

logger = logging.getLogger(__name__)

PATCH_CONTEXT = 2.4  # stored patch side / box long side (the crop's context 1.5 plus room to jitter)


class CropTrainConfig(BaseModel):
    """Crop network training settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int = Field(2000, ge=1)
    batch_size: int = Field(128, ge=1)
    lr: float = Field(3e-3, gt=0.0)
    weight_decay: float = Field(5e-4, ge=0.0)
    warmup_steps: int = Field(50, ge=0)
    seed: int = 0
    background_fraction: float = Field(0.3, ge=0.0, lt=1.0)
    patch_px: int = Field(80, ge=16)
    miner_threshold: float = Field(0.1, gt=0.0, lt=1.0)
    positive_iou: float = Field(0.3, gt=0.0, le=1.0)  # detections this close to a labelled box: positives
    background_iou: float = Field(0.2, gt=0.0, le=1.0)  # detections under this to every box: background
    box_weight: float = Field(2.0, ge=0.0)
    margin: float = Field(0.0, ge=0.0, lt=1.0)  # cosine margin of the training loss
    max_background_per_image: int = Field(4, ge=0)
    scale_range: tuple[float, float] = (0.8, 1.25)
    shift: float = Field(0.12, ge=0.0)  # box-centre jitter, fraction of the box long side
    occlusion_probability: float = Field(0.2, ge=0.0, le=1.0)
    threads: int = Field(1, ge=1)
    net: CropNetConfig = CropNetConfig()


@dataclass(slots=True)
class CropSet:
    """Mined samples: ``patches`` (N, P, P, 3) uint8, ``labels`` (N,) (len(class_names) = background) and
    ``targets`` (N, 4) the labelled box (xyxy, patch pixels; NaN for background)."""

    patches: np.ndarray
    labels: np.ndarray
    targets: np.ndarray
    class_names: tuple[str, ...]

    def save(self, path: Path) -> None:
        np.savez(
            path,
            patches=self.patches,
            labels=self.labels,
            targets=self.targets,
            class_names=np.array(self.class_names),
        )

    @classmethod
    def load(cls, path: Path) -> CropSet:
        with np.load(path) as z:
            return cls(z["patches"], z["labels"], z["targets"], tuple(str(s) for s in z["class_names"]))


def mine(
    data_root: Path,
    split: str,
    detector: SpeciesDetector,
    config: CropTrainConfig,
    class_names: tuple[str, ...],
    progress: bool = True,
) -> CropSet:
    """Cuts the positive and background patches of one split (see the module docstring)."""
    data = TrainingSet(data_root, split, class_names)
    background = len(class_names)
    saved = detector.score_threshold
    detector.score_threshold = config.miner_threshold
    patches, labels, targets = [], [], []
    rng = np.random.default_rng([config.seed, 1])
    nan_box = np.full(4, np.nan, np.float32)

    def both_resolutions(i: int):
        full = np.ascontiguousarray(data.image(i)), data.boxes[i], data.ignores[i]
        return full, half_resolution(*full)

    frames = ((i, frame) for i in range(len(data)) for frame in both_resolutions(i))
    try:
        for i, (image, gt, ignore) in tqdm(
            frames, total=2 * len(data), disable=not progress, desc=f"mine {split}", unit="frame"
        ):
            classes = data.classes[i]
            boxes = detector.detect_one(image).boxes_xyxy
            chosen = [(b, int(k), b) for b, k in zip(gt, classes, strict=True)]
            if len(boxes):
                iou_gt = box_iou(boxes, gt) if len(gt) else np.zeros((len(boxes), 0))
                iou_all = box_iou(boxes, np.concatenate([gt, ignore])) if len(gt) + len(ignore) else iou_gt
                best = iou_gt.max(1) if len(gt) else np.zeros(len(boxes))
                for j in np.flatnonzero(best >= config.positive_iou):
                    k = int(np.argmax(iou_gt[j]))
                    chosen.append((boxes[j], int(classes[k]), gt[k]))
                near = iou_all.max(1) if iou_all.shape[1] else np.zeros(len(boxes))
                free = np.flatnonzero(near < config.background_iou)
                for j in rng.permutation(free)[: config.max_background_per_image]:
                    chosen.append((boxes[j], background, nan_box))
            for box, label, target in chosen:
                cx, cy, n = window_of(box, PATCH_CONTEXT)
                scale = config.patch_px / n
                origin = np.array([cx - n / 2, cy - n / 2] * 2)
                patches.append(crop_box(image, box, config.patch_px, PATCH_CONTEXT))
                labels.append(label)
                targets.append((np.asarray(target, np.float32) - origin) * scale)
    finally:
        detector.score_threshold = saved
    return CropSet(np.stack(patches), np.asarray(labels, np.int64), np.stack(targets), class_names)


def patch_box(patch_px: int) -> np.ndarray:
    """The mined box (xyxy, patch pixels) of a stored patch: centred, long side patch_px / PATCH_CONTEXT."""
    half = patch_px / PATCH_CONTEXT / 2
    return np.array([patch_px / 2 - half, patch_px / 2 - half, patch_px / 2 + half, patch_px / 2 + half])


def augment(
    patch: np.ndarray, target: np.ndarray, config: CropTrainConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One training crop (crop_px square) from a stored patch and its box target relative to the crop window
    (NaN for background): jittered box, flip, colour, blur, occlusion."""
    net = config.net
    p = patch.shape[0]
    box_px = p / PATCH_CONTEXT  # the box long side in patch pixels
    scale = math.exp(rng.uniform(*np.log(config.scale_range)))
    centre = p / 2 + rng.uniform(-config.shift, config.shift, 2) * box_px
    half = box_px * scale / 2
    box = np.r_[centre - half, centre + half]
    crop = crop_box(patch, box, net.crop_px, net.context)
    t = box_to_window(target, window_of(box, net.context)) if np.all(np.isfinite(target)) else target
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
        t = t * np.array([-1, 1, 1, 1], np.float32)
    crop = hsv_jitter(np.ascontiguousarray(crop), rng)
    if rng.random() < 0.3:
        crop = cv2.GaussianBlur(crop, (0, 0), float(rng.uniform(0.5, 1.5)))
    if rng.random() < config.occlusion_probability:
        s = net.crop_px
        w, h = (int(v) for v in rng.integers(s // 6, s // 2, 2))
        x, y = (int(v) for v in rng.integers(0, s - min(w, h), 2))
        crop = crop.copy()
        crop[y : y + h, x : x + w] = rng.integers(0, 255, 3) if rng.random() < 0.5 else PAD_VALUE
    return crop, t


def sample_batch(crops: CropSet, config: CropTrainConfig, rng: np.random.Generator):
    """Class-balanced indices: ``background_fraction`` background, the rest uniform over species."""
    background = len(crops.class_names)
    by_class = [np.flatnonzero(crops.labels == k) for k in range(background + 1)]
    present = [k for k in range(background) if len(by_class[k])]
    n_bg = rng.binomial(config.batch_size, config.background_fraction) if len(by_class[background]) else 0
    ks = np.concatenate([np.full(n_bg, background), rng.choice(present, config.batch_size - n_bg)])
    idx = np.array([by_class[k][rng.integers(len(by_class[k]))] for k in ks])
    samples = [augment(crops.patches[i], crops.targets[i], config, rng) for i in idx]
    x = to_tensor([c for c, _ in samples])
    return x, torch.from_numpy(crops.labels[idx]), torch.from_numpy(np.stack([t for _, t in samples]))


def xyxy(t: torch.Tensor) -> torch.Tensor:
    """(N, 4) (dx, dy, log w, log h) in window sides -> (N, 4) xyxy in window sides (window centre at 0)."""
    wh = torch.exp(t[:, 2:].clamp(-4.0, 1.0))
    return torch.cat([t[:, :2] - wh / 2, t[:, :2] + wh / 2], 1)


def learning_rate(config: CropTrainConfig, step: int) -> float:
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
    return config.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))


@torch.inference_mode()
def accuracy(model: CropNet, crops: CropSet) -> dict[str, float]:
    """On un-augmented crops: species accuracy, background recall, and the median IoU of the mined boxes and
    of the refined ones with the labelled boxes."""

    model.eval()
    net = model.config
    box = patch_box(crops.patches.shape[1])
    window = window_of(box, net.context)
    preds, refined = [], []
    for start in range(0, len(crops.labels), 512):
        out = model(
            to_tensor(
                [crop_box(p, box, net.crop_px, net.context) for p in crops.patches[start : start + 512]]
            )
        )
        preds.append(out["logits"].argmax(1).numpy())
        refined += [box_from_window(t, window) for t in out["box"].numpy()]
    pred = np.concatenate(preds)
    bg = crops.labels == len(crops.class_names)
    iou_mined = [box_iou(box, t)[0, 0] for t in crops.targets[~bg]]
    iou_refined = [
        box_iou(r, t)[0, 0] for r, t in zip(np.array(refined)[~bg], crops.targets[~bg], strict=True)
    ]
    return {
        "species_accuracy": float(np.mean(pred[~bg] == crops.labels[~bg])),
        "background_recall": float(np.mean(pred[bg] == crops.labels[bg])) if bg.any() else float("nan"),
        "iou_mined_median": float(np.median(iou_mined)),
        "iou_refined_median": float(np.median(iou_refined)),
        "iou_mined_over_0.5": float(np.mean(np.array(iou_mined) >= 0.5)),
        "iou_refined_over_0.5": float(np.mean(np.array(iou_refined) >= 0.5)),
    }


def run(
    train: CropSet,
    out_path: Path,
    config: CropTrainConfig | None = None,
    progress: bool = True,
    train_seeds: list[int] | None = None,
) -> CropNet:
    """Trains the crop network on mined samples; writes the checkpoint to ``out_path`` (with the world seeds
    the samples came from, which ``bench detection`` refuses)."""
    config = config or CropTrainConfig()
    if config.net.class_names != train.class_names:
        config = config.model_copy(
            update={"net": config.net.model_copy(update={"class_names": train.class_names})}
        )
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    model = CropNet(config.net).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    bar = tqdm(range(config.steps), disable=not progress, desc="train crops", unit="step")
    t0 = time.process_time()
    for step in bar:
        rng = np.random.default_rng([config.seed, step])
        x, y, t = sample_batch(train, config, rng)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, step)
        out = model(x)
        # CosFace margin: the true class's cosine must beat the others by ``margin`` (tighter clusters).
        margin = config.margin * config.net.cosine_scale * F.one_hot(y, out["logits"].shape[1])
        loss = F.cross_entropy(out["logits"] - margin, y)
        pos = torch.isfinite(t).all(1)
        if pos.any():
            loss = loss + config.box_weight * (1.0 - giou(xyxy(out["box"][pos]), xyxy(t[pos]))).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
    logger.info("crop network: %d steps in %.0f s CPU", config.steps, time.process_time() - t0)
    model.eval()
    save_crop_checkpoint(
        out_path,
        model,
        train_config=config.model_dump(mode="json"),
        steps=config.steps,
        train_seeds=list(train_seeds or []),
    )
    return model


def training_class_names(data_root: Path) -> tuple[str, ...]:
    return tuple(n for n in load_data_yaml(data_root)["names"] if n not in NOVEL_SPECIES and n != BACKGROUND)


def train_shipped(
    data_root: Path,
    work_dir: Path,
    detector_weights: Path | None = None,
    out_path: Path | None = None,
    config: CropTrainConfig | None = None,
) -> Path:
    """Mines the train and val crops with a detector (cached in ``work_dir``), trains the crop network and
    writes it to ``out_path`` (default ``work_dir/crop_net.pt``) with its training seeds; logs val accuracy.
    """
    config = config or CropTrainConfig()
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    names = training_class_names(data_root)
    torch.set_num_threads(config.threads)
    sets = {}
    for split in ("train", "val"):
        path = work_dir / f"crops_{split}.npz"
        if not path.is_file():
            detector = SpeciesDetector.load(detector_weights, crop_net=False)
            mine(data_root, split, detector, config, names).save(path)
        sets[split] = CropSet.load(path)
        logger.info(
            "%s crops: %d, per class %s", split, len(sets[split].labels), np.bincount(sets[split].labels)
        )
    out_path = Path(out_path or work_dir / "crop_net.pt")
    seeds = TrainingSet(data_root, "train", names).seeds
    model = run(sets["train"], out_path, config, train_seeds=seeds)
    logger.info("crop network on val crops: %s", accuracy(model, sets["val"]))
    return out_path


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    parser = argparse.ArgumentParser(prog="python -m detection.training.train_crops")
    parser.add_argument(
        "--data", type=Path, required=True, help="YOLO dataset (detection.training.dataset layout)"
    )
    parser.add_argument("--work", type=Path, required=True, help="mined crops and the checkpoint go here")
    parser.add_argument("--steps", type=int, default=CropTrainConfig().steps)
    parser.add_argument("--weights", type=Path, default=None, help="detector that mines (default shipped)")
    args = parser.parse_args()
    print(train_shipped(args.data, args.work, args.weights, config=CropTrainConfig(steps=args.steps)))


if __name__ == "__main__":
    main()

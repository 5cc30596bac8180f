"""Training the detector from scratch on a rendered YOLO dataset (CPU friendly), with resume and export.

Samples are random crops (``crop_px`` square) of letterboxed images after flip, HSV jitter and scale /
translate, most of them around a labelled specimen: the network is fully convolutional, and crops cut the CPU
cost per labelled object several times. Assignment is centre sampling (as FCOS / YOLOX's centre prior): the
points of the level matching the box size within ``radius`` strides of its centre are positives; a point
claimed by several boxes takes the smallest. Losses: objectness BCE (don't-care points masked), GIoU on
the boxes, cross-entropy of the cosine classifier.

Determinism: every random draw of step k comes from ``default_rng([seed, k])``, and torch runs with
deterministic algorithms on one thread count, so a run resumed from a checkpoint gives the same weights as an
uninterrupted run.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm

from detection.runtime.checkpoints import load_checkpoint, save_checkpoint
from detection.runtime.network import STRIDES, Detector, DetectorConfig, decode_boxes, grid_points
from detection.runtime.preprocess import PAD_VALUE, letterbox, to_tensor
from detection.training.dataset import NOVEL_SPECIES, load_data_yaml
from detection.training.training_set import TrainingSet, half_resolution, hsv_jitter

logger = logging.getLogger(__name__)


class TrainConfig(BaseModel):
    """Training settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int = Field(4000, ge=1)
    batch_size: int = Field(16, ge=1)
    crop_px: int = Field(160, ge=32)
    lr: float = Field(3e-3, gt=0.0)
    weight_decay: float = Field(5e-4, ge=0.0)
    warmup_steps: int = Field(100, ge=0)
    seed: int = 0
    radius: float = Field(1.5, gt=0.0)
    object_crop_fraction: float = Field(0.8, ge=0.0, le=1.0)
    # Fraction of samples drawn from the frame at half resolution (see :func:`half_resolution`): the
    # detector then serves a 320x240 camera (the flight's) as well as the 640x480 one it is trained on.
    half_resolution_fraction: float = Field(0.5, ge=0.0, le=1.0)
    checkpoint_every: int = Field(200, ge=1)
    threads: int = Field(2, ge=1)
    model: DetectorConfig = DetectorConfig()


def make_sample(data: TrainingSet, i: int, config: TrainConfig, rng: np.random.Generator):
    """One augmented crop -> (image (S, S, 3) uint8, boxes (N, 4), classes (N,), ignore (M, 4)), crop px."""
    image, boxes, ignore = data.image(i), data.boxes[i], data.ignores[i]
    if rng.random() < config.half_resolution_fraction:
        image, boxes, ignore = half_resolution(image, boxes, ignore)
    image, lb = letterbox(image, config.model.input_px)
    boxes, classes, ignore = lb.to_input(boxes), data.classes[i], lb.to_input(ignore)
    scale = float(rng.uniform(0.7, 1.4))
    size = config.crop_px
    if len(boxes) and rng.random() < config.object_crop_fraction:
        b = boxes[rng.integers(len(boxes))]
        centre = (b[:2] + b[2:]) / 2 * scale + rng.uniform(-0.4, 0.4, 2) * size
    else:
        centre = rng.uniform(0, image.shape[1] * scale, 2)
    # Affine: input pixels -> crop pixels (scale about the origin, then move the chosen centre to the middle).
    tx, ty = size / 2 - centre
    M = np.array([[scale, 0, tx], [0, scale, ty]], np.float32)
    flip = rng.random() < 0.5
    if flip:
        M = np.array([[-1, 0, size], [0, 1, 0]], np.float32) @ np.vstack([M, [0, 0, 1]])
    crop = cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_LINEAR, borderValue=(PAD_VALUE,) * 3)
    crop = hsv_jitter(crop, rng)

    def warp(bx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(bx) == 0:
            return bx.reshape(0, 4), np.zeros(0, bool)
        x = bx[:, [0, 2]] * M[0, 0] + M[0, 2]
        y = bx[:, [1, 3]] * M[1, 1] + M[1, 2]
        out = np.stack([x.min(1), y.min(1), x.max(1), y.max(1)], 1)
        area = np.prod(out[:, 2:] - out[:, :2], 1)
        clipped = np.clip(out, 0, size)
        inside = np.prod(np.clip(clipped[:, 2:] - clipped[:, :2], 0, None), 1) / np.maximum(area, 1e-6)
        return clipped, inside

    boxes_c, inside = warp(boxes)
    ignore_c, ignore_inside = warp(ignore)
    keep = inside >= 0.6
    partial = (inside > 0.0) & ~keep
    ignore_all = np.concatenate([ignore_c[ignore_inside > 0], boxes_c[partial]]).reshape(-1, 4)
    return crop, boxes_c[keep].astype(np.float32), classes[keep], ignore_all.astype(np.float32)


def level_ranges(strides: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per point, the box sizes (sqrt area, px) its level is responsible for (overlapping ranges)."""
    lo = torch.where(strides == STRIDES[0], 0.0, torch.where(strides == STRIDES[1], 24.0, 72.0))
    hi = torch.where(strides == STRIDES[0], 48.0, torch.where(strides == STRIDES[1], 128.0, 1e9))
    return lo, hi


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of matching rows of (N, 4) xyxy boxes."""
    lt, rb = torch.max(a[:, :2], b[:, :2]), torch.min(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    area_a, area_b = (a[:, 2:] - a[:, :2]).prod(1), (b[:, 2:] - b[:, :2]).prod(1)
    union = area_a + area_b - inter + 1e-7
    iou = inter / union
    enclose = (torch.max(a[:, 2:], b[:, 2:]) - torch.min(a[:, :2], b[:, :2])).prod(1) + 1e-7
    return iou - (enclose - union) / enclose


def assign(gt: torch.Tensor, centres: torch.Tensor, strides: torch.Tensor, radius: float):
    """Centre sampling -> (matched gt index per point, -1 for background)."""
    num_points = len(centres)
    if len(gt) == 0:
        return torch.full((num_points,), -1, dtype=torch.long)
    cxy = (gt[:, :2] + gt[:, 2:]) / 2
    size = (gt[:, 2:] - gt[:, :2]).clamp(min=1).prod(1).sqrt()
    lo, hi = level_ranges(strides)
    near = ((centres[:, None, :] - cxy[None]).abs() < radius * strides[:, None, None]).all(-1)
    fits = (size[None] >= lo[:, None]) & (size[None] < hi[:, None])
    candidate = near & fits
    area = (gt[:, 2:] - gt[:, :2]).prod(1)
    cost = torch.where(
        candidate, area[None].expand_as(candidate), torch.full_like(candidate, 1e12, dtype=torch.float)
    )
    best = cost.argmin(1)
    return torch.where(candidate.any(1), best, torch.full_like(best, -1))


def compute_loss(
    out: dict, targets: list, input_hw: tuple[int, int], radius: float
) -> tuple[torch.Tensor, dict]:
    """Detection loss of a batch; ``targets`` are (boxes, classes, ignore) per image in input pixels."""
    centres, strides = grid_points(*input_hw)
    decoded = decode_boxes(out["box"], centres, strides)
    obj_losses, box_losses, cls_losses, num_pos = [], [], [], 0
    for b, (boxes, classes, ignore) in enumerate(targets):
        gt = torch.from_numpy(boxes)
        match = assign(gt, centres, strides, radius)
        pos = match >= 0
        obj_target = pos.float()
        weight = torch.ones_like(obj_target)
        if len(ignore):
            ig = torch.from_numpy(ignore)
            inside = (
                ((centres[:, None, :] >= ig[None, :, :2]) & (centres[:, None, :] <= ig[None, :, 2:]))
                .all(-1)
                .any(1)
            )
            weight = torch.where(inside & ~pos, 0.0, weight)
        obj_losses.append(
            (F.binary_cross_entropy_with_logits(out["obj"][b], obj_target, reduction="none") * weight).sum()
        )
        if pos.any():
            num_pos += int(pos.sum())
            box_losses.append((1.0 - giou(decoded[b, pos], gt[match[pos]])).sum())
            cls = torch.from_numpy(classes)[match[pos]]
            cls_losses.append(F.cross_entropy(out["logits"][b, pos], cls, reduction="sum"))
    n = max(num_pos, 1)
    zero = out["obj"].sum() * 0.0
    obj = torch.stack(obj_losses).sum() / n
    box = (torch.stack(box_losses).sum() if box_losses else zero) / n
    cls = (torch.stack(cls_losses).sum() if cls_losses else zero) / n
    total = obj + 5.0 * box + cls
    return total, {
        "obj": float(obj.detach()),
        "box": float(box.detach()),
        "cls": float(cls.detach()),
        "num_pos": num_pos,
    }


def learning_rate(config: TrainConfig, step: int) -> float:
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
    return config.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))


def run(
    data_root: Path,
    out_dir: Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    export_torchscript: bool = True,
    steps: int | None = None,
) -> dict:
    """Trains the detector; writes ``out_dir/last.pt`` (resumable), ``detector.pt`` and ``detector.ts``.

    Args:
        data_root: a dataset folder written by :func:`detection.training.dataset.build_dataset`.
        out_dir: where checkpoints go.
        config: training settings (with ``resume`` the checkpoint's own settings are used).
        resume: continue from ``out_dir/last.pt`` when it exists.
        stop_after: stop (with a checkpoint) after this global step, to test resuming.
        steps: total steps, overriding the config's (also when resuming: the learning-rate schedule is
            then the cosine over the new total from the step reached).
        progress: show a tqdm bar.
        export_torchscript: also write a traced TorchScript model at the end.

    Returns:
        A summary: steps done, loss history (per step), final checkpoint path.
    """
    config = config or TrainConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last = out_dir / "last.pt"
    start, history, opt_state = 0, [], None
    if resume and last.is_file():
        model, ckpt = load_checkpoint(last)
        config = TrainConfig.model_validate(ckpt["train_config"])
        start, history, opt_state = ckpt["step"], list(ckpt["history"]), ckpt["optimizer"]
        logger.info("resuming %s at step %d", last, start)
    if steps is not None:
        config = config.model_copy(update={"steps": steps})
    torch.manual_seed(config.seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(config.threads)
    class_names = config.model.class_names
    if not class_names:
        names = load_data_yaml(data_root)["names"]
        class_names = tuple(n for n in names if n not in NOVEL_SPECIES)
        config = config.model_copy(
            update={"model": config.model.model_copy(update={"class_names": class_names})}
        )
    if start == 0:
        model = Detector(config.model)
    model.train()
    data = TrainingSet(data_root, "train", class_names)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    if opt_state is not None:
        optimizer.load_state_dict(opt_state)
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    bar = tqdm(
        range(start, end), initial=start, total=config.steps, disable=not progress, desc="train", unit="step"
    )
    t0 = time.perf_counter()

    def checkpoint(step: int) -> None:
        save_checkpoint(
            last,
            model,
            step=step,
            history=history,
            optimizer=optimizer.state_dict(),
            train_config=config.model_dump(mode="json"),
        )

    for step in bar:
        rng = np.random.default_rng([config.seed, step])
        samples = [
            make_sample(data, int(i), config, rng) for i in rng.integers(len(data), size=config.batch_size)
        ]
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, step)
        out = model(to_tensor([s[0] for s in samples]))
        loss, parts = compute_loss(
            out, [s[1:] for s in samples], (config.crop_px, config.crop_px), config.radius
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()
        history.append(float(loss.detach()))
        bar.set_postfix(loss=f"{float(loss):.3f}", box=f"{parts['box']:.3f}", cls=f"{parts['cls']:.3f}")
        if (step + 1) % config.checkpoint_every == 0:
            checkpoint(step + 1)
    done = max(start, end)
    checkpoint(done)
    final = out_dir / "detector.pt"
    if done >= config.steps:
        model.eval()
        save_checkpoint(
            final, model, train_config=config.model_dump(mode="json"), steps=done, train_seeds=data.seeds
        )
        if export_torchscript:
            export(model, out_dir / "detector.ts")
    logger.info("trained to step %d in %.0f s", done, time.perf_counter() - t0)
    return {
        "steps": done,
        "history": history,
        "checkpoint": str(final if done >= config.steps else last),
        "model": model,
    }


class _Exported(torch.nn.Module):
    def __init__(self, model: Detector) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor):
        out = self.model(x)
        return out["obj"], out["box"], out["emb"], out["logits"]


def export(model: Detector, path: Path) -> Path:
    """Traced TorchScript of the detector: input (B, 3, S, S) in [0, 1] -> (obj, box, emb, logits)."""
    model.eval()
    size = model.config.input_px
    with torch.no_grad():
        traced = torch.jit.trace(_Exported(model), torch.zeros(1, 3, size, size))
    traced.save(str(path))
    return path

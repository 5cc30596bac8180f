"""The crop network: species embedding and specimen check of each detected box, from a small square crop.

The one-stage detector (:mod:`detection.runtime.network`) finds candidate boxes; this network looks at each
box again, cut from the full-resolution frame as a square of ``context`` times the box's long side around its
centre and resized to ``crop_px``, and gives:

- a unit embedding (``embedding_dim``), compared with the catalogue prototypes for species and novelty
  (:mod:`detection.runtime.novelty`), so a species added from reference images needs no retraining;
- cosine-classifier logits over the training species (for the max-logit / energy open-set scores);
- the probability that the box holds a specimen at all: the classifier has one more class, ``background``,
  trained on the detector's own false detections (trunks, canopy, rocks, terrain) in the training worlds;
- a refined box: the detector's boxes of far specimens (under ~12 px) are often off by a few pixels, IoU
  0.3-0.5; the crop, upsampled, shows the specimen's edges better. The refinement is predicted relative to the
  crop window (:func:`window_of`): centre offset and log size in units of the window side.

Catalogue reference images are cut the same way (:func:`crop_box` on the box the detector finds in them), so
prototypes and detections share one embedding geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from detection.runtime.checkpoints import (
    default_crop_weights_path,
    load_checkpoint,
    save_checkpoint,
    weights_hash,
)
from detection.runtime.inference import InferenceNet
from detection.runtime.network import ResBlock, conv_bn
from detection.runtime.preprocess import PAD_VALUE, to_tensor

CROP_CHECKPOINT_FORMAT = "sylvan-crop-net"
CROP_MODEL_VERSION = 1
BACKGROUND = "background"


class CropNetConfig(BaseModel):
    """Crop network settings; saved in every checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    crop_px: int = Field(48, ge=16)
    context: float = Field(1.5, ge=1.0)  # crop side / box long side
    widths: tuple[int, int, int, int] = (16, 24, 48, 96)  # stride 1, 2, 4, 8
    embedding_dim: int = Field(64, ge=4)
    class_names: tuple[str, ...] = ()  # training species; BACKGROUND is the extra last class
    cosine_scale: float = Field(16.0, gt=0.0)


class CropNet(nn.Module):
    """(B, 3, crop_px, crop_px) in [0, 1] -> dict ``emb`` (B, D) unit, ``logits`` (B, C + 1) cosine logits
    (training species then background), ``box`` (B, 4) (dx, dy, log w, log h) in window sides."""

    def __init__(self, config: CropNetConfig) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        layers: list[nn.Module] = [conv_bn(3, w[0], 3)]
        for c_in, c_out in zip(w[:-1], w[1:], strict=True):
            layers += [conv_bn(c_in, c_out, 3, 2), ResBlock(c_out)]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(w[-1], config.embedding_dim)
        cells = math.ceil(config.crop_px / 2 ** (len(w) - 1)) ** 2
        self.box_out = nn.Linear(w[-1] * cells, 4)
        nn.init.zeros_(self.box_out.weight)
        nn.init.constant_(self.box_out.bias, 0.0)
        with torch.no_grad():
            self.box_out.bias[2:] = -math.log(config.context)  # start at the unrefined box
        self.classifier = nn.Parameter(torch.randn(len(config.class_names) + 1, config.embedding_dim) * 0.1)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        f = self.body(x)
        emb = F.normalize(self.head(f.mean((2, 3))), dim=-1)
        logits = self.config.cosine_scale * emb @ F.normalize(self.classifier, dim=-1).T
        return {"emb": emb, "logits": logits, "box": self.box_out(f.flatten(1))}


def window_of(box_xyxy: np.ndarray, context: float) -> tuple[float, float, int]:
    """The crop window of a box (pixels): centre x, y and integer side, ``context`` x the box's long side
    (at least 2), its corner on whole pixels so crops and refinements share it exactly."""
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    side = max(x1 - x0, y1 - y0, 2.0) * context
    n = max(2, round(side))
    a0, b0 = math.floor((x0 + x1) / 2 - n / 2), math.floor((y0 + y1) / 2 - n / 2)
    return a0 + n / 2, b0 + n / 2, n


def box_from_window(t: np.ndarray, window: tuple[float, float, float]) -> np.ndarray:
    """(dx, dy, log w, log h) relative to a window -> xyxy pixels."""
    cx, cy, side = window
    x, y = cx + t[0] * side, cy + t[1] * side
    w, h = np.exp(np.clip(t[2:], -4.0, 1.0)) * side
    return np.array([x - w / 2, y - h / 2, x + w / 2, y + h / 2], np.float32)


def box_to_window(box_xyxy: np.ndarray, window: tuple[float, float, float]) -> np.ndarray:
    """Inverse of :func:`box_from_window`."""
    cx, cy, side = window
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    return np.array(
        [
            ((x0 + x1) / 2 - cx) / side,
            ((y0 + y1) / 2 - cy) / side,
            math.log(max(x1 - x0, 0.5) / side),
            math.log(max(y1 - y0, 0.5) / side),
        ],
        np.float32,
    )


def crop_box(image_rgb: np.ndarray, box_xyxy: np.ndarray, crop_px: int, context: float) -> np.ndarray:
    """The square crop (crop_px, crop_px, 3) uint8 of ``context`` x the box's long side around its centre.

    Parts outside the image are grey (``PAD_VALUE``); shrinking uses area interpolation, enlarging bilinear.
    Only the part inside the image is resized, so a huge box (a frame of noise) costs no more than the image.
    """
    cx, cy, n = window_of(box_xyxy, context)
    h, w = image_rgb.shape[:2]
    a0, b0 = round(cx - n / 2), round(cy - n / 2)
    out = np.full((crop_px, crop_px, 3), PAD_VALUE, np.uint8)
    sx0, sy0, sx1, sy1 = max(a0, 0), max(b0, 0), min(a0 + n, w), min(b0 + n, h)
    scale = crop_px / n
    dx0, dy0 = round((sx0 - a0) * scale), round((sy0 - b0) * scale)
    dx1, dy1 = round((sx1 - a0) * scale), round((sy1 - b0) * scale)
    if dx1 > dx0 and dy1 > dy0:
        interpolation = cv2.INTER_AREA if n > crop_px else cv2.INTER_LINEAR
        out[dy0:dy1, dx0:dx1] = cv2.resize(
            np.ascontiguousarray(image_rgb[sy0:sy1, sx0:sx1]),
            (dx1 - dx0, dy1 - dy0),
            interpolation=interpolation,
        )
    return out


@dataclass(frozen=True, slots=True)
class CropResult:
    """The crop network's view of N boxes.

    Attributes:
        embeddings: (N, D) unit embeddings.
        logits: (N, C) cosine logits over the training species.
        specimen: (N,) probability that the box holds a specimen (not background).
        boxes_xyxy: (N, 4) refined boxes, image pixels.
    """

    embeddings: np.ndarray
    logits: np.ndarray
    specimen: np.ndarray
    boxes_xyxy: np.ndarray


class CropEmbedder:
    """The crop network ready for inference.

    Args:
        model: a :class:`CropNet` (put in eval mode here; it runs as an
            :class:`detection.runtime.inference.InferenceNet` copy).
    """

    def __init__(self, model: CropNet) -> None:
        self.model = model.eval()
        self._net = InferenceNet(model, model.config.crop_px)
        self.version = f"crop-v{CROP_MODEL_VERSION}-{weights_hash(model)}"

    @classmethod
    def load(cls, path: Path | str | None = None) -> CropEmbedder:
        """Loads a checkpoint (default: the shipped ``detection/weights/crop_net.pt``)."""
        return cls(load_crop_checkpoint(path or default_crop_weights_path())[0])

    @property
    def config(self) -> CropNetConfig:
        return self.model.config

    @torch.inference_mode()
    def embed(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> CropResult:
        """The crop network's view of each box (image pixels) of an RGB uint8 image."""
        boxes = np.asarray(boxes_xyxy, np.float32).reshape(-1, 4)
        c = self.config
        if len(boxes) == 0:
            return CropResult(
                np.zeros((0, c.embedding_dim), np.float32),
                np.zeros((0, len(c.class_names)), np.float32),
                np.zeros(0, np.float32),
                np.zeros((0, 4), np.float32),
            )
        out = self._net(to_tensor([crop_box(image_rgb, b, c.crop_px, c.context) for b in boxes]))
        logits = out["logits"]
        specimen = 1.0 - torch.softmax(logits, 1)[:, -1]
        refined = [
            box_from_window(t, window_of(b, c.context))
            for t, b in zip(out["box"].numpy(), boxes, strict=True)
        ]
        return CropResult(out["emb"].numpy(), logits[:, :-1].numpy(), specimen.numpy(), np.stack(refined))


def save_crop_checkpoint(path: Path, model: CropNet, **extra) -> None:
    """Writes a crop-network checkpoint atomically (:func:`detection.runtime.checkpoints.save_checkpoint`)."""
    save_checkpoint(path, model, CROP_CHECKPOINT_FORMAT, CROP_MODEL_VERSION, **extra)


def load_crop_checkpoint(path: Path | str) -> tuple[CropNet, dict]:
    """Loads a crop-network checkpoint -> (model, the whole checkpoint dict).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a Sylvan crop-network checkpoint, another model version, or mismatched weights.
    """
    return load_checkpoint(
        path,
        CROP_CHECKPOINT_FORMAT,
        CROP_MODEL_VERSION,
        lambda config: CropNet(CropNetConfig.model_validate(config)),
        "crop network",
    )

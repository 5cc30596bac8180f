"""Pre-processing of detector inputs: image validation, letterboxing into the square input, tensors.

Images go in as RGB uint8 of any size: :func:`letterbox` scales the long side to ``input_px`` and pads with
grey (``PAD_VALUE``), as YOLO tools do.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

PAD_VALUE = 114


@dataclass(slots=True)
class Letterbox:
    """How an image was fitted into the square input: ``input = image * scale + (pad_x, pad_y)``."""

    scale: float
    pad_x: float
    pad_y: float

    def to_image(self, boxes_xyxy: np.ndarray) -> np.ndarray:
        out = np.asarray(boxes_xyxy, np.float32).copy()
        out[..., [0, 2]] = (out[..., [0, 2]] - self.pad_x) / self.scale
        out[..., [1, 3]] = (out[..., [1, 3]] - self.pad_y) / self.scale
        return out

    def to_input(self, boxes_xyxy: np.ndarray) -> np.ndarray:
        out = np.asarray(boxes_xyxy, np.float32).copy()
        out[..., [0, 2]] = out[..., [0, 2]] * self.scale + self.pad_x
        out[..., [1, 3]] = out[..., [1, 3]] * self.scale + self.pad_y
        return out


def check_image(image: np.ndarray) -> np.ndarray:
    """Validates an RGB/grey uint8 image; returns it as (H, W, 3) RGB. Raises ValueError on bad input."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"image must be (H, W, 3) with H, W >= 8, got {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    return image


def letterbox(image_rgb: np.ndarray, input_px: int) -> tuple[np.ndarray, Letterbox]:
    """Scales the long side to ``input_px`` and pads to a square with grey (centred)."""
    image_rgb = check_image(image_rgb)
    h, w = image_rgb.shape[:2]
    scale = input_px / max(h, w)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    resized = (
        image_rgb if (nw, nh) == (w, h) else cv2.resize(image_rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    )
    px, py = (input_px - nw) // 2, (input_px - nh) // 2
    out = np.full((input_px, input_px, 3), PAD_VALUE, np.uint8)
    out[py : py + nh, px : px + nw] = resized
    return out, Letterbox(scale, float(px), float(py))


def to_tensor(images_rgb: list[np.ndarray] | np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1]."""
    array = np.ascontiguousarray(np.stack(images_rgb) if isinstance(images_rgb, list) else images_rgb)
    return torch.from_numpy(array).permute(0, 3, 1, 2).float().div_(255.0)

"""One split of a rendered YOLO dataset as training images and labels, and the image augmentations that the
detector's and the crop network's training share."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from detection.training.dataset import load_data_yaml, read_yolo_labels


class TrainingSet:
    """Image paths and labels of one split, with species mapped to the training classes."""

    def __init__(self, root: Path, split: str, class_names: tuple[str, ...]) -> None:
        data = load_data_yaml(root)
        names = data["names"]
        width, height = data.get("sylvan_image_size", [320, 240])
        folder = Path(root) / "images" / split
        self.paths = sorted(folder.glob("*.jpg")) + sorted(folder.glob("*.png"))
        if not self.paths:
            raise FileNotFoundError(f"no images in {folder}")
        meta = {}
        meta_path = Path(root) / "meta" / f"{split}.jsonl"
        if meta_path.is_file():
            for line in meta_path.read_text().splitlines():
                row = json.loads(line)
                meta[row["name"]] = row
        self.seeds = sorted({int(row["seed"]) for row in meta.values() if "seed" in row})
        index = {name: i for i, name in enumerate(class_names)}
        self.boxes, self.classes, self.ignores = [], [], []
        for path in self.paths:
            label = Path(root) / "labels" / split / (path.stem + ".txt")
            boxes, classes = read_yolo_labels(label, width, height, len(names))
            mapped = np.array([index.get(names[k], -1) for k in classes], np.int64)
            # Boxes of species not trained on (novel ones, should a file hold them) become don't-care regions.
            ignore = [boxes[mapped < 0]]
            ignore.append(
                np.asarray(meta.get(path.stem, {}).get("ignore_xyxy", []), np.float32).reshape(-1, 4)
            )
            self.boxes.append(boxes[mapped >= 0])
            self.classes.append(mapped[mapped >= 0])
            self.ignores.append(np.concatenate(ignore))

    def __len__(self) -> int:
        return len(self.paths)

    def image(self, i: int) -> np.ndarray:
        image = cv2.imread(str(self.paths[i]), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot decode image {self.paths[i]}")
        return image[:, :, ::-1]


def hsv_jitter(image_rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    hsv = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-6, 6)) % 180
    hsv[..., 1] *= rng.uniform(0.6, 1.4)
    hsv[..., 2] *= rng.uniform(0.6, 1.4)
    return cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)


def half_resolution(image_rgb: np.ndarray, *boxes_xyxy: np.ndarray) -> tuple[np.ndarray, ...]:
    """The frame as a camera of half the resolution renders it, and the boxes in its pixels.

    Every other pixel, not an area average: a renderer (and a sensor without an optical low-pass filter)
    samples points, so a 320x240 render is as aliased as every other pixel of a 640x480 one. The boxes are
    halved, a quarter of a half-resolution pixel off the exact mapping of the sampled pixel centres.
    """
    return (np.ascontiguousarray(image_rgb[::2, ::2]), *(np.asarray(b, np.float32) / 2 for b in boxes_xyxy))

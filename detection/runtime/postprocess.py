"""Post-processing of detector outputs: decoded boxes, OpenCV NMS, per-image :class:`Detections`, box IoU."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from detection.runtime.network import decode_boxes, grid_points
from detection.runtime.preprocess import Letterbox


@dataclass(slots=True)
class Detections:
    """Detections in one image (original image pixels).

    Attributes:
        boxes_xyxy: (N, 4) float32.
        scores: (N,) objectness probability, or the crop-checked score
            (:class:`detection.runtime.detector.SpeciesDetector`).
        embeddings: (N, D) unit embeddings.
        logits: (N, C) cosine classifier logits over the training species.
    """

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    embeddings: np.ndarray
    logits: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes."""
    a, b = np.asarray(a, float).reshape(-1, 4), np.asarray(b, float).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), 2)
    area_a, area_b = np.prod(a[:, 2:] - a[:, :2], 1), np.prod(b[:, 2:] - b[:, :2], 1)
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-9)


def nms(
    boxes_xyxy: np.ndarray, scores: np.ndarray, score_threshold: float, iou_threshold: float
) -> np.ndarray:
    """Indices kept by OpenCV's NMS, best first."""
    if len(scores) == 0:
        return np.zeros(0, np.int64)
    xywh = np.concatenate([boxes_xyxy[:, :2], boxes_xyxy[:, 2:] - boxes_xyxy[:, :2]], 1)
    keep = cv2.dnn.NMSBoxes(xywh.tolist(), scores.tolist(), score_threshold, iou_threshold)
    return np.asarray(keep, np.int64).reshape(-1)


def postprocess(
    out: dict[str, torch.Tensor],
    input_hw: tuple[int, int],
    boxes: list[Letterbox],
    score_threshold: float = 0.25,
    iou_threshold: float = 0.5,
    max_candidates: int = 300,
) -> list[Detections]:
    """Raw outputs of a batch -> per-image :class:`Detections` in original pixels."""
    centres, strides = grid_points(*input_hw)
    decoded = decode_boxes(out["box"], centres, strides)
    probs = torch.sigmoid(out["obj"])
    results = []
    for b, lb in enumerate(boxes):
        keep = torch.nonzero(probs[b] >= score_threshold).flatten()
        if len(keep) > max_candidates:
            keep = keep[torch.topk(probs[b, keep], max_candidates).indices]
        bx = decoded[b, keep].numpy()
        sc = probs[b, keep].numpy()
        idx = nms(bx, sc, score_threshold, iou_threshold)
        results.append(
            Detections(
                lb.to_image(bx[idx]).reshape(-1, 4),
                sc[idx].astype(np.float32),
                # Explicit widths: numpy cannot infer -1 for an image without detections (size 0).
                out["emb"][b, keep][idx].numpy().reshape(len(idx), out["emb"].shape[-1]),
                out["logits"][b, keep][idx].numpy().reshape(len(idx), out["logits"].shape[-1]),
            )
        )
    return results

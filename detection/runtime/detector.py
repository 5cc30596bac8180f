"""The runtime species detector: letterbox, network, decoding and NMS, then the crop network's check.

NMS is OpenCV's ``cv2.dnn.NMSBoxes`` (:func:`detection.runtime.postprocess.nms`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from detection.runtime.checkpoints import default_weights_path, load_checkpoint, model_version_string
from detection.runtime.crops import CropEmbedder
from detection.runtime.inference import InferenceNet
from detection.runtime.network import Detector
from detection.runtime.postprocess import Detections, nms, postprocess
from detection.runtime.preprocess import check_image, letterbox, to_tensor

# One crop-network look at the detector's boxes, with the detector's thresholds: the baseline the benches
# compare the shipped settings with.
ONE_PASS_SETTINGS = {
    "score_threshold": 0.3,
    "candidate_threshold": 0.3,
    "max_checked": 32,
    "refine_passes": 1,
    "objectness_exponent": 1.0,
}


class SpeciesDetector:
    """The detector ready for inference: loads a checkpoint, letterboxes, runs, decodes, NMS.

    With a crop network (:class:`detection.runtime.crops.CropEmbedder`), every box of objectness at least
    ``candidate_threshold`` (the ``max_checked`` most confident) is looked at again from its crop, in
    ``refine_passes`` passes: each pass cuts the crop around the previous pass's refined box (the detector's
    boxes of far specimens are a few pixels off, so the first crop is off-centre as well), and between passes
    only the boxes that survive NMS and ``score_threshold`` go on. The last pass gives the box, the embedding,
    the species logits and the specimen probability; the score is ``objectness ** objectness_exponent`` x that
    probability (an exponent under 1 lets the crop network, which sees the box at 4-6x the detector's
    resolution, outrank the detector's objectness on small specimens; chosen on validation worlds). Without a
    crop network, all come from the detector's head and ``score_threshold`` applies to the objectness.

    The defaults were chosen on validation worlds 29-49 and 54-74 (``bench/detection_breakdown.py``): with
    them the crop network, rather than the detector's objectness, decides which boxes are specimens, and the
    scores are for ranking (the Spotter keeps its own ``min_score``).

    Args:
        model: a :class:`Detector` (put in eval mode here; it runs as the :class:`InferenceNet` copy
            ``net``, so later changes to its weights are not seen).
        score_threshold: minimum score kept (objectness, or the crop-checked score above).
        iou_threshold: NMS IoU.
        embedder: the crop network, or None.
        max_checked: the crop network looks at this many boxes per image at most, the most confident ones
            (its cost grows with them: a frame of noise passes hundreds of boxes; 12 keeps a frame under
            the 20 ms budget).
        candidate_threshold: minimum objectness of a box the crop network checks.
        refine_passes: crop-network passes (1: one look at the detector's box).
        objectness_exponent: the objectness's weight in the crop-checked score, in [0, 1].
    """

    def __init__(
        self,
        model: Detector,
        score_threshold: float = 0.05,
        iou_threshold: float = 0.5,
        embedder: CropEmbedder | None = None,
        max_checked: int = 12,
        candidate_threshold: float = 0.1,
        refine_passes: int = 2,
        objectness_exponent: float = 0.3,
    ) -> None:
        if refine_passes < 1 or max_checked < 1 or not 0.0 <= objectness_exponent <= 1.0:
            raise ValueError(
                f"refine_passes {refine_passes} and max_checked {max_checked} must be >= 1, "
                f"objectness_exponent {objectness_exponent} in [0, 1]"
            )
        self.model = model.eval()
        self.net = InferenceNet(model, model.config.input_px)
        self.score_threshold = score_threshold
        self.iou_threshold = iou_threshold
        self.embedder = embedder
        self.max_checked = max_checked
        self.candidate_threshold = candidate_threshold
        self.refine_passes = refine_passes
        self.objectness_exponent = objectness_exponent
        self.version = model_version_string(model)
        if embedder is not None:
            # The embeddings depend on the number of passes: it is part of the version catalogues key on.
            self.version += f"+{embedder.version}" + (f"x{refine_passes}" if refine_passes > 1 else "")

    @classmethod
    def load(
        cls,
        path: Path | str | None = None,
        crop_weights: Path | str | None = None,
        crop_net: bool = True,
        **kwargs,
    ) -> SpeciesDetector:
        """Loads a checkpoint (default: the shipped ``detection/weights/detector.pt``) and, with ``crop_net``,
        the crop network (default: the shipped ``detection/weights/crop_net.pt``)."""
        embedder = CropEmbedder.load(crop_weights) if crop_net else None
        return cls(load_checkpoint(path or default_weights_path())[0], embedder=embedder, **kwargs)

    @property
    def class_names(self) -> tuple[str, ...]:
        """The training species, in the order of :attr:`Detections.logits`."""
        return self.embedder.config.class_names if self.embedder else self.model.config.class_names

    @property
    def embedding_dim(self) -> int:
        """Width of :attr:`Detections.embeddings`."""
        return self.embedder.config.embedding_dim if self.embedder else self.model.config.embedding_dim

    @torch.inference_mode()
    def detect(self, images_rgb: list[np.ndarray]) -> list[Detections]:
        """Detects specimens in RGB uint8 images (any size). Raises ValueError on a malformed image."""
        px = self.model.config.input_px
        prepared = [letterbox(im, px) for im in images_rgb]
        out = self.net(to_tensor([im for im, _ in prepared]))
        threshold = self.score_threshold if self.embedder is None else self.candidate_threshold
        results = postprocess(out, (px, px), [lb for _, lb in prepared], threshold, self.iou_threshold)
        if self.embedder is None:
            return results
        return [self._check(check_image(im), dets) for im, dets in zip(images_rgb, results, strict=True)]

    def _check(self, image_rgb: np.ndarray, dets: Detections) -> Detections:
        """The crop network's passes over one image's candidates (see the class docstring)."""
        objectness = dets.scores[: self.max_checked] ** self.objectness_exponent
        crop = self.embedder.embed(image_rgb, dets.boxes_xyxy[: self.max_checked])
        for _ in range(self.refine_passes - 1):
            keep = nms(crop.boxes_xyxy, objectness * crop.specimen, self.score_threshold, self.iou_threshold)
            objectness = objectness[keep]
            crop = self.embedder.embed(image_rgb, crop.boxes_xyxy[keep])
        scores = objectness * crop.specimen
        keep = nms(crop.boxes_xyxy, scores, self.score_threshold, self.iou_threshold)
        return Detections(
            crop.boxes_xyxy[keep].reshape(-1, 4),
            scores[keep].astype(np.float32),
            # Explicit widths: numpy cannot infer -1 for a frame without detections (size 0).
            crop.embeddings[keep].reshape(len(keep), crop.embeddings.shape[1]),
            crop.logits[keep].reshape(len(keep), crop.logits.shape[1]),
        )

    def detect_one(self, image_rgb: np.ndarray) -> Detections:
        return self.detect([image_rgb])[0]

"""A small YOLO-style one-stage detector: CSP-lite backbone, PAN neck, anchor-free decoupled head.

The head predicts, at every point of strides 8, 16 and 32 (as YOLOX does): an objectness logit (class-agnostic
"specimen"), a box (centre offset and log size in stride units) and, in a separate branch, an L2-normalised
embedding. A cosine classifier over the training species sits on top of the embedding for training and for the
max-logit / energy open-set scores; the species of a detection at run time comes from the catalogue
prototypes (``detection.runtime.novelty``), so new species need no retraining.

Images go in as RGB uint8 of any size: :func:`letterbox` scales the long side to ``input_px`` and pads with
grey, as YOLO tools do. NMS is OpenCV's ``cv2.dnn.NMSBoxes``.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import onnxruntime
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

if TYPE_CHECKING:
    from detection.runtime.crops import CropEmbedder

CHECKPOINT_FORMAT = "sylvan-detector"
MODEL_VERSION = 1  # bump when the architecture or the output convention changes
PAD_VALUE = 114
STRIDES = (8, 16, 32)
# SpeciesDetector settings before 2026-12-14 (one crop-network look at the detector's boxes), for comparison.
ONE_PASS_SETTINGS = {
    "score_threshold": 0.3,
    "candidate_threshold": 0.3,
    "max_checked": 32,
    "refine_passes": 1,
    "objectness_exponent": 1.0,
}


class CheckpointError(ValueError):
    """A checkpoint is not a Sylvan detector checkpoint, or is one of another model version."""


class DetectorConfig(BaseModel):
    """Architecture settings; saved in every checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    widths: tuple[int, int, int, int, int] = (12, 24, 48, 80, 128)  # stem, stride 4, 8, 16, 32
    depths: tuple[int, int, int, int] = (0, 1, 1, 1)  # residual blocks per stage (stride 4..32)
    neck_channels: int = Field(40, ge=8)
    embedding_dim: int = Field(32, ge=4)
    class_names: tuple[str, ...] = ()
    input_px: int = Field(320, ge=64)
    cosine_scale: float = Field(16.0, gt=0.0)


def conv_bn(c_in: int, c_out: int, k: int = 3, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, s, k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.SiLU(inplace=True),
    )


class ResBlock(nn.Module):
    """Residual 3x3 block. Plain (not depthwise) convolutions: on CPU torch's depthwise backward is several
    times slower per FLOP, and training time on CPU is the budget that binds."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv = conv_bn(c, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x)


class CSPStage(nn.Module):
    """Stride-2 downsample then a CSP split: half the channels go through the blocks, half bypass them."""

    def __init__(self, c_in: int, c_out: int, depth: int) -> None:
        super().__init__()
        self.down = conv_bn(c_in, c_out, 3, 2)
        half = c_out // 2
        self.split_a = conv_bn(c_out, half, 1)
        self.split_b = conv_bn(c_out, half, 1)
        self.blocks = nn.Sequential(*[ResBlock(half) for _ in range(depth)])
        self.fuse = conv_bn(2 * half, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return self.fuse(torch.cat([self.blocks(self.split_a(x)), self.split_b(x)], 1))


class Detector(nn.Module):
    """Backbone + PAN neck + decoupled head; ``forward`` returns raw per-point outputs.

    Output of :meth:`forward` for an input (B, 3, H, W) in [0, 1]: a dict with ``obj`` (B, P) logits, ``box``
    (B, P, 4) (dx, dy, log w, log h) in stride units, ``emb`` (B, P, D) unit embeddings, ``logits`` (B, P, C)
    cosine classifier logits, where P sums (H/s)(W/s) over the strides 8, 16, 32.
    """

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        w, d, n = config.widths, config.depths, config.neck_channels
        self.stem = conv_bn(3, w[0], 3, 2)
        self.stages = nn.ModuleList([CSPStage(w[i], w[i + 1], d[i]) for i in range(4)])
        self.lateral = nn.ModuleList([conv_bn(c, n, 1) for c in w[2:]])
        self.top_down = nn.ModuleList([ResBlock(n) for _ in range(2)])
        self.down = nn.ModuleList([conv_bn(n, n, 3, 2) for _ in range(2)])
        self.bottom_up = nn.ModuleList([ResBlock(n) for _ in range(2)])
        # Decoupled head shared over levels (as NanoDet), with a learnt scale per level for the box sizes.
        self.reg_branch = nn.Sequential(conv_bn(n, n, 3), conv_bn(n, n, 3))
        self.cls_branch = nn.Sequential(conv_bn(n, n, 3), conv_bn(n, n, 3))
        self.box_out = nn.Conv2d(n, 4, 1)
        self.obj_out = nn.Conv2d(n, 1, 1)
        self.emb_out = nn.Conv2d(n, config.embedding_dim, 1)
        self.level_scale = nn.Parameter(torch.ones(len(STRIDES)))
        num_classes = max(len(config.class_names), 1)
        self.classifier = nn.Parameter(torch.randn(num_classes, config.embedding_dim) * 0.1)
        nn.init.constant_(self.obj_out.bias, -4.6)  # prior 1 % objectness: stable early training

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Neck outputs at strides 8, 16, 32."""
        x = self.stem(x)
        feats = []
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= 1:
                feats.append(x)
        p3, p4, p5 = (lat(f) for lat, f in zip(self.lateral, feats, strict=True))
        p4 = self.top_down[0](p4 + F.interpolate(p5, size=p4.shape[-2:], mode="nearest"))
        p3 = self.top_down[1](p3 + F.interpolate(p4, size=p3.shape[-2:], mode="nearest"))
        n4 = self.bottom_up[0](p4 + self.down[0](p3))
        n5 = self.bottom_up[1](p5 + self.down[1](n4))
        return [p3, n4, n5]

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        objs, boxes, embs = [], [], []
        for level, f in enumerate(self.features(x)):
            r = self.reg_branch(f)
            c = self.cls_branch(f)
            box = self.box_out(r)
            box = torch.cat([box[:, :2], box[:, 2:] * self.level_scale[level]], 1)
            objs.append(self.obj_out(r).flatten(2))
            boxes.append(box.flatten(2))
            embs.append(self.emb_out(c).flatten(2))
        obj = torch.cat(objs, 2)[:, 0]
        box = torch.cat(boxes, 2).transpose(1, 2)
        emb = F.normalize(torch.cat(embs, 2).transpose(1, 2), dim=-1)
        logits = self.config.cosine_scale * emb @ F.normalize(self.classifier, dim=-1).T
        return {"obj": obj, "box": box, "emb": emb, "logits": logits}


@functools.lru_cache(maxsize=16)
def grid_points(height_px: int, width_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (P, 2) (x, y px) and strides (P,) of the head points for an input size (cached: read only).

    Made outside inference mode even when first asked for inside it, so the cached tensors serve training too.
    """
    centres, strides = [], []
    with torch.inference_mode(False):
        for s in STRIDES:
            h, w = math.ceil(height_px / s), math.ceil(width_px / s)
            ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            centres.append(torch.stack([(xs.flatten() + 0.5) * s, (ys.flatten() + 0.5) * s], 1))
            strides.append(torch.full((h * w,), float(s)))
        return torch.cat(centres).float(), torch.cat(strides)


def decode_boxes(box: torch.Tensor, centres: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    """(..., P, 4) raw box outputs -> (..., P, 4) x0, y0, x1, y1 pixels."""
    s = strides[:, None]
    xy = centres + box[..., :2] * s
    wh = torch.exp(box[..., 2:].clamp(-6.0, 6.0)) * s
    return torch.cat([xy - wh / 2, xy + wh / 2], -1)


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


@dataclass(slots=True)
class Detections:
    """Detections in one image (original image pixels).

    Attributes:
        boxes_xyxy: (N, 4) float32.
        scores: (N,) objectness probability, or the crop-checked score (:class:`SpeciesDetector`).
        embeddings: (N, D) unit embeddings.
        logits: (N, C) cosine classifier logits over the training species.
    """

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    embeddings: np.ndarray
    logits: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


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
        from detection.runtime.crops import CropEmbedder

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


class InferenceNet(nn.Module):
    """A frozen copy of a network for CPU inference, run in ONNX Runtime.

    Every convolution followed by batch norm is folded into one convolution
    (``torch.nn.utils.fusion.fuse_conv_bn_eval``); the folded network is exported to ONNX on the first call
    of each input size (any batch size) and run by an ONNX Runtime session with as many threads as torch
    has (``torch.set_num_threads``; a new session when that changes). Same outputs as the eval-mode network
    up to float rounding; on one thread the 320x320 detector takes 6.7 ms instead of torch's 9.3 ms folded
    and 12.5 ms as trained.

    Args:
        model: the network (left untouched; its ``config`` is kept). Its forward returns a dict of tensors.
        input_px: export now for square inputs of this side (the export takes ~0.9 s: at start-up, not on
            the first frame in flight), or None: on the first call.
    """

    def __init__(self, model: nn.Module, input_px: int | None = None) -> None:
        super().__init__()
        net = copy.deepcopy(model).eval()
        for module in net.modules():
            if isinstance(module, nn.Sequential):
                for k in range(len(module) - 1):
                    conv, bn = module[k], module[k + 1]
                    if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                        module[k], module[k + 1] = fuse_conv_bn_eval(conv, bn), nn.Identity()
        self.net = net.requires_grad_(False)
        self.config = model.config
        # One session per (input height, width, torch's thread count): ONNX Runtime fixes both at creation.
        self._sessions: dict[tuple[int, int, int], tuple[onnxruntime.InferenceSession, list[str]]] = {}
        if input_px is not None:
            self._session(torch.zeros(1, 3, input_px, input_px))

    def _session(self, x: torch.Tensor) -> tuple[onnxruntime.InferenceSession, list[str]]:
        key = (int(x.shape[2]), int(x.shape[3]), torch.get_num_threads())
        if key not in self._sessions:
            self._sessions[key] = self._export(x[:1])
        return self._sessions[key]

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        session, keys = self._session(x)
        outputs = session.run(None, {"x": np.ascontiguousarray(x.detach().numpy(), dtype=np.float32)})
        return {key: torch.from_numpy(value) for key, value in zip(keys, outputs, strict=True)}

    def _export(self, example: torch.Tensor) -> tuple[onnxruntime.InferenceSession, list[str]]:
        with torch.inference_mode():
            keys = list(self.net(example).keys())

        class Outputs(nn.Module):  # ONNX wants a tuple of outputs, not a dict
            def __init__(self, net: nn.Module) -> None:
                super().__init__()
                self.net = net

            def forward(self, x):
                out = self.net(x)
                return tuple(out[key] for key in keys)

        buffer = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation notice
            torch.onnx.export(
                Outputs(self.net),
                (example.detach().clone(),),
                buffer,
                dynamo=False,
                opset_version=17,
                input_names=["x"],
                output_names=keys,
                dynamic_axes={"x": {0: "n"}, **{key: {0: "n"} for key in keys}},
            )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        options.inter_op_num_threads = 1
        session = onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        return session, keys


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def weights_hash(model: nn.Module) -> str:
    """8 hex digits of the SHA-256 of a module's weights (names the exact weights)."""
    h = hashlib.sha256()
    for tensor in model.state_dict().values():
        h.update(tensor.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:8]


def model_version_string(model: Detector) -> str:
    """``sylvan-det-v<MODEL_VERSION>-<8 hex of the weights>``: names the exact weights in each Sighting."""
    return f"sylvan-det-v{MODEL_VERSION}-{weights_hash(model)}"


def default_weights_path() -> Path:
    return Path(__file__).resolve().parents[1] / "weights" / "detector.pt"


def checkpoint_dict(
    model: nn.Module, fmt: str = CHECKPOINT_FORMAT, version: int = MODEL_VERSION, **extra
) -> dict:
    """The checkpoint of a model with a pydantic ``config``: format, version, config, weights, ``extra``."""
    return {
        "format": fmt,
        "model_version": version,
        "config": model.config.model_dump(mode="json"),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        **extra,
    }


def save_checkpoint(
    path: Path, model: nn.Module, fmt: str = CHECKPOINT_FORMAT, version: int = MODEL_VERSION, **extra
) -> None:
    """Writes a checkpoint atomically (temporary file then rename); the detector's by default."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(checkpoint_dict(model, fmt, version, **extra), tmp)
    tmp.replace(path)


def load_checkpoint(
    path: Path | str,
    fmt: str = CHECKPOINT_FORMAT,
    version: int = MODEL_VERSION,
    build=lambda config: Detector(DetectorConfig.model_validate(config)),
    what: str = "detector",
) -> tuple[nn.Module, dict]:
    """Loads a checkpoint -> (model, the whole checkpoint dict); the detector's by default.

    Args:
        fmt, version: the ``format`` and ``model_version`` the file must hold.
        build: the recorded config -> an untrained model; what: the model's name in errors.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a Sylvan checkpoint of that model, another model version, or weights that do
            not fit.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} checkpoint {path} not found")
    try:
        data = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for garbage files
        raise CheckpointError(f"{path} is not a torch checkpoint: {error}") from error
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise CheckpointError(f"{path} is not a Sylvan {what} checkpoint (format {fmt!r} expected)")
    if data.get("model_version") != version:
        raise CheckpointError(
            f"{path} holds {what} version {data.get('model_version')}, "
            f"this code runs version {version}: retrain or use matching code"
        )
    try:
        model = build(data["config"])
        model.load_state_dict(data["state_dict"])
    except Exception as error:
        raise CheckpointError(f"{path}: weights do not match the recorded config: {error}") from error
    return model.eval(), data

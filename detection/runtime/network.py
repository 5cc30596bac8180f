"""The detector network: a small YOLO-style one-stage detector (CSP-lite backbone, PAN neck, anchor-free
decoupled head) and the geometry of its head points.

The head predicts, at every point of strides 8, 16 and 32 (as YOLOX does): an objectness logit (class-agnostic
"specimen"), a box (centre offset and log size in stride units) and, in a separate branch, an L2-normalised
embedding. A cosine classifier over the training species sits on top of the embedding for training and for the
max-logit / energy open-set scores; the species of a detection at run time comes from the catalogue
prototypes (``detection.runtime.novelty``), so new species need no retraining.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

STRIDES = (8, 16, 32)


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


def count_parameters(model: nn.Module) -> int:
    """Number of parameters of a module."""
    return sum(p.numel() for p in model.parameters())

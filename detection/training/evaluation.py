"""Detection figures over labelled views: mAP@0.5 with ignore regions, recall, open-set scores, breakdowns.

:func:`score_views` runs a detector and a catalogue check over ``(seed, View)`` pairs and gives the figures
``bench detection`` prints. mAP: every detection takes the species of its catalogue match, score = detector
score x species probability; a detection is a true positive of its species when its IoU with an unmatched
labelled box of that species is at least 0.5, ignored when it overlaps a box of a novel species or a
don't-care box (far or mostly hidden specimens) by IoU 0.3 (as COCO's crowd boxes), else a false positive.

The breakdown says where AP goes (labelled boxes of catalogue species only): the class-agnostic recall per
box size (long side, pixels), the confusion of species among matched detections, and the mAP the same
detections would have with their species taken from the box they match (``map50_species_oracle``: the gap
to it is what species swaps cost).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

from detection.runtime.detector import SpeciesDetector
from detection.runtime.novelty import METHODS, NoveltyChecker, auroc
from detection.runtime.postprocess import Detections, box_iou
from detection.training.dataset import NOVEL_SPECIES, View

SIZE_EDGES_PX = (0, 8, 12, 16, 24, 48)  # box long side buckets of the breakdown (the last is open)


def average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float:
    """All-point interpolated AP (VOC 2010+ / COCO style) from scored detections flagged TP/FP."""
    if num_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores))
    tp = np.asarray(is_tp, float)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / num_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-9)
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[1.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


def match_known(view: View, detections: Detections, iou_min: float = 0.5) -> np.ndarray:
    """Index of the labelled box each detection matches (IoU >= iou_min, greedy by score), or -1."""
    match = np.full(len(detections), -1)
    if len(detections) == 0 or len(view.boxes_xyxy) == 0:
        return match
    iou = box_iou(detections.boxes_xyxy, view.boxes_xyxy)
    used = set()
    for i in np.argsort(-detections.scores):
        for j in np.argsort(-iou[i]):
            if iou[i, j] < iou_min:
                break
            if j not in used:
                match[i] = j
                used.add(j)
                break
    return match


class SpeciesAP:
    """Per-species AP@0.5 accumulated over views (the rule of the module docstring)."""

    def __init__(self, species: Iterable[str]) -> None:
        self.per_class = {s: ([], [], 0) for s in species}  # scores, TP flags, number of labelled boxes

    def add(self, view: View, boxes_xyxy: np.ndarray, species: list[str], scores: np.ndarray) -> None:
        """One view's detections: boxes (N, 4), their species, their scores (N,)."""
        novel = np.array([s in NOVEL_SPECIES for s in view.species], bool)
        ignore = np.concatenate([view.boxes_xyxy[novel], view.ignore_xyxy]).reshape(-1, 4)
        for s, (found, tps, n) in self.per_class.items():
            gt = np.array([k for k, sp in enumerate(view.species) if sp == s], int)
            used = set()
            for i in sorted((i for i in range(len(species)) if species[i] == s), key=lambda i: -scores[i]):
                ious = box_iou(boxes_xyxy[i], view.boxes_xyxy[gt])[0] if len(gt) else np.zeros(0)
                best = int(np.argmax(ious)) if len(ious) else -1
                if best >= 0 and ious[best] >= 0.5 and best not in used:
                    used.add(best)
                    found.append(float(scores[i]))
                    tps.append(True)
                elif len(ignore) and box_iou(boxes_xyxy[i], ignore).max() >= 0.3:
                    continue
                else:
                    found.append(float(scores[i]))
                    tps.append(False)
            self.per_class[s] = (found, tps, n + len(gt))

    def aps(self) -> dict[str, float]:
        return {
            s: average_precision(np.array(v[0]), np.array(v[1], bool), v[2])
            for s, v in self.per_class.items()
        }

    def mean(self) -> float:
        valid = [a for a in self.aps().values() if not np.isnan(a)]
        return float(np.mean(valid)) if valid else float("nan")


def score_views(
    detector: SpeciesDetector, checker: NoveltyChecker, views: Iterable[tuple[int, View]]
) -> dict:
    """Runs ``detector`` and ``checker`` over labelled views; the figures (see the module docstring).

    Returns:
        map50, ap50_per_species, recall_5_20m (class-agnostic, every labelled specimen at 5-20 m), auroc
        per open-set method (detections matched to known vs novel specimens), num_known_detections,
        num_novel_detections, map50_species_oracle, recall_by_size ({bucket: (hits, labelled)}),
        confusion (Counter of (true, predicted) species), first_frame (the first image, for latency).
    """
    known_species = sorted(checker.species_ids)
    ap, oracle = SpeciesAP(known_species), SpeciesAP(known_species)
    open_scores = {m: ([], []) for m in METHODS}
    near_gt = near_hit = 0
    by_size = {lo: [0, 0] for lo in SIZE_EDGES_PX}
    confusion: Counter = Counter()
    first_frame = None
    for _, view in views:
        first_frame = view.image_rgb if first_frame is None else first_frame
        dets = detector.detect_one(view.image_rgb)
        results = checker.match(dets)
        match = match_known(view, dets)
        predicted = [r.species_id for r in results]
        ap.add(view, dets.boxes_xyxy, predicted, dets.scores * np.array([r.probability for r in results]))
        truth = [view.species[j] if j >= 0 else p for j, p in zip(match, predicted, strict=True)]
        oracle.add(view, dets.boxes_xyxy, truth, dets.scores)
        for result, j in zip(results, match, strict=True):
            if j >= 0:
                for m in METHODS:
                    open_scores[m][int(view.species[j] in NOVEL_SPECIES)].append(result.scores[m])
        for j, (species, r) in enumerate(zip(view.species, view.range_m, strict=True)):
            hit = np.flatnonzero(match == j)
            if 5.0 <= r <= 20.0:
                near_gt += 1
                near_hit += int(len(hit) > 0)
            if species in NOVEL_SPECIES:
                continue
            long_side = float(np.max(view.boxes_xyxy[j, 2:] - view.boxes_xyxy[j, :2]))
            bucket = by_size[max(lo for lo in SIZE_EDGES_PX if long_side >= lo)]
            bucket[0] += int(len(hit) > 0)
            bucket[1] += 1
            if len(hit):
                confusion[(species, predicted[hit[0]])] += 1
    return {
        "map50": ap.mean(),
        "ap50_per_species": ap.aps(),
        "recall_5_20m": near_hit / near_gt if near_gt else float("nan"),
        "auroc": {m: auroc(np.array(k), np.array(n)) for m, (k, n) in open_scores.items()},
        "num_known_detections": len(open_scores["distance"][0]),
        "num_novel_detections": len(open_scores["distance"][1]),
        "map50_species_oracle": oracle.mean(),
        "recall_by_size": {lo: tuple(v) for lo, v in by_size.items()},
        "confusion": confusion,
        "first_frame": first_frame,
    }


def format_breakdown(f: dict) -> list[str]:
    """The breakdown lines: recall per box size, the species-oracle mAP, the species swaps."""
    edges = list(SIZE_EDGES_PX)
    names = [f"{lo}-{hi}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)] + [f">={edges[-1]}"]
    sizes = " ".join(
        f"{name}px={hit / n if n else float('nan'):.2f}({n})"
        for name, (hit, n) in zip(names, f["recall_by_size"].values(), strict=True)
    )
    swaps = sorted(((n, t, p) for (t, p), n in f["confusion"].items() if t != p), reverse=True)
    matched = sum(f["confusion"].values())
    return [
        f"recall_by_box_long_side {sizes}",
        f"map50_species_oracle={f['map50_species_oracle']:.3f} species_swaps={sum(n for n, _, _ in swaps)}"
        f"/{matched} " + " ".join(f"{t}->{p}:{n}" for n, t, p in swaps[:4]),
    ]

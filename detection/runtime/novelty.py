"""The catalogue check: species and probability from the nearest prototypes, and an open-set (novelty) score.

Each detection carries a unit embedding from the detector's embedding branch. Against the catalogue's species
prototypes (mean reference embedding per species) it gets cosine similarities; ``softmax(scale * sims)`` gives
the species probability. Four open-set scores are computed (higher = more likely novel), so they can be
compared side by side (``bench detection`` prints the AUROC of each):

- ``distance``: 1 - the largest cosine similarity to a prototype (works for species added without retraining);
- ``proto_energy``: the negative log-sum-exp of the scaled prototype similarities;
- ``max_logit``: minus the largest cosine-classifier logit (training species only);
- ``energy``: minus log-sum-exp of the classifier logits (Liu et al. 2020; training species only).

The decision threshold is calibrated on validation worlds, which hold only catalogue species: the score that
keeps ``known_acceptance`` (default 95 %) of known detections known.

A checker takes the station's catalogue changes (:meth:`NoveltyChecker.with_changes`): a species added with a
prototype is known from then on, since the calibrated thresholds of the prototype methods (``distance``,
``proto_energy``) hold for the distance to any prototype; the logit methods know the training species only.
:mod:`detection.runtime.catalogue_updates` keeps the drone's checker in step with the station's.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import logsumexp, softmax
from scipy.stats import rankdata

from detection.runtime.detector import SpeciesDetector
from detection.runtime.postprocess import Detections
from detection.runtime.preprocess import PAD_VALUE, check_image

log = logging.getLogger(__name__)

METHODS = ("distance", "proto_energy", "max_logit", "energy")
PROTOTYPE_METHODS = ("distance", "proto_energy")
DEFAULT_METHOD = "distance"
PROTOTYPE_SCALE = 16.0


@dataclass(frozen=True, slots=True)
class SpeciesNames:
    """A species' names for onboard labels (the vernacular name may be empty)."""

    scientific_name: str
    vernacular_name: str = ""


@dataclass(frozen=True, slots=True)
class CatalogueMatch:
    """The catalogue check of one detection.

    Attributes:
        species_id: nearest catalogue species (None when the catalogue is empty).
        probability: its softmax probability over the catalogue species.
        scores: open-set scores by method (higher = more novel).
        novel: the chosen method's score is above the calibrated threshold (or the catalogue is empty).
    """

    species_id: str | None
    probability: float
    scores: dict[str, float]
    novel: bool


def open_set_scores(
    embeddings: np.ndarray, logits: np.ndarray, prototypes: np.ndarray
) -> dict[str, np.ndarray]:
    """Open-set scores (N,) per method for (N, D) embeddings, (N, C) classifier logits, (K, D) prototypes."""
    embeddings = np.asarray(embeddings, np.float64).reshape(len(embeddings), -1)
    out = {}
    if len(prototypes):
        sims = embeddings @ np.asarray(prototypes, np.float64).T
        out["distance"] = 1.0 - sims.max(1)
        out["proto_energy"] = -logsumexp(PROTOTYPE_SCALE * sims, axis=1) / PROTOTYPE_SCALE
    else:
        out["distance"] = out["proto_energy"] = np.full(len(embeddings), np.inf)
    logits = np.asarray(logits, np.float64).reshape(len(embeddings), -1)
    out["max_logit"] = -logits.max(1) if logits.shape[1] else np.zeros(len(embeddings))
    out["energy"] = -logsumexp(logits, axis=1) if logits.shape[1] else np.zeros(len(embeddings))
    return out


class NoveltyChecker:
    """Matches detections against catalogue prototypes and flags novel ones.

    Args:
        species_ids: K catalogue species.
        prototypes: (K, D) unit prototypes.
        thresholds: calibrated threshold per method (a method without one flags nothing as novel unless the
            catalogue is empty).
        method: the score that decides ``novel``.
        names: species names by id, for labels (species without a prototype may have names too).

    A checker is not changed once built (:meth:`with_changes` returns a new one), so a thread may swap the
    checker another one reads.
    """

    def __init__(
        self,
        species_ids: list[str],
        prototypes: np.ndarray,
        thresholds: dict[str, float] | None = None,
        method: str = DEFAULT_METHOD,
        names: dict[str, SpeciesNames] | None = None,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"method {method!r} is not one of {METHODS}")
        self.species_ids = list(species_ids)
        protos = np.asarray(prototypes, np.float64)
        self.prototypes = (
            protos.reshape(len(self.species_ids), -1) if len(self.species_ids) else np.zeros((0, 1))
        )
        self.thresholds = dict(thresholds or {})
        self.method = method
        self.names = dict(names or {})

    @classmethod
    def from_catalogue(cls, catalogue, model_version: str, method: str = DEFAULT_METHOD) -> NoveltyChecker:
        """Prototypes, thresholds and names the catalogue holds for a detector version."""
        species, protos = catalogue.prototypes(model_version)
        thresholds = {m: t for m in METHODS if (t := catalogue.threshold(model_version, m)) is not None}
        names = {
            e.species_id: SpeciesNames(e.scientific_name, e.common_name) for e in catalogue.list_species()
        }
        return cls(species, protos, thresholds, method, names)

    def with_changes(self, changes: Iterable[Any]) -> NoveltyChecker:
        """A new checker with the station's catalogue changes applied in the order given.

        Args:
            changes: objects with ``species_id``, ``scientific_name``, ``vernacular_name``, ``prototype``
                (a (D,) vector or None) and ``removed``, as ``mission.link.catalogue_sync.CatalogueChange``
                (the runtime imports nothing of mission). A removal drops the species; a prototype adds the
                species or replaces its prototype (normalised to unit length); names are kept for labels; a
                change without a prototype keeps the prototype the checker has. A prototype of another
                length than the checker's, or not finite, is skipped and logged.

        Returns:
            The new checker: same thresholds and method; species added after the known ones.
        """
        dims = self.prototypes.shape[1] if len(self.species_ids) else None
        protos = dict(zip(self.species_ids, self.prototypes, strict=True))
        names = dict(self.names)
        for change in changes:
            sid = change.species_id
            if change.removed:
                protos.pop(sid, None)
                names.pop(sid, None)
                continue
            names[sid] = SpeciesNames(change.scientific_name, change.vernacular_name)
            if change.prototype is None:
                continue
            vector = np.asarray(change.prototype, np.float64).ravel()
            norm = float(np.linalg.norm(vector))
            if (dims is not None and vector.size != dims) or not np.isfinite(norm) or norm < 1e-9:
                log.warning("species %s: prototype of %d values (the detector's have %s) skipped", sid,
                            vector.size, dims)  # fmt: skip
                continue
            if sid not in protos and self.method not in PROTOTYPE_METHODS:
                log.warning("species %s is matched by prototype, but method %s decides novelty from the "
                            "classifier's training species only", sid, self.method)  # fmt: skip
            dims = vector.size
            protos[sid] = vector / norm
        ids = list(protos)
        matrix = np.stack([protos[s] for s in ids]) if ids else np.zeros((0, dims or 1))
        return NoveltyChecker(ids, matrix, self.thresholds, self.method, names)

    def match(self, detections: Detections) -> list[CatalogueMatch]:
        """One :class:`CatalogueMatch` per detection."""
        n = len(detections)
        if n == 0:
            return []
        scores = open_set_scores(detections.embeddings, detections.logits, self.prototypes)
        results = []
        if len(self.species_ids):
            probs = softmax(PROTOTYPE_SCALE * (detections.embeddings @ self.prototypes.T), axis=1)
        for i in range(n):
            per = {m: float(scores[m][i]) for m in METHODS}
            if not len(self.species_ids):
                results.append(CatalogueMatch(None, 0.0, per, True))
                continue
            k = int(np.argmax(probs[i]))
            threshold = self.thresholds.get(self.method, np.inf)
            results.append(
                CatalogueMatch(self.species_ids[k], float(probs[i, k]), per, per[self.method] > threshold)
            )
        return results


def calibrate_threshold(known_scores: np.ndarray, known_acceptance: float = 0.95) -> float:
    """Threshold keeping ``known_acceptance`` of known (validation) detections below it."""
    known_scores = np.asarray(known_scores, float)
    if len(known_scores) < 5:
        raise ValueError(f"need at least 5 validation detections to calibrate, got {len(known_scores)}")
    return float(np.quantile(known_scores, known_acceptance))


def auroc(scores_known: np.ndarray, scores_novel: np.ndarray) -> float:
    """Area under the ROC curve of "novel has the higher score" (Mann-Whitney U / n1 n0, ties count half)."""
    known, novel = np.asarray(scores_known, float), np.asarray(scores_novel, float)
    if len(known) == 0 or len(novel) == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([novel, known]))
    return float((ranks[: len(novel)].sum() - len(novel) * (len(novel) + 1) / 2) / (len(novel) * len(known)))


def embed_reference(detector: SpeciesDetector, image_rgb: np.ndarray, reference_px: int = 96) -> np.ndarray:
    """The embedding of the specimen in a reference image (a crop around one organism, with some context).

    The crop is scaled so its long side is ``reference_px`` (the size specimens have in flight frames) and
    pasted in the middle of a grey input; the most confident detection gives the embedding.

    Raises:
        ValueError: the image is malformed, or the detector finds no specimen in it.
    """
    import cv2

    image_rgb = check_image(image_rgb)
    h, w = image_rgb.shape[:2]
    scale = reference_px / max(h, w)
    small = cv2.resize(
        image_rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA
    )
    size = detector.model.config.input_px
    canvas = np.full((size, size, 3), PAD_VALUE, np.uint8)
    y0, x0 = (size - small.shape[0]) // 2, (size - small.shape[1]) // 2
    canvas[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
    saved = detector.score_threshold
    try:
        detector.score_threshold = 0.05
        detections = detector.detect_one(canvas)
    finally:
        detector.score_threshold = saved
    if len(detections) == 0:
        raise ValueError("no specimen found in the reference image")
    return detections.embeddings[int(np.argmax(detections.scores))]

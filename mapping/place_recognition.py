"""Place recognition over keyframes: a TF-IDF bag of binary words with an inverted index (DBoW2's scheme).

Each keyframe becomes an L1-normalised vector of TF-IDF weights over the words of a
:class:`~mapping.vocabulary.Vocabulary`; two vectors score ``sum_w min(q_w, d_w)`` in [0, 1] (DBoW2's L1
score, ``1 - |q - d|_1 / 2``). The index keeps, per word, the keyframes holding it and their weights, so a
query touches only the keyframes that share a word with it instead of scanning every vector. A candidate is
only a hint: accept a loop after :func:`mapping.loop_verification.verify_loop`.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass

import numpy as np

from mapping.vocabulary import Vocabulary, check_descriptors


@dataclass(frozen=True, slots=True)
class PlaceCandidate:
    """A keyframe that looks like the query.

    Attributes:
        keyframe_id: the id given to :meth:`KeyframeIndex.add`.
        score: L1 similarity of the two bag-of-words vectors, 0 (nothing shared) .. 1 (identical).
    """

    keyframe_id: int
    score: float


@dataclass(frozen=True, slots=True)
class BagOfWords:
    """A sparse L1-normalised TF-IDF vector: sorted word ids (M,) int64 and their weights (M,) float64."""

    words: np.ndarray
    weights: np.ndarray


def bag_of_words(vocabulary: Vocabulary, descriptors: np.ndarray) -> BagOfWords:
    """The TF-IDF vector of one image's ORB descriptors (N, 32) uint8; empty when none carries weight."""
    descriptors = check_descriptors(descriptors)
    if len(descriptors) == 0:
        return BagOfWords(np.zeros(0, dtype=np.int64), np.zeros(0))
    words, counts = np.unique(vocabulary.words(descriptors), return_counts=True)
    weights = counts / len(descriptors) * vocabulary.idf[words]
    keep = weights > 0.0
    total = weights[keep].sum()
    if total <= 0.0:
        return BagOfWords(np.zeros(0, dtype=np.int64), np.zeros(0))
    return BagOfWords(words[keep], weights[keep] / total)


class KeyframeIndex:
    """Inverted index of keyframes' bag-of-words vectors.

    Args:
        vocabulary: the words; the shipped one (:meth:`Vocabulary.load`) when None.
    """

    def __init__(self, vocabulary: Vocabulary | None = None) -> None:
        self.vocabulary = vocabulary if vocabulary is not None else Vocabulary.load()
        num_words = len(self.vocabulary.idf)
        # array('i'/'d') grows in amortised O(1) and numpy views it without a copy at query time.
        self._postings_slot = [array("i") for _ in range(num_words)]
        self._postings_weight = [array("d") for _ in range(num_words)]
        self._keyframe_ids: list[int] = []
        self._slot_of: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self._keyframe_ids)

    def add(self, keyframe_id: int, descriptors: np.ndarray) -> BagOfWords:
        """Indexes one keyframe.

        Args:
            keyframe_id: the caller's id, unique in this index.
            descriptors: its ORB descriptors (N, 32) uint8 (N may be 0: the keyframe is then never returned).

        Returns:
            The keyframe's bag-of-words vector.

        Raises:
            ValueError: a repeated id or descriptors of the wrong shape or type.
        """
        bow = bag_of_words(self.vocabulary, descriptors)
        self.add_bag(keyframe_id, bow)
        return bow

    def add_bag(self, keyframe_id: int, bow: BagOfWords) -> None:
        """Indexes one keyframe by its vector (from :func:`bag_of_words` with this index's vocabulary), e.g.
        the one its loop query computed already."""
        if keyframe_id in self._slot_of:
            raise ValueError(f"keyframe {keyframe_id} is already indexed")
        slot = len(self._keyframe_ids)
        self._keyframe_ids.append(int(keyframe_id))
        self._slot_of[int(keyframe_id)] = slot
        for word, weight in zip(bow.words.tolist(), bow.weights.tolist(), strict=True):
            self._postings_slot[word].append(slot)
            self._postings_weight[word].append(weight)

    def query(
        self, descriptors: np.ndarray, exclude_recent: int = 0, top_k: int = 5, min_score: float = 0.0
    ) -> list[PlaceCandidate]:
        """The keyframes most similar to an image, best first.

        Args:
            descriptors: the query image's ORB descriptors (N, 32) uint8.
            exclude_recent: the last this-many keyframes added are left out (they are the current place,
                not a loop).
            top_k: candidates returned at most.
            min_score: candidates scoring below are left out.

        Returns:
            Up to ``top_k`` :class:`PlaceCandidate`, score descending; empty when nothing is shared.
        """
        return self.query_bag(bag_of_words(self.vocabulary, descriptors), exclude_recent, top_k, min_score)

    def query_bag(
        self, bow: BagOfWords, exclude_recent: int = 0, top_k: int = 5, min_score: float = 0.0
    ) -> list[PlaceCandidate]:
        """:meth:`query` by a vector computed already with this index's vocabulary."""
        eligible = len(self._keyframe_ids) - max(exclude_recent, 0)
        if eligible <= 0 or len(bow.words) == 0 or top_k <= 0:
            return []
        slots, weights = self._postings(bow)
        if len(slots) == 0:
            return []
        scores = np.bincount(slots, weights=weights, minlength=len(self._keyframe_ids))[:eligible]
        top = np.argsort(-scores, kind="stable")[:top_k]
        return [
            PlaceCandidate(self._keyframe_ids[slot], float(scores[slot]))
            for slot in top
            if scores[slot] > 0.0 and scores[slot] >= min_score
        ]

    def score(self, descriptors: np.ndarray, keyframe_id: int) -> float:
        """The similarity of an image to one indexed keyframe (e.g. the previous one, to normalise by)."""
        bow = bag_of_words(self.vocabulary, descriptors)
        slots, weights = self._postings(bow)
        return float(weights[slots == self._slot_of[keyframe_id]].sum())

    def _postings(self, bow: BagOfWords) -> tuple[np.ndarray, np.ndarray]:
        """Every (keyframe slot, min(query weight, keyframe weight)) pair of the words the query holds."""
        slot_lists, weight_lists, query_weights = [], [], []
        for word, query_weight in zip(bow.words.tolist(), bow.weights.tolist(), strict=True):
            slots = self._postings_slot[word]
            if len(slots):
                slot_lists.append(np.frombuffer(slots, dtype=np.int32))
                weight_lists.append(np.frombuffer(self._postings_weight[word]))
                query_weights.append(query_weight)
        if not slot_lists:
            return np.zeros(0, dtype=np.int32), np.zeros(0)
        lengths = [len(slots) for slots in slot_lists]
        weights = np.minimum(np.concatenate(weight_lists), np.repeat(query_weights, lengths))
        return np.concatenate(slot_lists), weights

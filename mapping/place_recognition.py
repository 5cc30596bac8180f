"""Place recognition over keyframes: a TF-IDF bag of binary words with an inverted index (DBoW2's scheme).

Each keyframe becomes an L1-normalised vector of TF-IDF weights over the words of a
:class:`~mapping.vocabulary.Vocabulary`; two vectors score ``sum_w min(q_w, d_w)`` in [0, 1] (DBoW2's L1
score, ``1 - |q - d|_1 / 2``). The index keeps, per word, the keyframes holding it and their weights, so a
query touches only the keyframes that share a word with it instead of scanning every vector. A candidate is
only a hint: accept a loop after :func:`mapping.loop_verification.verify_loop`.
"""

from __future__ import annotations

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


class _InvertedLists:
    """Per word, the (keyframe slot, weight) entries: a compact sorted-by-word store plus a recent tail.

    Lookups gather whole lists of the compact store with one vectorised index (no per-word Python loop);
    appends go to the tail, folded into the compact store every ``fold_every`` keyframes in linear time
    (each word's new entries land after its old ones, so no global sort is needed).
    """

    def __init__(self, num_words: int, fold_every: int = 64) -> None:
        self._num_words = num_words
        self._fold_every = fold_every
        self._offsets = np.zeros(num_words + 1, dtype=np.int64)
        self._slots = np.zeros(0, dtype=np.int32)
        self._weights = np.zeros(0)
        self._tail_words: list[np.ndarray] = []
        self._tail_slots: list[np.ndarray] = []
        self._tail_weights: list[np.ndarray] = []

    def append(self, slot: int, bow: BagOfWords) -> None:
        self._tail_words.append(bow.words)
        self._tail_slots.append(np.full(len(bow.words), slot, dtype=np.int32))
        self._tail_weights.append(bow.weights)
        if len(self._tail_words) >= self._fold_every:
            self._fold()

    def lookup(self, bow: BagOfWords) -> tuple[np.ndarray, np.ndarray]:
        """Every (keyframe slot, min(query weight, keyframe weight)) of the words the query holds."""
        start, end = self._offsets[bow.words], self._offsets[bow.words + 1]
        lengths = end - start
        total = int(lengths.sum())
        # Positions start_i .. end_i - 1 of every query word, laid end to end.
        positions = np.arange(total) + np.repeat(start - (np.cumsum(lengths) - lengths), lengths)
        query_weight = np.repeat(bow.weights, lengths)
        slots, weights = [self._slots[positions]], [np.minimum(self._weights[positions], query_weight)]
        if self._tail_words:
            dense = np.zeros(self._num_words)
            dense[bow.words] = bow.weights
            tail_words = np.concatenate(self._tail_words)
            shared = dense[tail_words]
            hit = shared > 0.0
            slots.append(np.concatenate(self._tail_slots)[hit])
            weights.append(np.minimum(np.concatenate(self._tail_weights)[hit], shared[hit]))
        return np.concatenate(slots), np.concatenate(weights)

    def _fold(self) -> None:
        words = np.concatenate(self._tail_words)
        order = np.argsort(words, kind="stable")
        words = words[order]
        old_counts = np.diff(self._offsets)
        new_counts = np.bincount(words, minlength=self._num_words)
        offsets = np.concatenate([[0], np.cumsum(old_counts + new_counts)])
        slots = np.empty(offsets[-1], dtype=np.int32)
        weights = np.empty(offsets[-1])
        old_position = np.arange(len(self._slots)) + np.repeat(offsets[:-1] - self._offsets[:-1], old_counts)
        slots[old_position], weights[old_position] = self._slots, self._weights
        tail_start = np.concatenate([[0], np.cumsum(new_counts)])[:-1]
        new_position = offsets[words] + old_counts[words] + np.arange(len(words)) - tail_start[words]
        slots[new_position] = np.concatenate(self._tail_slots)[order]
        weights[new_position] = np.concatenate(self._tail_weights)[order]
        self._offsets, self._slots, self._weights = offsets, slots, weights
        self._tail_words, self._tail_slots, self._tail_weights = [], [], []


class KeyframeIndex:
    """Inverted index of keyframes' bag-of-words vectors.

    Args:
        vocabulary: the words; the shipped one (:meth:`Vocabulary.load`) when None.
    """

    def __init__(self, vocabulary: Vocabulary | None = None) -> None:
        self.vocabulary = vocabulary if vocabulary is not None else Vocabulary.load()
        self._lists = _InvertedLists(len(self.vocabulary.idf))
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
        self._lists.append(slot, bow)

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
        slots, weights = self._lists.lookup(bow)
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
        slots, weights = self._lists.lookup(bow)
        return float(weights[slots == self._slot_of[keyframe_id]].sum())

"""A vocabulary of binary visual words for ORB descriptors: a k-majority tree, as DBoW2 builds one.

The tree is complete and stored level by level: the children of node ``n`` of level ``l`` are nodes
``n * branching .. n * branching + branching - 1`` of level ``l + 1``; a word is a leaf's index. A child that
received no training descriptor is marked invalid and is never chosen. Each word carries an IDF weight
``ln(N / n_w)`` from the training images (N images, n_w of them holding word w).

The shipped vocabulary (``mapping/data/orb_vocabulary.npz``, branching 10, depth 4) is trained by
``python -m mapping.vocabulary`` on images that no test queries: EuRoC V1_01 (``euroc-v101-micro``), the
OpenCV chessboard pairs, the Middlebury Aloe pair and the species photos of ``../shared/data``; never on
KITTI or EuRoC MH_01, which the place-recognition tests and bench use.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mapping.paths import shared_data_dir

log = logging.getLogger(__name__)

DESCRIPTOR_BYTES = 32
ORB_SCALE_FACTOR = 1.2
DEFAULT_VOCABULARY_PATH = Path(__file__).resolve().parent / "data" / "orb_vocabulary.npz"
_TRAINING_FOLDERS = ("euroc-v101-micro", "opencv-stereo-calib", "middlebury-aloe", "species-images")
_INVALID_DISTANCE = 1 << 16


def check_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """``descriptors`` as a C-contiguous (N, 32) uint8 array; ValueError if it is not ORB's shape."""
    descriptors = np.asarray(descriptors)
    if descriptors.dtype != np.uint8 or descriptors.ndim != 2 or descriptors.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(
            f"ORB descriptors must be (N, 32) uint8, got {descriptors.shape} {descriptors.dtype}"
        )
    return np.ascontiguousarray(descriptors)


def make_orb(num_features: int = 1000) -> cv2.ORB:
    """The ORB extractor every vocabulary and index user shares (same scale pyramid as ORB-SLAM)."""
    return cv2.ORB_create(nfeatures=num_features, scaleFactor=ORB_SCALE_FACTOR, nlevels=8, fastThreshold=20)


@dataclass(slots=True)
class Vocabulary:
    """A k-majority tree of binary words with IDF weights.

    Attributes:
        branching: children per node (k).
        centres: per level 1..depth, the (k**level, 32) uint8 node centres.
        valid: per level, (k**level,) bool: the node received training descriptors.
        idf: (k**depth,) float64 IDF weight of each word (0 for an invalid leaf).
    """

    branching: int
    centres: list[np.ndarray]
    valid: list[np.ndarray]
    idf: np.ndarray

    @property
    def depth(self) -> int:
        """Levels below the root."""
        return len(self.centres)

    @property
    def num_words(self) -> int:
        """Words (valid leaves)."""
        return int(self.valid[-1].sum())

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """The word of each descriptor (N,) int64, by descending the tree to the nearest child (Hamming)."""
        descriptors = check_descriptors(descriptors)
        node = np.zeros(len(descriptors), dtype=np.int64)
        children = np.arange(self.branching)
        for centres, valid in zip(self.centres, self.valid, strict=True):
            index = node[:, None] * self.branching + children
            distance = np.bitwise_count(centres[index] ^ descriptors[:, None, :]).sum(axis=2, dtype=np.int32)
            distance[~valid[index]] = _INVALID_DISTANCE
            node = index[np.arange(len(node)), distance.argmin(axis=1)]
        return node

    def save(self, path: Path | str) -> None:
        """Writes the vocabulary as a compressed ``.npz``."""
        arrays = {f"centres_{level}": c for level, c in enumerate(self.centres)}
        arrays |= {f"valid_{level}": np.packbits(v) for level, v in enumerate(self.valid)}
        np.savez_compressed(path, branching=self.branching, idf=self.idf.astype(np.float32), **arrays)

    @classmethod
    def load(cls, path: Path | str = DEFAULT_VOCABULARY_PATH) -> Vocabulary:
        """Reads a vocabulary written by :meth:`save` (the shipped one by default)."""
        with np.load(path) as data:
            branching = int(data["branching"])
            depth = sum(1 for key in data.files if key.startswith("centres_"))
            centres = [data[f"centres_{level}"] for level in range(depth)]
            valid = [
                np.unpackbits(data[f"valid_{level}"], count=len(c)).astype(bool)
                for level, c in enumerate(centres)
            ]
            return cls(branching, centres, valid, data["idf"].astype(np.float64))


def _nearest(descriptors: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Hamming distance (N,) int32, index (N,)) of each descriptor's nearest centre (OpenCV SIMD)."""
    distance, index = cv2.batchDistance(descriptors, centres, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    return distance.ravel(), index.ravel()


def _seed_centres(descriptors: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each next centre drawn with probability proportional to the squared distance."""
    chosen = [int(rng.integers(len(descriptors)))]
    nearest = _nearest(descriptors, descriptors[chosen])[0].astype(np.float64)
    for _ in range(1, k):
        weights = nearest**2
        if weights.sum() == 0.0:
            break
        chosen.append(int(rng.choice(len(descriptors), p=weights / weights.sum())))
        nearest = np.minimum(nearest, _nearest(descriptors, descriptors[chosen[-1:]])[0])
    return descriptors[chosen]


def _k_majority(
    descriptors: np.ndarray, k: int, rng: np.random.Generator, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """Clusters binary descriptors: (centres (<=k, 32), label of each descriptor)."""
    if len(descriptors) <= k:
        return descriptors.copy(), np.arange(len(descriptors))
    centres = _seed_centres(descriptors, k, rng)
    bits = np.unpackbits(descriptors, axis=1)
    for _ in range(iterations):
        labels = _nearest(descriptors, centres)[1]
        # A cluster left empty is dropped rather than reseeded: the node simply has fewer children.
        majority = [bits[labels == c].mean(axis=0) >= 0.5 for c in range(len(centres)) if (labels == c).any()]
        new_centres = np.packbits(np.stack(majority), axis=1)
        if np.array_equal(new_centres, centres):
            break
        centres = new_centres
    return centres, _nearest(descriptors, centres)[1]


def train_vocabulary(
    descriptors_per_image: list[np.ndarray],
    branching: int = 10,
    depth: int = 4,
    seed: int = 0,
    iterations: int = 10,
) -> Vocabulary:
    """Builds a vocabulary by hierarchical k-majority clustering (k-means++ seeding), level by level.

    Args:
        descriptors_per_image: ORB descriptors (N_i, 32) uint8 of each training image.
        branching, depth: the tree's shape (branching**depth leaves at most).
        seed: seed of the clustering's random generator.
        iterations: k-majority iterations per node at most.
    """
    rng = np.random.default_rng(seed)
    images = [check_descriptors(d) for d in descriptors_per_image]
    everything = np.concatenate(images)
    node_of = np.zeros(len(everything), dtype=np.int64)
    centres, valid = [], []
    for level in range(1, depth + 1):
        level_centres = np.zeros((branching**level, DESCRIPTOR_BYTES), dtype=np.uint8)
        level_valid = np.zeros(branching**level, dtype=bool)
        next_node = np.empty_like(node_of)
        for parent in np.unique(node_of):
            members = np.flatnonzero(node_of == parent)
            child_centres, labels = _k_majority(everything[members], branching, rng, iterations)
            first = parent * branching
            level_centres[first : first + len(child_centres)] = child_centres
            level_valid[first : first + len(child_centres)] = True
            next_node[members] = first + labels
        node_of = next_node
        centres.append(level_centres)
        valid.append(level_valid)
        log.info("vocabulary level %d: %d nodes", level, level_valid.sum())
    vocabulary = Vocabulary(branching, centres, valid, np.zeros(branching**depth))
    images_with_word = np.zeros(branching**depth)
    for descriptors in images:
        images_with_word[np.unique(vocabulary.words(descriptors))] += 1
    seen = images_with_word > 0
    vocabulary.idf[seen] = np.log(len(images) / images_with_word[seen])
    return vocabulary


def _training_images(root: Path) -> list[np.ndarray]:
    # Ground-truth disparity and matting trimaps are label images, not photographs.
    paths = sorted(
        p
        for folder in _TRAINING_FOLDERS
        for p in (root / folder).rglob("*")
        if p.suffix in {".png", ".jpg"} and not p.stem.endswith(("GT", "trimap"))
    )
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    return [image for image in images if image is not None and image.std() > 3.0]


def build_default_vocabulary(output: Path | str = DEFAULT_VOCABULARY_PATH) -> Vocabulary:
    """Trains the shipped vocabulary from the non-test images of the shared data and writes it."""
    orb = make_orb(2000)
    descriptors = []
    for image in _training_images(shared_data_dir()):
        _, d = orb.detectAndCompute(image, None)
        if d is not None:
            descriptors.append(d)
    log.info("training on %d images, %d descriptors", len(descriptors), sum(map(len, descriptors)))
    vocabulary = train_vocabulary(descriptors)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    vocabulary.save(output)
    return vocabulary


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    built = build_default_vocabulary()
    log.info("%d words written to %s", built.num_words, DEFAULT_VOCABULARY_PATH)

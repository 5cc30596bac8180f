"""Real stereo frames turned into place features, shared by the place-recognition tests and bench.

KITTI seq1 (a straight drive, ~1.2 m per frame) and the EuRoC MH_01 clip (the MAV swung by hand round its
start point, revisiting the same views) are neither in the vocabulary's training set.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.calibration_io import rectify_rig
from mapping.datasets import EurocDataset, KittiOdometry
from mapping.place_features import PlaceFeatures, extract_place_features


@dataclass(frozen=True)
class PlaceSequence:
    """Features of a sequence's frames with the rectified cam0 poses in the world (ground truth).

    Attributes:
        features: one :class:`PlaceFeatures` per frame used.
        T_world_cam: (N, 4, 4) pose of the rectified cam0 of each frame in the ground-truth world, metres.
        K: 3x3 rectified cam0 matrix, pixels.
        frame_indices: the dataset's index of each frame used.
    """

    features: list[PlaceFeatures]
    T_world_cam: np.ndarray
    K: np.ndarray
    frame_indices: list[int]


def kitti_sequence(data: Path, step: int = 1) -> PlaceSequence:
    """KITTI seq1 frames 0, step, 2 step, ... (already rectified; poses are cam0's)."""
    dataset = KittiOdometry(data / "kitti-seq1")
    rig = dataset.rig
    indices = list(range(0, dataset.num_frames, step))
    features = []
    for index in indices:
        frame = dataset.read_frame(index)
        features.append(
            extract_place_features(frame.image_left, frame.image_right, rig.cam0.K, rig.baseline_m)
        )
    poses = np.array(dataset.poses_T_world_cam0())[indices]
    return PlaceSequence(features, poses, rig.cam0.K, indices)


def euroc_sequence(data: Path, step: int = 1) -> PlaceSequence:
    """EuRoC MH_01 clip frames, rectified; camera poses from the body ground truth nearest in time."""
    dataset = EurocDataset(data / "euroc-mh01-7s", data / "euroc-mh01-7s" / "groundtruth_tum.txt")
    rectification = rectify_rig(dataset.rig)
    rig = rectification.rig
    truth = dataset.ground_truth()
    truth_t_ns = np.array([state.t_ns for state in truth])
    indices = list(range(0, dataset.num_frames, step))
    features, poses = [], []
    for index in indices:
        frame = dataset.read_frame(index)
        left, right = rectification.rectify(frame.image_left, frame.image_right)
        features.append(extract_place_features(left, right, rig.cam0.K, rig.baseline_m))
        nearest = int(np.abs(truth_t_ns - frame.t_ns).argmin())
        poses.append(truth[nearest].T_world_body @ rig.cam0.T_body_cam)
    return PlaceSequence(features, np.array(poses), rig.cam0.K, indices)


def jittered(descriptors: np.ndarray, rng: np.random.Generator, flip_fraction: float = 0.05) -> np.ndarray:
    """A copy of ORB descriptors (N, 32) uint8, ``flip_fraction`` of each one's 256 bits flipped at random."""
    flips = int(round(256 * flip_fraction))
    rows = np.repeat(np.arange(len(descriptors)), flips)
    copy = descriptors.copy()
    # A (row, byte) drawn twice flips once: slightly fewer flips, much faster than np.bitwise_xor.at.
    columns = rng.integers(0, 32, len(rows))
    copy[rows, columns] ^= (1 << rng.integers(0, 8, len(rows))).astype(np.uint8)
    return copy

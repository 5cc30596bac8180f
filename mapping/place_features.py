"""What a keyframe keeps for place recognition and loop verification: ORB features with stereo depth.

ORB (not the VO front end's FAST + KLT) because the bag-of-words index and the descriptor matching of a
revisit need a descriptor that survives minutes and a changed viewpoint; the stereo depth comes from matching
the left ORB features along the same rectified row of the right image, refined to sub-pixel by the VO front
end's NCC search.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapping.features import match_stereo, refine_disparity_ncc, to_grey, triangulate_rectified
from mapping.vocabulary import make_orb


@dataclass(frozen=True, slots=True)
class PlaceFeatures:
    """ORB features of one rectified cam0 image, with stereo 3-D points where the right image gave depth.

    Attributes:
        keypoints_px: (N, 2) float64 pixel positions in the rectified cam0 image.
        descriptors: (N, 32) uint8 ORB descriptors.
        octaves: (N,) int ORB pyramid level of each feature: its position is good to ~1.2**octave pixels.
        points_cam_m: (N, 3) float64 positions in the rectified cam0 optical frame (x right, y down,
            z forward), metres; NaN rows where there is no stereo depth.
        disparity_px: (N,) float64 stereo disparity the points come from, pixels; NaN without depth.
    """

    keypoints_px: np.ndarray
    descriptors: np.ndarray
    octaves: np.ndarray
    points_cam_m: np.ndarray
    disparity_px: np.ndarray

    @property
    def has_depth(self) -> np.ndarray:
        """(N,) bool: the feature has a finite 3-D point in front of the camera and a positive disparity."""
        with np.errstate(invalid="ignore"):
            in_front = np.isfinite(self.points_cam_m).all(axis=1) & (self.points_cam_m[:, 2] > 0.0)
            return in_front & (self.disparity_px > 0.0)


def _detect(orb: cv2.ORB, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixels (N, 2), descriptors (N, 32), octaves (N,)) of an image's ORB features."""
    keypoints, descriptors = orb.detectAndCompute(grey, None)
    if descriptors is None:
        return np.zeros((0, 2)), np.zeros((0, 32), dtype=np.uint8), np.zeros(0, dtype=np.int64)
    pixels = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    return pixels, descriptors, np.array([k.octave for k in keypoints], dtype=np.int64)


def _stereo_disparity(
    left_px: np.ndarray,
    left_descriptors: np.ndarray,
    right_px: np.ndarray,
    right_descriptors: np.ndarray,
    max_row_error_px: float,
    max_disparity_px: float,
    max_hamming: int,
) -> np.ndarray:
    """Disparity (N,) of each left feature's unique right match on its row, NaN where none."""
    disparity = np.full(len(left_px), np.nan)
    if len(left_px) == 0 or len(right_px) < 2:
        return disparity
    d = left_px[:, None, 0] - right_px[None, :, 0]
    on_row = np.abs(left_px[:, None, 1] - right_px[None, :, 1]) <= max_row_error_px
    mask = (on_row & (d > 0.0) & (d <= max_disparity_px)).astype(np.uint8)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    for pair in matcher.knnMatch(left_descriptors, right_descriptors, k=2, mask=mask):
        if not pair or pair[0].distance > max_hamming:
            continue
        # Foliage repeats along a row: a second candidate nearly as good means the depth is a guess.
        if len(pair) == 2 and pair[0].distance > 0.8 * pair[1].distance:
            continue
        disparity[pair[0].queryIdx] = d[pair[0].queryIdx, pair[0].trainIdx]
    return disparity


def extract_place_features(
    image_left: np.ndarray,
    image_right: np.ndarray,
    K: np.ndarray,
    baseline_m: float,
    num_features: int = 1000,
    max_row_error_px: float = 1.5,
    min_disparity_px: float = 1.0,
    max_disparity_px: float = 200.0,
    max_hamming: int = 50,
    min_ncc: float = 0.8,
) -> PlaceFeatures:
    """ORB features of a rectified stereo pair, with 3-D points from row-constrained descriptor matching.

    Args:
        image_left, image_right: the rectified pair (grey or RGB uint8, same shape).
        K: 3x3 camera matrix of the rectified cam0, pixels.
        baseline_m: stereo baseline, metres.
        num_features: ORB features per image at most.
        max_row_error_px: how far off the left row a right match may lie, pixels.
        min_disparity_px, max_disparity_px: accepted disparities, pixels (the minimum bounds the depth).
        max_hamming: largest descriptor distance of a stereo match, bits.
        min_ncc: the sub-pixel refinement's correlation a depth needs.
    """
    grey_left, grey_right = to_grey(image_left), to_grey(image_right)
    orb = make_orb(num_features)
    left_px, left_descriptors, octaves = _detect(orb, grey_left)
    right_px, right_descriptors, _ = _detect(orb, grey_right)
    disparity = _stereo_disparity(
        left_px,
        left_descriptors,
        right_px,
        right_descriptors,
        max_row_error_px,
        max_disparity_px,
        max_hamming,
    )
    points = np.full((len(left_px), 3), np.nan)
    stereo_px = np.full(len(left_px), np.nan)
    matched = np.flatnonzero(np.isfinite(disparity))
    if len(matched):
        # ORB positions are quantised by their pyramid octave: KLT on the row, seeded by the descriptor
        # match, then the row NCC fit give the sub-pixel disparity (the VO front end's recipe).
        seed_px = left_px[matched].astype(np.float32)
        klt, good = match_stereo(
            grey_left, grey_right, seed_px, disparity[matched].astype(np.float32), 11, 2,
            max_row_error_px, 0.5, min_disparity_px, max_disparity_px,
        )  # fmt: skip
        refined, ncc = refine_disparity_ncc(grey_left, grey_right, seed_px, klt)
        good &= (ncc >= min_ncc) & (np.abs(refined - klt) <= 1.0) & (refined >= min_disparity_px)
        points[matched[good]] = triangulate_rectified(left_px[matched[good]], refined[good], K, baseline_m)
        stereo_px[matched[good]] = refined[good]
    return PlaceFeatures(left_px, left_descriptors, octaves, points, stereo_px)

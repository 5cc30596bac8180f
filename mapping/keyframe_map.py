"""The keyframe map: keyframes with their place features and map-frame poses, indexed for place recognition.

A :class:`KeyframeMap` is what loop closure queries and what ``--save-map`` saves / ``--load-map`` loads:
each :class:`MapKeyframe` holds its pose in the map frame (body FLU, metres) and the ORB + stereo features of
its rectified cam0 image. Keyframes of a loaded (prior) map are ``fixed``: their poses anchor the map frame
and are never optimised. A pose-graph correction moves the keyframes (:meth:`KeyframeMap.re_anchor`) without
rebuilding the bag-of-words index: the features do not change, only where they are.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace

import numpy as np

from mapping.errors import DataError
from mapping.frames import is_rigid_transform
from mapping.place_features import PlaceFeatures
from mapping.place_recognition import KeyframeIndex, PlaceCandidate
from mapping.vocabulary import Vocabulary


class KeyframeMapError(DataError, ValueError):
    """A keyframe the map cannot take: a repeated or unknown id, a pose that is not a rigid transform."""


@dataclass(frozen=True, slots=True)
class MapKeyframe:
    """One keyframe of a map.

    Attributes:
        keyframe_id: unique in its map.
        t_ns: when it was taken, nanoseconds.
        T_map_body: 4x4 pose of the body (FLU) in the map frame, metres.
        features: ORB + stereo points of the rectified cam0 image.
        fixed: True for a keyframe of a loaded (prior) map: its pose is not optimised.
    """

    keyframe_id: int
    t_ns: int
    T_map_body: np.ndarray
    features: PlaceFeatures
    fixed: bool = False


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    """A copy of a rigid transform, its rotation re-orthonormalised (poses chained or read from text files
    drift from SO(3) by ~1e-6)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not is_rigid_transform(T, atol=1e-4):
        raise KeyframeMapError(f"{name} must be a finite 4x4 rigid transform")
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T = T.copy()
    T[:3, :3] = U @ Vt
    return T


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    """:func:`_check_pose` of a stack (N, 4, 4) at once (a re-anchoring moves every keyframe)."""
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.isfinite(T).all():
        raise KeyframeMapError(f"{name}: every pose must be a finite 4x4 transform")
    R = T[:, :3, :3]
    orthonormal = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) <= 1e-4
    right_handed = np.abs(np.linalg.det(R) - 1.0) <= 1e-4
    last_row = np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) <= 1e-4
    if not (orthonormal & right_handed & last_row).all():
        raise KeyframeMapError(f"{name}: every pose must be a rigid transform")
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:, :3, :3] = U @ Vt
    return out


class KeyframeMap:
    """Keyframes in insertion order, with a bag-of-words index over their descriptors.

    Args:
        vocabulary: the ORB words the index uses (a saved map names the vocabulary it was built with).
        T_body_cam0: 4x4 pose of the rectified cam0 in the body, metres (the features are in that camera).
        K_rectified: 3x3 camera matrix of the rectified cam0, pixels.
        baseline_m: stereo baseline, metres.
    """

    def __init__(
        self, vocabulary: Vocabulary, T_body_cam0: np.ndarray, K_rectified: np.ndarray, baseline_m: float
    ) -> None:
        K = np.asarray(K_rectified, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise KeyframeMapError("K_rectified must be a finite 3x3 matrix")
        if not (np.isfinite(baseline_m) and baseline_m > 0.0):
            raise KeyframeMapError(f"baseline_m must be positive, got {baseline_m}")
        self.vocabulary = vocabulary
        self.T_body_cam0 = _check_pose(T_body_cam0, "T_body_cam0")
        self.K_rectified = K.copy()
        self.baseline_m = float(baseline_m)
        self._index = KeyframeIndex(vocabulary)
        self._keyframes: dict[int, MapKeyframe] = {}  # dicts keep insertion order

    def __len__(self) -> int:
        return len(self._keyframes)

    def __iter__(self) -> Iterator[MapKeyframe]:
        return iter(list(self._keyframes.values()))

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._keyframes

    def add(self, keyframe: MapKeyframe) -> None:
        """Stores and indexes a keyframe.

        Raises:
            KeyframeMapError: its id is in the map already, or its pose is not a rigid transform.
        """
        if keyframe.keyframe_id in self._keyframes:
            raise KeyframeMapError(f"keyframe {keyframe.keyframe_id} is already in the map")
        T = _check_pose(keyframe.T_map_body, f"keyframe {keyframe.keyframe_id}'s T_map_body")
        keyframe = replace(keyframe, T_map_body=T)
        self._index.add(keyframe.keyframe_id, keyframe.features.descriptors)
        self._keyframes[keyframe.keyframe_id] = keyframe

    def get(self, keyframe_id: int) -> MapKeyframe:
        """The keyframe of that id.

        Raises:
            KeyframeMapError: no such keyframe.
        """
        try:
            return self._keyframes[keyframe_id]
        except KeyError:
            raise KeyframeMapError(f"no keyframe {keyframe_id} in the map") from None

    def candidates(
        self,
        features: PlaceFeatures,
        max_results: int,
        exclude: Iterable[int] = (),
        min_score: float = 0.0,
    ) -> list[PlaceCandidate]:
        """The keyframes that look most like ``features``, best first (hints: verify before use).

        Args:
            features: the query image's place features.
            max_results: candidates returned at most.
            exclude: keyframe ids never returned (e.g. the recent ones: the current place, not a loop).
            min_score: candidates scoring below are left out.
        """
        excluded = set(exclude)
        if max_results <= 0:
            return []
        # Ask for enough that excluded ids cannot crowd out the rest.
        found = self._index.query(
            features.descriptors, top_k=max_results + len(excluded), min_score=min_score
        )
        return [c for c in found if c.keyframe_id not in excluded][:max_results]

    def re_anchor(self, T_map_body_by_id: Mapping[int, np.ndarray]) -> None:
        """Moves keyframes to new map-frame poses (same features, same index); fixed keyframes stay.

        Args:
            T_map_body_by_id: new 4x4 poses by keyframe id; ids not given keep their pose.

        Raises:
            KeyframeMapError: an unknown id or a pose that is not a rigid transform (nothing is moved then).
        """
        ids = [keyframe_id for keyframe_id in T_map_body_by_id if not self.get(keyframe_id).fixed]
        if not ids:
            return
        poses = _check_poses(np.array([T_map_body_by_id[k] for k in ids], dtype=np.float64), "new T_map_body")
        for keyframe_id, T in zip(ids, poses, strict=True):
            self._keyframes[keyframe_id] = replace(self._keyframes[keyframe_id], T_map_body=T)

    def compatibility_error(
        self, T_body_cam0: np.ndarray, K_rectified: np.ndarray, baseline_m: float, atol: float = 1e-6
    ) -> str | None:
        """Why this map's keyframes cannot be matched by a camera with these parameters, or None.

        The features are pixels and stereo points of one rectified camera: another K, baseline or cam0 pose
        would give wrong loop poses. ``atol`` is relative for K and the baseline, absolute for the pose.
        """
        K = np.asarray(K_rectified, dtype=np.float64)
        if K.shape != (3, 3) or not np.allclose(K, self.K_rectified, rtol=atol, atol=atol * abs(K).max()):
            return (
                f"rectified K {np.round(K, 3).tolist()} != the map's {np.round(self.K_rectified, 3).tolist()}"
            )
        if not np.isclose(baseline_m, self.baseline_m, rtol=atol, atol=0.0):
            return f"baseline {baseline_m:.6f} m != the map's {self.baseline_m:.6f} m"
        if not np.allclose(np.asarray(T_body_cam0, dtype=np.float64), self.T_body_cam0, atol=max(atol, 1e-6)):
            return "cam0's pose in the body differs from the map's"
        return None

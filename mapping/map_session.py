"""The survey map of one flight or replay: keyframes for ``--save-map``, relocalisation for ``--load-map``.

:class:`MapSession` watches the rectified stereo frames and the body poses the estimator gives them (the
"odometry" frame here is whatever frame those poses are in: VO's first body pose, the VIO world, or local ENU
with GPS). A frame becomes a map keyframe when the body has moved ``keyframe_spacing_m`` or turned
``keyframe_angle_deg`` since the last one; its ORB + stereo place features are extracted then (so frames in
between cost nothing). With a prior map each new keyframe is a relocalisation query
(:class:`mapping.relocalisation.Relocaliser`); once relocalised, :meth:`MapSession.to_map` moves a pose into
the prior map's frame.

The map :meth:`MapSession.keyframe_map` returns (what ``--save-map`` writes) is in the map frame: with a prior
map that was relocalised against, the prior's keyframes (fixed) and this run's (each placed by the
``T_map_odom`` known when it was taken, the first one for keyframes taken before it); otherwise this run's
keyframes alone, in its own frame (a prior never relocalised against is another frame and is left out,
logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from mapping.calibration import StereoRig
from mapping.frames import LocalTangentPlane, invert_transform, so3_log
from mapping.keyframe_map import KeyframeMap, MapKeyframe
from mapping.map_file import save_map
from mapping.place_features import extract_place_features
from mapping.relocalisation import RelocalisationConfig, Relocaliser
from mapping.vocabulary import Vocabulary

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class MapSessionConfig:
    """Settings of :class:`MapSession`.

    Attributes:
        keyframe_spacing_m: a new map keyframe after this much motion of the body, metres.
        keyframe_angle_deg: or after this much rotation, degrees.
        searching_spacing_m: the spacing at most while a prior map is loaded and not yet relocalised against
            (more queries, a sooner relocalisation).
        num_features: ORB features per keyframe.
        relocalisation: settings of the relocaliser (with a prior map).
    """

    keyframe_spacing_m: float = 1.0
    keyframe_angle_deg: float = 15.0
    searching_spacing_m: float = 0.5
    num_features: int = 1000
    relocalisation: RelocalisationConfig = field(default_factory=RelocalisationConfig)


@dataclass
class _LiveKeyframe:
    keyframe: MapKeyframe  # T_map_body holds the odometry pose until placed
    T_map_odom: np.ndarray | None  # the correction known when it was taken (None: before relocalisation)


class MapSession:
    """Map keyframes of one run, and its relocalisation against a prior map.

    Args:
        rig: the rectified rig the frames given to :meth:`observe` are in (the VO front end's ``rig``).
        prior_map: a loaded map of the area, or None.
        config: settings; defaults when None.
        vocabulary: the visual words (the prior map's, else the shipped ones).
    """

    def __init__(
        self,
        rig: StereoRig,
        prior_map: KeyframeMap | None = None,
        config: MapSessionConfig | None = None,
        vocabulary: Vocabulary | None = None,
    ) -> None:
        self.config = config or MapSessionConfig()
        self.rig = rig
        self.prior_map = prior_map
        if vocabulary is None:
            vocabulary = prior_map.vocabulary if prior_map is not None else Vocabulary.load()
        self.vocabulary = vocabulary
        self.relocaliser = (
            Relocaliser(prior_map, self.config.relocalisation) if prior_map is not None else None
        )
        self._live: list[_LiveKeyframe] = []
        self._next_id = 1 + max((k.keyframe_id for k in prior_map), default=-1) if prior_map else 0
        self._last_pose: np.ndarray | None = None

    @property
    def relocalised(self) -> bool:
        return self.relocaliser is not None and self.relocaliser.relocalised

    @property
    def T_map_odom(self) -> np.ndarray:
        """4x4 pose of the odometry frame in the map frame (identity until relocalised)."""
        T = self.relocaliser.T_map_odom if self.relocaliser is not None else None
        return np.eye(4) if T is None else T

    @property
    def relocalised_t_ns(self) -> int | None:
        """Time of the first relocalisation, None before (or without a prior map)."""
        return self.relocaliser.first_relocalised_t_ns if self.relocaliser is not None else None

    @property
    def num_keyframes(self) -> int:
        """Keyframes this run added."""
        return len(self._live)

    def to_map(self, T_odom_body: np.ndarray) -> np.ndarray:
        """A body pose moved into the map frame (unchanged until relocalised)."""
        return self.T_map_odom @ T_odom_body

    def wants_keyframe(self, T_odom_body: np.ndarray) -> bool:
        """The body has moved or turned enough since the last keyframe for a new one."""
        if self._last_pose is None:
            return True
        delta = invert_transform(self._last_pose) @ T_odom_body
        moved_m = float(np.linalg.norm(delta[:3, 3]))
        turned_deg = float(np.degrees(np.linalg.norm(so3_log(delta[:3, :3]))))
        searching = self.relocaliser is not None and not self.relocaliser.relocalised
        spacing_m = self.config.keyframe_spacing_m
        if searching:
            spacing_m = min(spacing_m, self.config.searching_spacing_m)
        return moved_m >= spacing_m or turned_deg >= self.config.keyframe_angle_deg

    def observe(self, t_ns: int, image_left: np.ndarray, image_right: np.ndarray, T_odom_body: np.ndarray):
        """Takes one rectified frame and its body pose; makes a keyframe (and a query) when it is due.

        Returns:
            The :class:`~mapping.relocalisation.RelocalisationResult` of the query, or None (no keyframe, or
            no prior map).
        """
        T_odom_body = np.asarray(T_odom_body, dtype=np.float64)
        if not np.isfinite(T_odom_body).all() or not self.wants_keyframe(T_odom_body):
            return None
        self._last_pose = T_odom_body.copy()
        features = extract_place_features(
            image_left,
            image_right,
            self.rig.cam0.K,
            self.rig.baseline_m,
            num_features=self.config.num_features,
        )
        keyframe_id = self._next_id
        self._next_id += 1
        result = None
        if self.relocaliser is not None:
            result = self.relocaliser.process(keyframe_id, t_ns, features, T_odom_body)
        T_map_odom = self.relocaliser.T_map_odom if self.relocaliser is not None else None
        self._live.append(
            _LiveKeyframe(MapKeyframe(keyframe_id, int(t_ns), T_odom_body, features), T_map_odom)
        )
        return result

    def keyframe_map(self) -> KeyframeMap:
        """The map to save: see the module's docstring for which keyframes and which frame."""
        cam0 = self.rig.cam0
        out = KeyframeMap(self.vocabulary, cam0.T_body_cam, cam0.K, self.rig.baseline_m)
        if self.relocalised:
            for keyframe in self.prior_map:
                out.add(keyframe)
            first = next(live.T_map_odom for live in self._live if live.T_map_odom is not None)
            for live in self._live:
                T_map_odom = live.T_map_odom if live.T_map_odom is not None else first
                out.add(replace(live.keyframe, T_map_body=T_map_odom @ live.keyframe.T_map_body))
            return out
        if self.prior_map is not None:
            logger.warning(
                "never relocalised against the prior map: the saved map holds this run's keyframes only"
            )
        for live in self._live:
            out.add(live.keyframe)
        return out

    def save(self, path, home: LocalTangentPlane | None, heading: str = "start"):
        """Writes :meth:`keyframe_map` with :func:`mapping.map_file.save_map`; returns the path."""
        return save_map(path, self.keyframe_map(), home=home, heading=heading)

    def summary(self) -> dict:
        """Figures of the run's map: keyframes, relocalisation counts, first relocalisation time (ns)."""
        out = {"keyframes_added": len(self._live), "prior_keyframes": len(self.prior_map or ())}
        if self.relocaliser is not None:
            out |= dict(self.relocaliser.counters)
            out["first_relocalised_t_ns"] = self.relocaliser.first_relocalised_t_ns
        return out

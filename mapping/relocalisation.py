"""Relocalisation against a prior (loaded) keyframe map: where the odometry frame lies in the map frame.

A query is a live keyframe: its place features and its body pose in the odometry frame. The prior map's best
bag-of-words candidates are verified by :func:`mapping.loop_verification.verify_loop` (stereo PnP + RANSAC and
its precision checks); each verified match gives a hypothesis of ``T_map_odom``. A forest repeats itself, so
one verified match is not trusted:

- the first relocalisation needs ``consensus`` hypotheses that agree (within ``agree_m`` / ``agree_deg``) from
  that many different live keyframes matched to that many different map keyframes, among the hypotheses of
  the last ``window`` queries: a wrong place of a self-similar forest would have to fool the verification
  twice, from two viewpoints, onto two map keyframes that agree on one wrong alignment;
- once relocalised, a hypothesis is taken only where it agrees with the current ``T_map_odom`` within
  ``gate_m`` plus ``gate_per_m`` of the straight-line distance from the last accepted one (the drift the
  odometry may have gathered), else it is refused with its reason: the estimate never jumps by more than that.

Both frames are gravity-aligned when the odometry is visual-inertial (``gravity_aligned``): a hypothesis is
then reduced to x, y, z and yaw, the four degrees of freedom a VIO frame leaves free.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from mapping.frames import invert_transform, make_transform, so3_log
from mapping.keyframe_map import KeyframeMap
from mapping.loop_verification import VerificationConfig, verify_loop
from mapping.place_features import PlaceFeatures

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RelocalisationConfig:
    """Settings of :class:`Relocaliser`; the defaults lean to refusing.

    Attributes:
        candidates: bag-of-words candidates verified per query at most, best first, once relocalised.
        candidates_searching: the same before the first relocalisation (the whole map is a candidate then).
        min_score: candidates scoring below are not verified.
        consensus: agreeing hypotheses (distinct live and map keyframes) the first relocalisation needs.
        window: queries whose hypotheses count toward the consensus.
        agree_m, agree_deg: two hypotheses agree within these (translation m, rotation deg).
        gate_m: once relocalised, a hypothesis further than this (plus the drift allowance) from the current
            ``T_map_odom`` is refused, metres.
        gate_per_m: drift allowance per metre of straight-line distance from the last accepted hypothesis.
        gate_deg: the same for rotation, degrees.
        gravity_aligned: the odometry and map frames share "up" (visual-inertial): keep only x, y, z, yaw.
        verification: thresholds of the geometric verification.
    """

    candidates: int = 3
    candidates_searching: int = 6
    min_score: float = 0.0
    consensus: int = 2
    window: int = 8
    agree_m: float = 0.3
    agree_deg: float = 3.0
    gate_m: float = 0.3
    gate_per_m: float = 0.02
    gate_deg: float = 5.0
    gravity_aligned: bool = True
    verification: VerificationConfig = field(default_factory=VerificationConfig)


@dataclass(frozen=True, slots=True)
class Hypothesis:
    """A verified match of a live keyframe to a map keyframe, as a pose of the odometry frame in the map.

    Attributes:
        t_ns: the live keyframe's time.
        query_id: the live keyframe's id (the caller's).
        map_keyframe_id: the map keyframe it matched.
        T_map_odom: 4x4 pose of the odometry frame in the map frame the match implies, metres.
        num_inliers: the verification's inliers.
    """

    t_ns: int
    query_id: int
    map_keyframe_id: int
    T_map_odom: np.ndarray
    num_inliers: int


@dataclass(frozen=True, slots=True)
class RelocalisationResult:
    """What one query did.

    Attributes:
        accepted: ``T_map_odom`` was set or updated by this query.
        reason: "relocalised", "updated", or why nothing changed.
        hypothesis: the verified match, None when no candidate verified.
    """

    accepted: bool
    reason: str
    hypothesis: Hypothesis | None = None


def _difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between two poses."""
    delta = invert_transform(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(
        np.degrees(np.linalg.norm(so3_log(delta[:3, :3])))
    )


def _yaw_only(T_map_odom: np.ndarray, p_odom_m: np.ndarray, p_map_m: np.ndarray) -> np.ndarray:
    """``T_map_odom`` reduced to a rotation about z, still taking the body at ``p_odom_m`` to ``p_map_m``.

    Keeping the translation as it was would move the body by the dropped tilt times its distance from the
    odometry origin (1 deg at 30 m: 0.5 m).
    """
    yaw = np.arctan2(T_map_odom[1, 0], T_map_odom[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(R, p_map_m - R @ p_odom_m)


class Relocaliser:
    """Finds and keeps ``T_map_odom`` from verified matches of live keyframes against a prior map.

    Args:
        prior_map: the loaded map (its keyframes' poses define the map frame).
        config: settings; defaults when None.
    """

    def __init__(self, prior_map: KeyframeMap, config: RelocalisationConfig | None = None) -> None:
        self.prior_map = prior_map
        self.config = config or RelocalisationConfig()
        self._T_cam0_body = invert_transform(prior_map.T_body_cam0)
        self._T_map_odom: np.ndarray | None = None
        self._recent: deque[list[Hypothesis]] = deque(maxlen=self.config.window)
        self._odom_at_last_accept: np.ndarray | None = None
        self.first_relocalised_t_ns: int | None = None
        self.counters: Counter = Counter()

    @property
    def relocalised(self) -> bool:
        return self._T_map_odom is not None

    @property
    def T_map_odom(self) -> np.ndarray | None:
        """4x4 pose of the odometry frame in the map frame, None until relocalised."""
        return None if self._T_map_odom is None else self._T_map_odom.copy()

    def hypotheses(self, query_id: int, t_ns: int, features: PlaceFeatures, T_odom_body: np.ndarray):
        """Every verified match of a live keyframe to the prior map, as :class:`Hypothesis` (best first)."""
        cfg = self.config
        found = []
        count = cfg.candidates if self.relocalised else cfg.candidates_searching
        for candidate in self.prior_map.candidates(features, count, min_score=cfg.min_score):
            keyframe = self.prior_map.get(candidate.keyframe_id)
            check = verify_loop(features, keyframe.features, self.prior_map.K_rectified, cfg.verification)
            self.counters["verified" if check.accepted else "verification_refused"] += 1
            if not check.accepted:
                continue
            T_map_cam0 = keyframe.T_map_body @ self.prior_map.T_body_cam0 @ check.T_candidate_query
            T_map_body = T_map_cam0 @ self._T_cam0_body
            T_map_odom = T_map_body @ invert_transform(T_odom_body)
            if cfg.gravity_aligned:
                T_map_odom = _yaw_only(T_map_odom, T_odom_body[:3, 3], T_map_body[:3, 3])
            found.append(Hypothesis(t_ns, query_id, keyframe.keyframe_id, T_map_odom, check.num_inliers))
        return found

    def process(
        self, query_id: int, t_ns: int, features: PlaceFeatures, T_odom_body: np.ndarray
    ) -> RelocalisationResult:
        """Queries the prior map with one live keyframe; sets or updates ``T_map_odom`` when trusted.

        Args:
            query_id: the live keyframe's id, unique per query.
            t_ns: its time, nanoseconds.
            features: its place features (rectified cam0 of the same rig as the map).
            T_odom_body: 4x4 body pose in the odometry frame at ``t_ns``.
        """
        self.counters["queries"] += 1
        found = self.hypotheses(query_id, t_ns, features, T_odom_body)
        if not found:
            return RelocalisationResult(False, "no verified match")
        if self._T_map_odom is None:
            return self._seek_consensus(found, T_odom_body)
        return self._update(found[0], T_odom_body)

    def _seek_consensus(self, found: list[Hypothesis], T_odom_body: np.ndarray) -> RelocalisationResult:
        cfg = self.config
        self._recent.append(found)
        pool = [h for query in self._recent for h in query]
        best: list[Hypothesis] = []
        for anchor in found:
            agreeing = [anchor]
            for other in pool:
                if other.query_id == anchor.query_id or any(
                    other.query_id == a.query_id or other.map_keyframe_id == a.map_keyframe_id
                    for a in agreeing
                ):
                    continue
                dt_m, dr_deg = _difference(anchor.T_map_odom, other.T_map_odom)
                if dt_m <= cfg.agree_m and dr_deg <= cfg.agree_deg:
                    agreeing.append(other)
            if len(agreeing) > len(best):
                best = agreeing
        if len(best) < cfg.consensus:
            self.counters["awaiting_consensus"] += 1
            reason = f"{len(best)} agreeing verified match(es) (< {cfg.consensus}): waiting for consensus"
            logger.info("relocalisation not yet trusted at t_ns=%d: %s", found[0].t_ns, reason)
            return RelocalisationResult(False, reason, found[0])
        self._accept(best[0], T_odom_body)
        self.first_relocalised_t_ns = best[0].t_ns
        self.counters["relocalisations"] += 1
        logger.info(
            "relocalised at t_ns=%d on map keyframes %s (%d inliers)",
            best[0].t_ns, sorted(h.map_keyframe_id for h in best), best[0].num_inliers,
        )  # fmt: skip
        return RelocalisationResult(True, "relocalised", best[0])

    def _update(self, hypothesis: Hypothesis, T_odom_body: np.ndarray) -> RelocalisationResult:
        cfg = self.config
        flown_m = float(np.linalg.norm(T_odom_body[:3, 3] - self._odom_at_last_accept))
        gate_m = cfg.gate_m + cfg.gate_per_m * flown_m
        # The pose the body would jump by, at the body: what the output would see.
        T_now = self._T_map_odom @ T_odom_body
        T_new = hypothesis.T_map_odom @ T_odom_body
        dt_m, dr_deg = _difference(T_now, T_new)
        if dt_m > gate_m or dr_deg > cfg.gate_deg:
            self.counters["refused_jumps"] += 1
            reason = (
                f"disagrees with the current relocalisation by {dt_m:.2f} m, {dr_deg:.1f} deg "
                f"(gate {gate_m:.2f} m, {cfg.gate_deg} deg)"
            )
            logger.info("relocalisation refused at t_ns=%d: %s", hypothesis.t_ns, reason)
            return RelocalisationResult(False, reason, hypothesis)
        self._accept(hypothesis, T_odom_body)
        self.counters["updates"] += 1
        return RelocalisationResult(True, "updated", hypothesis)

    def _accept(self, hypothesis: Hypothesis, T_odom_body: np.ndarray) -> None:
        self._T_map_odom = hypothesis.T_map_odom.copy()
        self._odom_at_last_accept = T_odom_body[:3, 3].copy()

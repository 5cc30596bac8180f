"""Individuals: the tracks of one animal or plant each, across frames, occlusions and survey lines.

An :class:`Individual` collects the views of one specimen: bearing rays (with stereo depth where the
stereo rig resolves it) for its position, appearance embeddings and classifier logits for its species, and the
best photos. :class:`IndividualTracker` associates each frame's detections with the individuals:

- an individual seen in the last few frames is predicted at its last box (the image barely moves between
  frames at 10-20 Hz) or, with a position, where that position projects in this view;
- an individual out of view for longer (occluded, on an earlier survey line, on the way home) is predicted
  only where its position projects, within the projected uncertainty of that position;
- a detection goes to the individual with the lowest cost within the gate (pixels over the gate, plus
  appearance: one minus the cosine similarity of the embeddings), one detection per individual per frame
  (Hungarian assignment), and starts a new tentative individual otherwise.

A tentative individual is *confirmed* once it has ``min_hits`` views and a position; one that leaves the view
unconfirmed is refused (logged and counted: most are false detections, seen once or twice). A confirmed
individual whose position falls within the gate of an earlier one of the same label and a similar look is
the earlier one seen again, and is merged into it.

Frames: rays and positions in the world (ENU, m); boxes in frame pixels.
"""

from __future__ import annotations

import logging
import math
import uuid
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import linear_sum_assignment

from detection.runtime.photos import Photo
from detection.runtime.triangulation import PointEstimate, RayObservation, radius_95_m, triangulate

logger = logging.getLogger(__name__)


class TrackerConfig(BaseModel):
    """Association and confirmation settings (pixels, frames, metres, seconds).

    Attributes:
        min_hits: views before a track can be confirmed.
        max_missed_frames: frames without a detection before a track leaves the view.
        recent_gate_px: smallest gate (pixel radius) round the predicted position of a track in view.
        projected_gate_sigma: gate in sigmas of the projected position uncertainty.
        min_similarity: appearance (embedding cosine) a detection needs to continue a track in view; the
            same specimen's detections are above 0.73 in 95 % of pairs, two species' above 0.66 in 25 %.
        reidentify_similarity: appearance needed to pick up an individual out of view, or to merge two.
        max_views: views kept per individual (thinned evenly over the track beyond it).
        min_mean_score: mean detector score a track needs: rocks, bushes and trunks the detector takes for
            specimens score 0.5-0.73 over a track, specimens 0.75-1.0.
        confirm_range_m: a track is confirmed only once a view came this close to it (farther, bearings
            of a few pixels place it metres off).
        confirm_radius_m: ... and only once its 95 % radius is this small.
        merge_m: a confirmed track within this distance (or the projected gate) of an earlier individual
            that looks the same is that individual.
        correlation_time_s: consecutive views within this time share their box and pose errors.
        independent_depths: what a track's stereo depths are worth together, in independent depths.
        guess_range_m: range assumed for a view without depth when predicting where it moves in the image.
        reattach_max_gate_px, reattach_max_radius_m: an individual out of view is looked for again only
            within this gate, and only when placed within this radius.
        max_individuals: individuals kept for re-identification.
        refit_all_below_views, refit_every_n_views: a track is re-triangulated on every view while it has
            fewer views than this, then on every n-th (a final refit happens when it leaves the view).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_hits: int = Field(3, ge=1)
    max_missed_frames: int = Field(8, ge=1)
    recent_gate_px: float = Field(24.0, gt=0.0)
    projected_gate_sigma: float = Field(4.0, gt=0.0)
    min_similarity: float = Field(0.75, ge=-1.0, le=1.0)
    reidentify_similarity: float = Field(0.8, ge=-1.0, le=1.0)
    max_views: int = Field(60, ge=3)
    min_mean_score: float = Field(0.75, ge=0.0, le=1.0)
    confirm_range_m: float = Field(25.0, gt=0.0)
    confirm_radius_m: float = Field(2.0, gt=0.0)
    merge_m: float = Field(2.0, ge=0.0)
    correlation_time_s: float = Field(0.5, ge=0.0)
    independent_depths: float | None = Field(1.0, gt=0.0)
    guess_range_m: float = Field(15.0, gt=0.0)
    reattach_max_gate_px: float = Field(60.0, gt=0.0)
    reattach_max_radius_m: float = Field(3.0, gt=0.0)
    max_individuals: int = Field(2000, ge=1)
    refit_all_below_views: int = Field(20, ge=0)
    refit_every_n_views: int = Field(4, ge=1)


@dataclass(slots=True)
class View:
    """One detection of an individual: time, box (px), detector score, embedding, logits, ray."""

    t_ns: int
    box_xyxy: np.ndarray
    score: float
    embedding: np.ndarray
    logits: np.ndarray
    ray: RayObservation | None


@dataclass(slots=True)
class Individual:
    """One specimen's track; see the module docstring.

    Attributes:
        individual_id: UUID, the id its records travel under.
        views: its detections (the latest ``max_views`` rays are kept for the position).
        photos: best photos first.
        estimate: the triangulated position, or None before one is fixed.
        confirmed: reported (or to be reported) as an individual.
        missed: frames since it was last detected.
        sent_revision: the last revision queued for the station (-1: not yet reported).
        sent: the state of the last queued record (position, radius, label, best photo quality).
    """

    individual_id: str
    first_seen_t_ns: int
    last_seen_t_ns: int
    last_box_xyxy: np.ndarray
    hits: int = 0
    missed: int = 0
    views: list[View] = field(default_factory=list)
    embedding_sum: np.ndarray | None = None
    logits_sum: np.ndarray | None = None
    photos: list[Photo] = field(default_factory=list)
    estimate: PointEstimate | None = None
    shared_covariance_m2: np.ndarray | None = None
    confirmed: bool = False
    sent_revision: int = -1
    sent: dict = field(default_factory=dict)
    dirty: bool = False

    @property
    def embedding(self) -> np.ndarray:
        """Mean embedding of its views, normalised to unit length."""
        return self.embedding_sum / max(float(np.linalg.norm(self.embedding_sum)), 1e-9)

    @property
    def nearest_range_m(self) -> float:
        """Closest its views came to its position (m, camera centre to estimate); inf without both."""
        if self.estimate is None:
            return math.inf
        centres = [v.ray.centre_world_m for v in self.views if v.ray is not None]
        if not centres:
            return math.inf
        return float(np.min(np.linalg.norm(np.array(centres) - self.estimate.position_world_m, axis=1)))

    @property
    def mean_score(self) -> float:
        """Mean detector score of its kept views."""
        return float(np.mean([v.score for v in self.views]))

    @property
    def mean_logits(self) -> np.ndarray:
        return self.logits_sum / max(self.hits, 1)

    @property
    def radius_95_m(self) -> float:
        """Horizontal 95 % radius of its position (m); inf without one."""
        return math.inf if self.estimate is None else radius_95_m(self.estimate.covariance_en_m2)

    def add(self, view: View, max_views: int) -> None:
        """Adds a detection (beyond ``max_views`` the views are thinned, their appearance kept)."""
        self.hits += 1
        self.missed = 0
        self.last_seen_t_ns = view.t_ns
        self.last_box_xyxy = view.box_xyxy
        self.embedding_sum = (
            view.embedding.copy() if self.embedding_sum is None else self.embedding_sum + view.embedding
        )
        self.logits_sum = view.logits.copy() if self.logits_sum is None else self.logits_sum + view.logits
        self.views.append(view)
        if len(self.views) > max_views:
            self._thin()
        self.dirty = True

    def _thin(self) -> None:
        """Drops the view closest in time to its neighbours (never the first or the latest), so the kept
        views spread over the whole track: its baseline."""
        times = np.array([v.t_ns for v in self.views], float)
        gaps = times[2:] - times[:-2]
        del self.views[1 + int(np.argmin(gaps))]

    def add_photo(self, photo: Photo, keep: int) -> None:
        """Keeps the ``keep`` best photos (at least one)."""
        self.photos.append(photo)
        self.photos.sort(key=lambda p: -p.quality)
        del self.photos[max(1, keep) :]

    def refit(self, correlation_time_s: float = 0.0, independent_depths: float | None = None) -> None:
        """Re-triangulates from its rays (the estimate stays as it was when the rays do not fix a point).

        Args:
            correlation_time_s: views closer in time than this share their errors (one independent view
                per this much track time); 0: every view is independent.
            independent_depths: what the stereo depths of its views are worth together, in independent
                depths (:func:`~detection.runtime.triangulation.triangulate`).
        """
        timed = [(v.t_ns, v.ray) for v in self.views if v.ray is not None]
        if not timed:
            return
        independent = None
        if correlation_time_s > 0:
            independent = 1.0 + (timed[-1][0] - timed[0][0]) * 1e-9 / correlation_time_s
        estimate = triangulate(
            [ray for _, ray in timed], self.shared_covariance_m2, independent, independent_depths
        )
        if estimate is not None:
            self.estimate = estimate

    def absorb(self, other: Individual, max_views: int) -> None:
        """Takes in the views and photos of ``other``, the same specimen tracked twice."""
        for view in other.views:
            self.views.append(view)
        self.views.sort(key=lambda v: v.t_ns)
        while len(self.views) > max_views:
            self._thin()
        self.hits += other.hits
        self.embedding_sum = self.embedding_sum + other.embedding_sum
        self.logits_sum = self.logits_sum + other.logits_sum
        self.first_seen_t_ns = min(self.first_seen_t_ns, other.first_seen_t_ns)
        self.last_seen_t_ns = max(self.last_seen_t_ns, other.last_seen_t_ns)
        self.last_box_xyxy, self.missed = other.last_box_xyxy, min(self.missed, other.missed)
        keep = max(len(self.photos), len(other.photos))  # what the Spotter keeps of one
        for photo in other.photos:
            self.add_photo(photo, keep)
        self.dirty = True


@dataclass(frozen=True, slots=True)
class CameraView:
    """What projecting into one frame needs: intrinsics at frame resolution, pose, image size."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_world_cam: np.ndarray
    width_px: int
    height_px: int

    def project(self, point_world_m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Pixel (u, v) of a world point and the 2x3 Jacobian d(u, v)/d(point); None behind the camera."""
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        p = R.T @ (point_world_m - t)
        if p[2] < 0.3:
            return None
        x, y, z = p
        uv = np.array([self.fx_px * x / z + self.cx_px, self.fy_px * y / z + self.cy_px])
        J_cam = np.array(
            [[self.fx_px / z, 0.0, -self.fx_px * x / z**2], [0.0, self.fy_px / z, -self.fy_px * y / z**2]]
        )
        return uv, J_cam @ R.T


@dataclass(slots=True)
class TrackerStats:
    """Counters: individuals confirmed, tentative tracks refused (never confirmed), re-identifications."""

    confirmed: int = 0
    refused_unconfirmed: int = 0
    refused_no_position: int = 0
    refused_low_score: int = 0
    refused_unplaced: int = 0
    merged_reidentified: int = 0
    reattached: int = 0


def box_centre(box_xyxy: np.ndarray) -> np.ndarray:
    return np.array([(box_xyxy[0] + box_xyxy[2]) / 2.0, (box_xyxy[1] + box_xyxy[3]) / 2.0])


class IndividualTracker:
    """Associates detections with individuals frame by frame; see the module docstring.

    Args:
        config: the settings.
        same_label: ``same_label(a, b)`` is True when two individuals carry the same species label (the
            catalogue check decides; re-identification and merging need it).
    """

    def __init__(self, config: TrackerConfig | None = None, same_label=None) -> None:
        self.config = config or TrackerConfig()
        self.same_label = same_label or (lambda a, b: True)
        self.individuals: list[Individual] = []
        self.stats = TrackerStats()

    def step(self, camera: CameraView, views: list[View]) -> tuple[list[Individual], list[Individual]]:
        """Associates one frame's detections (``views``, best score first); updates the positions.

        Returns:
            (individuals seen in this frame, individuals that just left the view: missed for more than
            ``max_missed_frames``; the confirmed ones stay for re-identification, the others are dropped).
        """
        c = self.config
        candidates = [ind for ind in self.individuals if ind.missed <= c.max_missed_frames or ind.confirmed]
        cost = np.full((len(candidates), len(views)), np.inf)
        for i, ind in enumerate(candidates):
            gate = self._gate(ind, camera)
            if gate is None:
                continue
            predicted, inverse_cov, recent = gate
            for j, view in enumerate(views):
                similarity = float(ind.embedding @ view.embedding)
                if similarity < (c.min_similarity if recent else c.reidentify_similarity):
                    continue
                r = box_centre(view.box_xyxy) - predicted
                distance2 = float(r @ inverse_cov @ r)
                if distance2 <= 1.0:
                    cost[i, j] = math.sqrt(distance2) + 2.0 * (1.0 - similarity)
        seen: list[Individual] = []
        taken = set()
        if len(candidates) and len(views):
            finite = np.where(np.isfinite(cost), cost, 1e6)
            for i, j in zip(*linear_sum_assignment(finite), strict=True):
                if np.isfinite(cost[i, j]):
                    ind = candidates[i]
                    if ind.missed > c.max_missed_frames:
                        self.stats.reattached += 1
                    ind.add(views[j], c.max_views)
                    seen.append(ind)
                    taken.add(j)
        for j, view in enumerate(views):
            if j in taken:
                continue
            ind = Individual(str(uuid.uuid4()), view.t_ns, view.t_ns, view.box_xyxy)
            ind.add(view, c.max_views)
            self.individuals.append(ind)
            seen.append(ind)
        for ind in seen:
            # A placed individual with many views moves little per view: refit it on every few views only.
            if ind.hits <= c.refit_all_below_views or ind.hits % c.refit_every_n_views == 0:
                ind.refit(c.correlation_time_s, c.independent_depths)
        left = []
        seen_ids = {id(ind) for ind in seen}
        for ind in list(self.individuals):
            if id(ind) in seen_ids:
                continue
            ind.missed += 1
            if ind.missed == c.max_missed_frames + 1:
                left.append(ind)
                ind.refit(c.correlation_time_s, c.independent_depths)  # with every view, for its last record
                if not ind.confirmed:
                    self.individuals.remove(ind)
                    if ind.hits >= c.min_hits and ind.estimate is None:
                        self.stats.refused_no_position += 1
                        logger.info(
                            "track %s refused: %d views but no position (no parallax, no depth)",
                            ind.individual_id[:8], ind.hits,
                        )  # fmt: skip
                    elif ind.hits >= c.min_hits and ind.mean_score >= c.min_mean_score:
                        self.stats.refused_unplaced += 1
                        logger.info(
                            "track %s refused: placed no better than %.1f m (95 %%), nearest view %.0f m",
                            ind.individual_id[:8], ind.radius_95_m, ind.nearest_range_m,
                        )  # fmt: skip
                    elif ind.hits >= c.min_hits:
                        self.stats.refused_low_score += 1
                        logger.info(
                            "track %s refused: mean detector score %.2f under %.2f",
                            ind.individual_id[:8], ind.mean_score, c.min_mean_score,
                        )  # fmt: skip
                    else:
                        self.stats.refused_unconfirmed += 1
                        logger.debug("track %s refused: %d view(s) only", ind.individual_id[:8], ind.hits)
        self._bound()
        return seen, left

    def confirm(self, ind: Individual) -> Individual:
        """Marks ``ind`` confirmed, or merges it into an earlier confirmed individual it re-identifies.

        Returns:
            The individual that carries the specimen from now on (``ind`` or the earlier one).
        """
        earlier = self._same_as(ind)
        if earlier is not None:
            earlier.absorb(ind, self.config.max_views)
            earlier.refit(self.config.correlation_time_s, self.config.independent_depths)
            self.individuals.remove(ind)
            self.stats.merged_reidentified += 1
            logger.info(
                "track %s re-identifies individual %s: merged",
                ind.individual_id[:8],
                earlier.individual_id[:8],
            )
            return earlier
        ind.confirmed = True
        self.stats.confirmed += 1
        return ind

    def ready(self, ind: Individual) -> bool:
        """True when a tentative individual has enough views and a position to be confirmed."""
        return (
            not ind.confirmed
            and ind.hits >= self.config.min_hits
            and ind.estimate is not None
            and ind.mean_score >= self.config.min_mean_score
            and ind.nearest_range_m <= self.config.confirm_range_m
            and ind.radius_95_m <= self.config.confirm_radius_m
        )

    def _same_as(self, ind: Individual) -> Individual | None:
        """The confirmed individual ``ind`` re-identifies (similar look, same label, within the gate or
        ``merge_m``), the nearest in sigmas; None."""
        best, best_distance = None, math.inf
        for other in self.individuals:
            if other is ind or not other.confirmed or other.estimate is None or ind.estimate is None:
                continue
            if float(other.embedding @ ind.embedding) < self.config.reidentify_similarity:
                continue
            if not self.same_label(other, ind):
                continue
            delta = (other.estimate.position_world_m - ind.estimate.position_world_m)[:2]
            covariance = other.estimate.covariance_en_m2 + ind.estimate.covariance_en_m2
            distance2 = float(delta @ np.linalg.solve(covariance, delta))
            close = (
                distance2 <= self.config.projected_gate_sigma**2 or np.hypot(*delta) <= self.config.merge_m
            )
            if close and distance2 < best_distance:
                best, best_distance = other, distance2
        return best

    def _gate(self, ind: Individual, camera: CameraView):
        """(predicted pixel, inverse gate covariance, recently seen) of an individual in a view, or None."""
        c = self.config
        recent = ind.missed <= c.max_missed_frames
        if ind.estimate is not None:
            projected = camera.project(ind.estimate.position_world_m)
            if projected is not None:
                uv, J = projected
                margin = c.recent_gate_px
                if (
                    -margin <= uv[0] <= camera.width_px + margin
                    and -margin <= uv[1] <= camera.height_px + margin
                ):
                    size = float(np.hypot(*(ind.last_box_xyxy[2:] - ind.last_box_xyxy[:2])))
                    pixel_cov = J @ ind.estimate.covariance_m2 @ J.T + np.eye(2) * (2.0 + 0.25 * size) ** 2
                    gate_cov = pixel_cov * c.projected_gate_sigma**2
                    if recent:
                        gate_cov = gate_cov + np.eye(2) * c.recent_gate_px**2
                        return uv, np.linalg.inv(gate_cov), recent
                    # Out of view for a while: only a well placed individual is looked for again, and only
                    # near where it should be (a loose gate would hand it another specimen's views).
                    if ind.radius_95_m <= c.reattach_max_radius_m:
                        largest = float(np.linalg.eigvalsh(gate_cov)[1])
                        if largest > c.reattach_max_gate_px**2:
                            gate_cov = gate_cov * (c.reattach_max_gate_px**2 / largest)
                        return uv, np.linalg.inv(gate_cov), recent
                    return None
        if recent:
            size = float(np.hypot(*(ind.last_box_xyxy[2:] - ind.last_box_xyxy[:2])))
            radius = max(c.recent_gate_px, size) * (1.0 + 0.25 * ind.missed)
            return self._predicted_last(ind, camera), np.eye(2) / radius**2, True
        return None

    def _predicted_last(self, ind: Individual, camera: CameraView) -> np.ndarray:
        """Where the last view's specimen appears in this view: its ray at its stereo depth (or at
        ``guess_range_m``) projected, so a turn or a climb between frames does not lose the track; the last
        box without a ray."""
        ray = ind.views[-1].ray
        if ray is not None:
            depth = ray.depth_m if ray.depth_m is not None else self.config.guess_range_m
            projected = camera.project(ray.centre_world_m + depth * ray.bearing_world)
            if projected is not None:
                return projected[0]
        return box_centre(ind.last_box_xyxy)

    def _bound(self) -> None:
        """Forgets the oldest confirmed individuals past ``max_individuals`` (their records are sent)."""
        excess = len(self.individuals) - self.config.max_individuals
        if excess > 0:
            self.individuals.sort(key=lambda ind: ind.last_seen_t_ns)
            del self.individuals[:excess]

"""The Spotter: detector, individuals and catalogue check on the onboard frames; records for the station.

For every stereo frame and the navigation state at its time, the Spotter detects specimens, finds each
one's own pixels in its box (:mod:`detection.runtime.specimen_pixels`), and turns it into a bearing ray in
the world (ENU, via the camera pose on the body and ``NavState.T_world_body``), with its stereo depth (SGBM
on a full-resolution strip round the box) as a prior along the ray where the rig resolves it. The
:class:`~detection.runtime.individuals.IndividualTracker` associates the detections with individuals and
triangulates each from its rays (:mod:`detection.runtime.triangulation`); the species comes from the mean
embedding of its views.

Records: an individual is reported once, as a :class:`~detection.runtime.sighting.Sighting`, when it is
confirmed (``min_hits`` views and a position); later a :class:`~detection.runtime.sighting.SightingUpdate`
carries a refined position, a better photo or a changed label, at most one per ``update_interval_s`` while
it is in view, and a last one with its last-seen time when it leaves the view (or at :meth:`Spotter.flush`).

Uncertainty: per view, the bearing's pixel noise and the pose's own noise; shared by the views of one
individual, the pose estimate's position error (its covariance) and the heading error's lateral effect at
the individual's range, which do not average out over the views (the estimate drifts slowly).

The Spotter matches its own full-resolution strip around each box and does not use the obstacle mapper's
disparity of the frame: the mapper matches the whole frame at half resolution, tuned for obstacles, so its
disparity error in frame pixels, and with it the depth error at a given range, is about twice the strip's.

Bad frames (malformed or truncated images, frames of one flat colour, a pose that is not finite) are
skipped and counted in :attr:`Spotter.stats`; they never raise. A frame whose pose is lost
(``NavState.status`` not OK) still feeds appearance and photos but gives no ray.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.detector import SpeciesDetector
from detection.runtime.individuals import CameraView, Individual, IndividualTracker, TrackerConfig, View
from detection.runtime.novelty import CatalogueMatch, NoveltyChecker
from detection.runtime.photos import crop_photo, touches_edge
from detection.runtime.postprocess import Detections
from detection.runtime.preprocess import check_image
from detection.runtime.reporting import IndividualReports, Record
from detection.runtime.sighting import Sighting
from detection.runtime.specimen_pixels import specimen_centre_px, specimen_mask, stereo_depth_at_box
from detection.runtime.triangulation import RayObservation
from mapping.calibration import StereoRig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState, NavStatus

logger = logging.getLogger(__name__)


class SpotterConfig(BaseModel):
    """Spotter settings (pixels, metres, seconds).

    Attributes:
        min_score: detections below this detector score are left out.
        min_box_px: so are boxes narrower or lower than this (a specimen beyond ~20 m at 320x240: its
            bearing is a pixel or two of box and its depth no depth).
        tracker: association and confirmation (:class:`~detection.runtime.individuals.TrackerConfig`).
        burst_size: photos kept (and sent) per individual; thumbnail_px: the thumbnail's longer side.
        max_depth_prior_m: stereo depths beyond this are not used (a fraction of a pixel of disparity).
        pixel_sigma_px: bearing noise of a specimen's centre (px), plus 5 % of its box (half a box when the
            box is cut by the image edge).
        disparity_sigma_px: smallest disparity 1-sigma (px); max_disparity_px: the strip's search range.
        depth_every_n_frames: stereo depth is matched on every n-th frame only: a track's depths are worth
            one independent depth together (:class:`~detection.runtime.individuals.TrackerConfig`), so a
            few per track do, and the strip matching is a third of the tracking's cost.
        heading_sigma_rad: heading error of the pose estimate, shared by the views of an individual.
        body_sigma_fraction: 1-sigma of where on a specimen its pixels' centre lies, as a fraction of its
            size (shared by its views too).
        update_interval_s, update_move_fraction: an update goes at most this often while the individual
            is in view, and only when it moved by this fraction of its last sent 95 % radius (or the radius
            shrank by 30 %, the label changed, or a photo 25 % better came).
        drone_id: the vehicle's name in its records; flight_id: the flight's UUID in its first records
            (None: not named).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_score: float = Field(0.4, ge=0.0, le=1.0)
    min_box_px: float = Field(5.0, ge=0.0)
    tracker: TrackerConfig = TrackerConfig()
    burst_size: int = Field(6, ge=0, le=30)
    thumbnail_px: int = Field(128, ge=16)
    max_depth_prior_m: float = Field(20.0, gt=0.0)
    pixel_sigma_px: float = Field(1.0, gt=0.0)
    disparity_sigma_px: float = Field(0.25, gt=0.0)
    max_disparity_px: int = Field(64, ge=16)
    heading_sigma_rad: float = Field(0.01, ge=0.0)
    body_sigma_fraction: float = Field(0.2, ge=0.0)
    body_sigma_fraction: float = Field(0.2, ge=0.0)
    depth_every_n_frames: int = Field(4, ge=1)
    update_interval_s: float = Field(5.0, ge=0.0)
    update_move_fraction: float = Field(0.25, gt=0.0)
    drone_id: str = "drone"
    flight_id: str | None = None


@dataclass(slots=True)
class SpotterStats:
    """Counters: frames seen, skipped as corrupt or empty, detections, individuals reported, updates sent."""

    frames: int = 0
    skipped_corrupt: int = 0
    skipped_empty: int = 0
    frames_pose_lost: int = 0
    detections: int = 0
    sightings: int = 0
    updates: int = 0
    relabelled: int = 0  # updates sent because a catalogue change changed an individual's label
    # Per frame: everything but the detector (wall ms).
    track_ms: list[float] = field(default_factory=list, repr=False)


@dataclass(slots=True)
class Fix:
    """One georeferenced detection: ENU point (m) and its 1-sigma (m), or None without depth."""

    position_world_m: np.ndarray | None
    sigma_m: float


class Spotter:
    """Runs on the frame stream; see the module docstring.

    Args:
        detector: the loaded detector.
        checker: catalogue prototypes and thresholds, or the :class:`OnboardCatalogue` the link updates
            during the flight: when its revision changes, every individual already reported is checked
            against it again and an update goes for each whose label changed (a species the station
            confirmed is no longer novel).
        rig: the stereo calibration of the frames (cam0 = left, its ``T_body_cam``).
        home: the tangent plane whose ENU frame ``NavState`` poses are in.
        config: settings.
    """

    def __init__(
        self,
        detector: SpeciesDetector,
        checker: NoveltyChecker | OnboardCatalogue,
        rig: StereoRig,
        home: LocalTangentPlane,
        config: SpotterConfig | None = None,
    ) -> None:
        self.detector = detector
        self.catalogue = checker
        self._revision, self.checker = self._snapshot()
        self.rig = rig
        self.home = home
        self.config = config or SpotterConfig()
        self.stats = SpotterStats()
        self.tracker = IndividualTracker(self.config.tracker, self._same_label)
        self.reports = IndividualReports(self.config, home, detector.version, self._match)

    def _snapshot(self) -> tuple[int, NoveltyChecker]:
        """The catalogue revision and its checker, read together (revision 0 for a fixed checker)."""
        if isinstance(self.catalogue, OnboardCatalogue):
            return self.catalogue.snapshot()
        return 0, self.catalogue

    # -------------------------------------------------------------------------------------- frame checks
    def _usable(self, frame, nav: NavState) -> bool:
        try:
            left = check_image(frame.image_left)
            right = frame.image_right
            if right is not None:
                right = check_image(right)
                if right.shape != left.shape:
                    raise ValueError("left and right images differ in shape")
            if not np.all(np.isfinite(nav.T_world_body)):
                raise ValueError("pose is not finite")
        except (ValueError, AttributeError, TypeError) as error:
            self.stats.skipped_corrupt += 1
            logger.warning("skipping frame: %s", error)
            return False
        if int(left.max()) - int(left.min()) < 3:
            self.stats.skipped_empty += 1
            logger.warning("skipping an empty (flat) frame at t_ns=%s", getattr(frame, "t_ns", "?"))
            return False
        return True

    def _camera(self, frame, nav: NavState) -> CameraView:
        cam = self.rig.cam0
        h, w = frame.image_left.shape[:2]
        sx, sy = w / cam.width_px, h / cam.height_px
        return CameraView(
            cam.fx_px * sx,
            cam.fy_px * sy,
            cam.cx_px * sx,
            cam.cy_px * sy,
            nav.T_world_body @ cam.T_body_cam,
            w,
            h,
        )

    # --------------------------------------------------------------------------------------- georeference
    def _depth(self, frame, camera: CameraView, box_xyxy: np.ndarray, mask) -> tuple[float, float] | None:
        """Stereo depth (m) of the specimen's pixels and its 1-sigma (m), or None."""
        if frame.image_right is None:
            return None
        measured = stereo_depth_at_box(
            frame.image_left, frame.image_right, box_xyxy, camera.fx_px, self.rig.baseline_m,
            self.config.max_disparity_px, mask,
        )  # fmt: skip
        if measured is None:
            return None
        depth, spread = measured
        if not math.isfinite(depth) or depth > self.config.max_depth_prior_m:
            return None
        # Depth error from the disparity error: sigma_z = z^2 / (f b) sigma_d.
        sigma_d = max(
            self.config.disparity_sigma_px, spread / math.sqrt(max(1.0, (box_xyxy[2] - box_xyxy[0]) / 2))
        )
        return depth, depth**2 / (camera.fx_px * self.rig.baseline_m) * sigma_d

    def _ray(
        self, frame, camera: CameraView, box_xyxy: np.ndarray, with_depth: bool = True
    ) -> RayObservation:
        """The world ray through the specimen's pixels in a box, with its stereo depth prior."""
        mask, corner = specimen_mask(frame.image_left, box_xyxy)
        u, v = specimen_centre_px(mask, corner)
        bearing_cam = np.array([(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px, 1.0])
        R = camera.T_world_cam[:3, :3]
        bearing = R @ (bearing_cam / np.linalg.norm(bearing_cam))
        size_px = max(box_xyxy[2] - box_xyxy[0], box_xyxy[3] - box_xyxy[1])
        # A box cut by the image edge holds part of the specimen: its centre is off by up to half a box.
        sigma_px = self.config.pixel_sigma_px + (
            0.5 * size_px if touches_edge(box_xyxy, camera.width_px, camera.height_px) else 0.05 * size_px
        )
        depth = self._depth(frame, camera, box_xyxy, mask) if with_depth else None
        return RayObservation(
            camera.T_world_cam[:3, 3].copy(),
            bearing,
            sigma_px / camera.fx_px,
            0.02,
            None if depth is None else depth[0],
            math.inf if depth is None else depth[1],
        )

    def georeference(self, frame, nav: NavState, box_xyxy: np.ndarray) -> Fix:
        """ENU position (m) and 1-sigma (m) of the thing in a box from this frame alone (stereo depth)."""
        camera = self._camera(frame, nav)
        ray = self._ray(frame, camera, box_xyxy)
        if ray.depth_m is None:
            return Fix(None, math.inf)
        sigma_lateral = ray.sigma_angle_rad * ray.depth_m
        return Fix(
            ray.centre_world_m + ray.depth_m * ray.bearing_world,
            float(math.sqrt(ray.sigma_depth_m**2 + sigma_lateral**2 + self._pose_sigma2(nav) + 0.05**2)),
        )

    @staticmethod
    def _pose_sigma2(nav: NavState) -> float:
        """Horizontal position variance of the pose estimate (m^2), 0 without a covariance."""
        if nav.covariance is not None and np.all(np.isfinite(nav.covariance[:2, :2])):
            return max(0.0, float(np.trace(nav.covariance[:2, :2])))
        return 0.0

    def _shared_covariance(self, nav: NavState, camera: CameraView, ind: Individual) -> np.ndarray:
        """The error all views of an individual share (m^2): the pose's position and heading errors, and
        where on the specimen's body its pixels' centre lies (the side facing the camera, what the colour
        mask keeps of it), a fraction ``body_sigma_fraction`` of its size."""
        covariance = np.zeros((3, 3))
        if nav.covariance is not None and np.all(np.isfinite(nav.covariance[:3, :3])):
            covariance += nav.covariance[:3, :3]
        if ind.estimate is None:
            return covariance
        offset = ind.estimate.position_world_m - nav.T_world_body[:3, 3]
        # A heading error moves the individual across the line of sight.
        across = np.array([-offset[1], offset[0], 0.0])
        covariance += np.outer(across, across) * self.config.heading_sigma_rad**2
        sizes_m = [
            max(v.box_xyxy[2] - v.box_xyxy[0], v.box_xyxy[3] - v.box_xyxy[1])
            / camera.fx_px
            * float(np.linalg.norm(ind.estimate.position_world_m - v.ray.centre_world_m))
            for v in ind.views[-10:]
            if v.ray is not None
        ]
        if sizes_m:
            covariance += np.eye(3) * (self.config.body_sigma_fraction * float(np.median(sizes_m))) ** 2
        return covariance

    # --------------------------------------------------------------------------------------------- stream
    def process(self, frame, nav: NavState) -> list[Record]:
        """Handles one frame (and the pose at its time); returns the records to send (new and updated)."""
        self.stats.frames += 1
        relabelled = self._follow_catalogue(int(getattr(frame, "t_ns", 0) or 0))
        if not self._usable(frame, nav):
            return relabelled
        try:
            detections = self.detector.detect_one(frame.image_left)
        except ValueError as error:
            self.stats.skipped_corrupt += 1
            logger.warning("skipping frame: %s", error)
            return relabelled
        start = time.perf_counter()
        records = self._track(frame, nav, detections, relabelled)
        self.stats.track_ms.append((time.perf_counter() - start) * 1e3)
        return records

    def _track(self, frame, nav: NavState, detections: Detections, relabelled: list[Record]) -> list[Record]:
        """Everything after the detector: rays, association, positions, photos, records."""
        records = list(relabelled)
        keep = (detections.scores >= self.config.min_score) & (
            np.minimum(
                detections.boxes_xyxy[:, 2] - detections.boxes_xyxy[:, 0],
                detections.boxes_xyxy[:, 3] - detections.boxes_xyxy[:, 1],
            )
            >= self.config.min_box_px
        )
        order = np.argsort(-detections.scores[keep])
        boxes, scores = detections.boxes_xyxy[keep][order], detections.scores[keep][order]
        embeddings, logits = detections.embeddings[keep][order], detections.logits[keep][order]
        self.stats.detections += len(scores)
        pose_ok = nav.status == NavStatus.OK
        if not pose_ok:
            self.stats.frames_pose_lost += 1
        camera = self._camera(frame, nav)
        with_depth = self.stats.frames % self.config.depth_every_n_frames == 0
        views = [
            View(
                int(frame.t_ns), boxes[i], float(scores[i]), embeddings[i], logits[i],
                self._ray(frame, camera, boxes[i], with_depth) if pose_ok else None,
            )
            for i in range(len(scores))
        ]  # fmt: skip
        seen, left = self.tracker.step(camera, views)
        t_ns = int(frame.t_ns)
        for ind in seen:
            view = ind.views[-1]
            photo = crop_photo(frame.image_left, view.box_xyxy, view.score, view.t_ns)
            if photo is not None and (self.config.burst_size or not ind.photos):
                ind.add_photo(photo, self.config.burst_size)
            ind.shared_covariance_m2 = self._shared_covariance(nav, camera, ind)
            if self.tracker.ready(ind):
                ind = self.tracker.confirm(ind)
            if ind.confirmed:
                records += self._report(ind, t_ns, final=False)
        for ind in left:
            if ind.confirmed:
                records += self._report(ind, t_ns, final=True)
        return records

    def flush(self) -> list[Record]:
        """Ends every track (end of the mission): confirms those that qualify, returns their last records."""
        records = []
        t_ns = max((ind.last_seen_t_ns for ind in self.tracker.individuals), default=0)
        for ind in list(self.tracker.individuals):
            if self.tracker.ready(ind):
                ind = self.tracker.confirm(ind)
            if ind.confirmed:
                records += self._report(ind, t_ns, final=True)
        return records

    def _follow_catalogue(self, t_ns: int) -> list[Record]:
        """Takes the catalogue's latest revision; updates for the reported individuals it relabels."""
        revision, checker = self._snapshot()
        if revision == self._revision:
            return []
        self._revision, self.checker = revision, checker
        records = []
        for ind in self.tracker.individuals:
            record = self.reports.relabel(ind, t_ns, revision)
            if record is not None:
                self.stats.updates += 1
                self.stats.relabelled += 1
                records.append(record)
        return records

    # --------------------------------------------------------------------------------------------- labels
    def _match(self, ind: Individual) -> CatalogueMatch:
        embedding = ind.embedding
        return self.checker.match(
            Detections(
                np.zeros((1, 4), np.float32), np.ones(1, np.float32), embedding[None], ind.mean_logits[None]
            )
        )[0]

    def _report(self, ind: Individual, t_ns: int, final: bool) -> list[Record]:
        """The individual's first record or an update, if one is due (counted)."""
        records = self.reports.records(ind, t_ns, final)
        for record in records:
            if isinstance(record, Sighting):
                self.stats.sightings += 1
            else:
                self.stats.updates += 1
        return records

    def _same_label(self, a: Individual, b: Individual) -> bool:
        """False only for two different catalogue species: a novelty score near its threshold flips between
        two tracks of one specimen, so novel and known may be one individual (appearance decides)."""
        ma, mb = self._match(a), self._match(b)
        return ma.novel or mb.novel or ma.species_id == mb.species_id

"""The Spotter: detector + catalogue check on the onboard frames, one georeferenced Sighting per organism.

For every stereo frame and the navigation state at its time, the Spotter detects specimens, measures each
one's depth by SGBM stereo matching on a strip around its box (OpenCV), puts it in the world (ENU, via the
camera pose on the body and ``NavState.T_world_body``) and associates it with a track: the nearest track
within a gate in the world or, without depth, the track whose last box overlaps it. A track keeps a burst
of its best crops while in view. When it has not been seen for ``max_missed_frames`` frames (or on
:meth:`Spotter.flush`) and was seen in at least ``min_hits`` frames, it becomes one
:class:`~detection.runtime.sighting.Sighting`: position (inverse-variance mean of its fixes, converted to
WGS84 with :class:`mapping.frames.LocalTangentPlane`), uncertainty in metres, species or novel from the mean
embedding, scores, model version and the JPEG crops.

The Spotter matches its own full-resolution strip around each box and does not use the obstacle mapper's
disparity of the frame: the mapper matches the whole frame at half resolution, tuned for obstacles, so its
disparity error in frame pixels, and with it the depth error at a given range, is about twice the strip's,
and specimens georeferenced from it land farther from the truth.

Bad frames (malformed or truncated images, frames of one flat colour, a pose that is not finite) are
skipped and counted in :attr:`Spotter.stats`; they never raise.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from detection.runtime.detector import SpeciesDetector
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.postprocess import Detections, box_iou
from detection.runtime.preprocess import check_image
from detection.runtime.sighting import Sighting
from mapping.calibration import StereoRig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState

logger = logging.getLogger(__name__)


class SpotterConfig(BaseModel):
    """Spotter settings (pixels, metres, frames)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_score: float = Field(0.4, ge=0.0, le=1.0)
    min_hits: int = Field(3, ge=1)
    max_missed_frames: int = Field(8, ge=1)
    gate_m: float = Field(2.0, gt=0.0)
    burst_size: int = Field(6, ge=0, le=30)
    thumbnail_px: int = Field(128, ge=16)
    max_range_m: float = Field(40.0, gt=0.0)
    disparity_sigma_px: float = Field(0.25, gt=0.0)
    max_disparity_px: int = Field(64, ge=16)
    use_ground_truth_depth: bool = False
    drone_id: str = "drone"


@dataclass(slots=True)
class SpotterStats:
    """Counters: frames seen, skipped as corrupt or empty, detections, sightings emitted."""

    frames: int = 0
    skipped_corrupt: int = 0
    skipped_empty: int = 0
    detections: int = 0
    sightings: int = 0


@dataclass(slots=True)
class Fix:
    """One georeferenced detection: ENU point (m) and its 1-sigma (m), or None without depth."""

    position_world_m: np.ndarray | None
    sigma_m: float


@dataclass(slots=True)
class Track:
    track_id: int
    box_xyxy: np.ndarray
    last_t_ns: int
    hits: int = 0
    missed: int = 0
    fixes: list[Fix] = field(default_factory=list)
    embeddings: list[np.ndarray] = field(default_factory=list)
    logits: list[np.ndarray] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    crops: list[tuple[float, int, bytes]] = field(default_factory=list)  # (quality, t_ns, jpeg)
    last_nav: NavState | None = None

    def position(self) -> tuple[np.ndarray | None, float]:
        """Inverse-variance mean of the fixes and its sigma (m)."""
        good = [f for f in self.fixes if f.position_world_m is not None]
        if not good:
            return None, math.inf
        w = np.array([1.0 / f.sigma_m**2 for f in good])
        p = (np.stack([f.position_world_m for f in good]) * w[:, None]).sum(0) / w.sum()
        return p, float(1.0 / math.sqrt(w.sum()))


def stereo_depth_at_box(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    box_xyxy: np.ndarray,
    fx_px: float,
    baseline_m: float,
    max_disparity_px: int = 64,
) -> tuple[float, float] | None:
    """Depth (m) of what fills the centre of a box, by SGBM on a strip around it; with its disparity spread.

    Returns (depth_m, disparity_mad_px), or None when too few pixels of the box centre get a disparity.
    """
    h, w = left_rgb.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box_xyxy)
    x0, x1, y0, y1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    num = int(math.ceil(max_disparity_px / 16) * 16)
    block = 5
    ya, yb = max(0, y0 - block), min(h, y1 + block)
    xa, xb = max(0, x0 - num - block), min(w, x1 + block)
    if xb - xa - num <= block // 2:
        # A box at the image's left edge: no column of it has ``num`` pixels of search range to its left
        # (SGBM refuses such a strip); without depth the track falls back to the others of its frames.
        return None
    grey = [
        cv2.cvtColor(np.ascontiguousarray(im[ya:yb, xa:xb]), cv2.COLOR_RGB2GRAY)
        for im in (left_rgb, right_rgb)
    ]
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        uniquenessRatio=5,
        disp12MaxDiff=1,
    )
    disparity = sgbm.compute(grey[0], grey[1]).astype(np.float32) / 16.0
    bw, bh = x1 - x0, y1 - y0
    inner = disparity[y0 - ya + bh // 4 : y1 - ya - bh // 4 + 1, x0 - xa + bw // 4 : x1 - xa - bw // 4 + 1]
    # Columns closer than ``num`` to the strip's left edge have no disparity: SGBM leaves them at -1.
    valid = inner[inner > 0.1]
    if len(valid) < 4:
        return None
    d = float(np.median(valid))
    mad = float(np.median(np.abs(valid - d)))
    return fx_px * baseline_m / d, mad


class Spotter:
    """Runs on the frame stream; see the module docstring.

    Args:
        detector: the loaded detector.
        checker: catalogue prototypes and thresholds.
        rig: the stereo calibration of the frames (cam0 = left, its ``T_body_cam``).
        home: the tangent plane whose ENU frame ``NavState`` poses are in.
        config: settings.
    """

    def __init__(
        self,
        detector: SpeciesDetector,
        checker: NoveltyChecker,
        rig: StereoRig,
        home: LocalTangentPlane,
        config: SpotterConfig | None = None,
    ) -> None:
        self.detector = detector
        self.checker = checker
        self.rig = rig
        self.home = home
        self.config = config or SpotterConfig()
        self.stats = SpotterStats()
        self.tracks: list[Track] = []
        self._next_id = 0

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

    # --------------------------------------------------------------------------------------- georeference
    def georeference(self, frame, nav: NavState, box_xyxy: np.ndarray) -> Fix:
        """ENU position (m) and 1-sigma (m) of the thing in a box, from stereo depth and the pose."""
        cam = self.rig.cam0
        sx = frame.image_left.shape[1] / cam.width_px
        sy = frame.image_left.shape[0] / cam.height_px
        fx, fy, cx, cy = cam.fx_px * sx, cam.fy_px * sy, cam.cx_px * sx, cam.cy_px * sy
        depth, spread = None, 0.0
        if self.config.use_ground_truth_depth and getattr(frame, "depth_left_m", None) is not None:
            x0, y0, x1, y1 = (int(v) for v in box_xyxy)
            patch = frame.depth_left_m[
                y0 + (y1 - y0) // 4 : y1 - (y1 - y0) // 4 + 1, x0 + (x1 - x0) // 4 : x1 - (x1 - x0) // 4 + 1
            ]
            patch = patch[np.isfinite(patch)]
            depth = float(np.median(patch)) if len(patch) else None
        elif frame.image_right is not None:
            measured = stereo_depth_at_box(
                frame.image_left,
                frame.image_right,
                box_xyxy,
                fx,
                self.rig.baseline_m,
                self.config.max_disparity_px,
            )
            if measured is not None:
                depth, spread = measured
        if depth is None or not math.isfinite(depth) or depth > self.config.max_range_m:
            return Fix(None, math.inf)
        u, v = (box_xyxy[0] + box_xyxy[2]) / 2, (box_xyxy[1] + box_xyxy[3]) / 2
        p_cam = depth * np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        T_world_cam = nav.T_world_body @ cam.T_body_cam
        p_world = T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]
        # Depth error from the disparity error (sigma_z = z^2 / (f b) sigma_d), the lateral error of the box
        # centre (a tenth of the box, at depth), and the pose's own position uncertainty.
        sigma_d = max(
            self.config.disparity_sigma_px, spread / math.sqrt(max(1.0, (box_xyxy[2] - box_xyxy[0]) / 2))
        )
        sigma_z = depth**2 / (fx * self.rig.baseline_m) * sigma_d
        sigma_lat = 0.1 * (box_xyxy[2] - box_xyxy[0]) * depth / fx
        sigma_pose = 0.0
        if nav.covariance is not None and np.all(np.isfinite(nav.covariance[:3, :3])):
            sigma_pose = math.sqrt(max(0.0, float(np.trace(nav.covariance[:2, :2]))))
        return Fix(p_world, float(math.sqrt(sigma_z**2 + sigma_lat**2 + sigma_pose**2 + 0.05**2)))

    # --------------------------------------------------------------------------------------------- stream
    def process(self, frame, nav: NavState) -> list[Sighting]:
        """Handles one frame (and the pose at its time); returns the sightings of tracks that ended."""
        self.stats.frames += 1
        if not self._usable(frame, nav):
            return []
        try:
            detections = self.detector.detect_one(frame.image_left)
        except ValueError as error:
            self.stats.skipped_corrupt += 1
            logger.warning("skipping frame: %s", error)
            return []
        keep = detections.scores >= self.config.min_score
        dets = Detections(
            detections.boxes_xyxy[keep],
            detections.scores[keep],
            detections.embeddings[keep],
            detections.logits[keep],
        )
        self.stats.detections += len(dets)
        fixes = [self.georeference(frame, nav, dets.boxes_xyxy[i]) for i in range(len(dets))]
        matched = set()
        for i in np.argsort(-dets.scores):
            track = self._associate(dets.boxes_xyxy[i], fixes[i], matched)
            if track is None:
                track = Track(self._next_id, dets.boxes_xyxy[i], frame.t_ns)
                self._next_id += 1
                self.tracks.append(track)
            matched.add(track.track_id)
            self._update(track, frame, nav, dets, int(i), fixes[i])
        ended = []
        for track in self.tracks:
            if track.track_id not in matched:
                track.missed += 1
                if track.missed > self.config.max_missed_frames:
                    ended.append(track)
        return self._finish(ended)

    def flush(self) -> list[Sighting]:
        """Ends every open track (end of the mission); returns their sightings."""
        return self._finish(list(self.tracks))

    def _associate(self, box: np.ndarray, fix: Fix, taken: set[int]) -> Track | None:
        best, best_cost = None, math.inf
        for track in self.tracks:
            if track.track_id in taken:
                continue
            position, sigma = track.position()
            if fix.position_world_m is not None and position is not None:
                distance = float(np.linalg.norm((fix.position_world_m - position)[:2]))
                gate = max(self.config.gate_m, 3.0 * math.hypot(sigma, fix.sigma_m))
                if distance < gate and distance < best_cost:
                    best, best_cost = track, distance
            elif track.missed <= 1 and (iou := float(box_iou(box, track.box_xyxy)[0, 0])) > 0.3:
                cost = 1.0 - iou
                if cost < best_cost:
                    best, best_cost = track, cost
        return best

    def _update(self, track: Track, frame, nav: NavState, dets: Detections, i: int, fix: Fix) -> None:
        track.hits += 1
        track.missed = 0
        track.box_xyxy = dets.boxes_xyxy[i]
        track.last_t_ns = int(frame.t_ns)
        track.last_nav = nav
        track.fixes.append(fix)
        track.embeddings.append(dets.embeddings[i])
        track.logits.append(dets.logits[i])
        track.scores.append(float(dets.scores[i]))
        if self.config.burst_size == 0 and track.crops:
            return
        image = frame.image_left
        x0, y0, x1, y1 = dets.boxes_xyxy[i]
        bw, bh = x1 - x0, y1 - y0
        h, w = image.shape[:2]
        cx0, cy0 = int(max(0, x0 - 0.25 * bw)), int(max(0, y0 - 0.25 * bh))
        cx1, cy1 = int(min(w, x1 + 0.25 * bw)) + 1, int(min(h, y1 + 0.25 * bh)) + 1
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            return
        touches_edge = x0 <= 1 or y0 <= 1 or x1 >= w - 2 or y1 >= h - 2
        quality = float(dets.scores[i]) * min(1.0, bw * bh / 48.0**2) * (0.3 if touches_edge else 1.0)
        ok, jpg = cv2.imencode(
            ".jpg", np.ascontiguousarray(image[cy0:cy1, cx0:cx1, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90]
        )
        if ok:
            track.crops.append((quality, int(frame.t_ns), jpg.tobytes()))
            track.crops.sort(key=lambda c: -c[0])
            del track.crops[max(1, self.config.burst_size) :]

    def _finish(self, ended: list[Track]) -> list[Sighting]:
        sightings = []
        for track in ended:
            self.tracks.remove(track)
            if track.hits < self.config.min_hits or not track.crops:
                continue
            sighting = self._sighting(track)
            if sighting is not None:
                sightings.append(sighting)
                self.stats.sightings += 1
        return sightings

    def _sighting(self, track: Track) -> Sighting | None:
        embedding = np.mean(track.embeddings, 0)
        embedding /= max(float(np.linalg.norm(embedding)), 1e-9)
        logits = np.mean(track.logits, 0)
        match = self.checker.match(
            Detections(np.zeros((1, 4), np.float32), np.ones(1, np.float32), embedding[None], logits[None])
        )[0]
        position, sigma = track.position()
        if position is None:
            # Degraded mode: no depth in any frame; report the drone's own position with a wide uncertainty.
            position, sigma = track.last_nav.T_world_body[:3, 3], self.config.max_range_m
        lat, lon, alt = self.home.to_wgs84(position)
        best = track.crops[0]
        thumb = cv2.imdecode(np.frombuffer(best[2], np.uint8), cv2.IMREAD_COLOR)
        scale = self.config.thumbnail_px / max(thumb.shape[:2])
        if scale < 1.0:
            thumb = cv2.resize(
                thumb,
                (max(1, round(thumb.shape[1] * scale)), max(1, round(thumb.shape[0] * scale))),
                interpolation=cv2.INTER_AREA,
            )
        thumbnail = cv2.imencode(".jpg", thumb, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
        scores = {
            "detector": float(np.mean(track.scores)),
            "species_probability": match.probability,
            "frames": float(track.hits),
        }
        scores.update({f"novelty_{k}": float(np.clip(v, -1e6, 1e6)) for k, v in match.scores.items()})
        try:
            return Sighting.create(
                t_ns=best[1],
                lat_deg=lat,
                lon_deg=lon,
                alt_m=alt,
                uncertainty_m=min(float(sigma), 1e5),
                novel=match.novel,
                species_id=match.species_id,
                thumbnail_jpeg=thumbnail,
                burst_jpeg=[c[2] for c in track.crops[: self.config.burst_size]],
                scores=scores,
                model_version=self.detector.version,
                drone_id=self.config.drone_id,
            )
        except ValueError as error:
            logger.error("dropping track %d: %s", track.track_id, error)
            return None

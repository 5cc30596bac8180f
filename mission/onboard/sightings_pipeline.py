"""The onboard sightings pipeline: the runner's detector hook runs the Spotter and queues its sightings.

:class:`SightingsPipeline` is a :data:`mission.onboard.runner.DetectorHook`: the runner calls it with every
stereo frame whose estimate is usable; every ``every_n_frames``-th frame goes to the
:class:`detection.runtime.spotter.Spotter`, and each sighting it emits (a track that left the view) is put in
the persistent :class:`mission.link.outbox.Outbox`, from which the link sends it.
:meth:`SightingsPipeline.finish` ends the open tracks at the end of the mission. The time spent in the hook is
counted (wall and CPU), so the report can say what detection costs per frame.

One sighting per organism per flight: the Spotter ends a track when its organism has been out of view for a
moment (a turn at a waypoint, a trunk in front, the return leg), and the next track of it would be a second
sighting. A sighting with the same label (species, or novel) as one already queued within ``merge_m``
(horizontal, ENU; 3 m by default: two sightings of one organism were seen 2.4 m apart) of it is a
re-sighting: counted, not sent. The price: a second organism of the same species within 3 m of a reported
one is not reported either; the reviewers still get the place and the species.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch

from detection.runtime.catalogue import Catalogue, SpeciesEntry
from detection.runtime.checkpoints import default_catalogue_path
from detection.runtime.detector import SpeciesDetector
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.sighting import Sighting
from detection.runtime.spotter import Spotter, SpotterConfig
from mapping.calibration import StereoRig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState, StereoFrame
from mission.link.outbox import Outbox, OutboxError

logger = logging.getLogger(__name__)


def load_spotter(
    rig: StereoRig,
    home: LocalTangentPlane,
    config: SpotterConfig | None = None,
    weights=None,
    catalogue_path=None,
    torch_threads: int | None = 1,
) -> tuple[Spotter, list[SpeciesEntry]]:
    """The Spotter with the shipped detector and catalogue (or the given files).

    ``torch_threads`` sets torch's (process-wide) intra-op thread count; None leaves it. One thread: in the
    flying process torch's second thread competes with the simulator's renderer and the estimator, and on a
    2-core machine that made each detector call 30 times slower (490 ms instead of 16 ms per 320 x 240
    frame) and the whole flight 12 times slower.

    Returns:
        (spotter, the catalogue species it knows: what a sighting that is not novel can be).

    Raises:
        FileNotFoundError: no catalogue file.
        ValueError: the catalogue has no embeddings for this detector version.
    """
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    detector = SpeciesDetector.load(weights)
    with Catalogue.open(catalogue_path or default_catalogue_path(), create=False) as catalogue:
        checker = NoveltyChecker.from_catalogue(catalogue, detector.version)
        entries = [e for e in catalogue.list_species() if e.species_id in set(checker.species_ids)]
    if not checker.species_ids:
        raise ValueError(f"the catalogue has no embeddings for detector {detector.version}: rebuild it")
    return Spotter(detector, checker, rig, home, config), entries


@dataclass
class PipelineStats:
    """Frames seen by the hook and given to the Spotter, sightings queued, time in the hook (s)."""

    frames_seen: int = 0
    frames_detected: int = 0
    sightings_queued: int = 0
    sightings_not_queued: int = 0
    resightings_dropped: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0  # process CPU while the hook ran (torch's worker threads included)


class SightingsPipeline:
    """Spotter -> Outbox, as the runner's detector hook.

    The Spotter matches its own full-resolution strip around each box for depth; the pipeline does not hand
    it the obstacle mapper's disparity of the frame, which is matched at half resolution and tuned for
    obstacles, and would georeference specimens worse.

    Args:
        spotter: the Spotter (its rig must match the frames).
        outbox: where sightings are queued for the link.
        every_n_frames: run the Spotter on every n-th usable frame (1: all); its track gates and
            ``max_missed_frames`` count the frames it is given.
        merge_m: a sighting labelled like a queued one within this distance (m) is a re-sighting.
    """

    def __init__(
        self, spotter: Spotter, outbox: Outbox, every_n_frames: int = 1, merge_m: float = 3.0
    ) -> None:
        if every_n_frames < 1:
            raise ValueError(f"every_n_frames must be >= 1, got {every_n_frames}")
        if not merge_m >= 0.0:
            raise ValueError(f"merge_m must be >= 0, got {merge_m}")
        self.spotter = spotter
        self.outbox = outbox
        self.every_n_frames = every_n_frames
        self.merge_m = merge_m
        self._queued_xy: list[tuple[str, np.ndarray]] = []  # (label, ENU xy) of the queued sightings
        self.sightings: list[Sighting] = []
        self.stats = PipelineStats()

    def __call__(self, frame: StereoFrame, state: NavState) -> None:
        self.stats.frames_seen += 1
        if (self.stats.frames_seen - 1) % self.every_n_frames:
            return
        wall, cpu = time.perf_counter(), time.process_time()
        self.stats.frames_detected += 1
        self._queue(self.spotter.process(frame, state))
        self.stats.wall_s += time.perf_counter() - wall
        self.stats.cpu_s += time.process_time() - cpu

    def finish(self) -> list[Sighting]:
        """Ends every open track and queues its sighting (end of the mission); returns all sightings."""
        self._queue(self.spotter.flush())
        return self.sightings

    def _label_xy(self, sighting: Sighting) -> tuple[str, np.ndarray]:
        m = sighting.metadata
        label = "novel" if m.novel else str(m.species_id)
        return label, self.spotter.home.to_enu(m.lat_deg, m.lon_deg, m.alt_m)[:2]

    def _queue(self, sightings: list[Sighting]) -> None:
        for sighting in sightings:
            label, xy = self._label_xy(sighting)
            if any(q == label and np.linalg.norm(p - xy) < self.merge_m for q, p in self._queued_xy):
                self.stats.resightings_dropped += 1
                logger.info("sighting %s re-sights a queued %s: not sent", sighting.sighting_id, label)
                continue
            try:
                self.outbox.put(sighting)
            except OutboxError as error:
                # The flight goes on; the report lists the sighting as not queued.
                logger.error("sighting %s not queued: %s", sighting.sighting_id, error)
                self.stats.sightings_not_queued += 1
                continue
            self.sightings.append(sighting)
            self._queued_xy.append((label, xy))
            self.stats.sightings_queued += 1
            kind = "possible new species" if sighting.novel else sighting.metadata.species_id
            logger.info("sighting %s queued: %s", sighting.sighting_id, kind)

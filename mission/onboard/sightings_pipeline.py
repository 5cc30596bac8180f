"""The onboard sightings pipeline: the runner's detector hook runs the Spotter and queues its records.

:class:`SightingsPipeline` is a :data:`mission.onboard.runner.DetectorHook`: the runner calls it with every
stereo frame whose estimate is usable; every ``every_n_frames``-th frame goes to the
:class:`detection.runtime.spotter.Spotter`, and each record it emits (an individual's first record when its
track is confirmed, an update when its position, photo or label improved) is put in the persistent
:class:`mission.link.outbox.Outbox`, from which the link sends it. :meth:`SightingsPipeline.finish` ends the
open tracks at the end of the mission. With a :class:`~mission.onboard.flight_track.FlightTrack` it also
queues the flight's own record (its area and estimated track) for the station's map. The time spent in the
hook is counted (wall and CPU), so the report can say what detection costs per frame. The pipeline keeps each
individual's latest state (its first record with its updates applied) for the flight's report.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass

import torch

from detection.runtime.catalogue import Catalogue, SpeciesEntry
from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.checkpoints import default_catalogue_path
from detection.runtime.detector import SpeciesDetector
from detection.runtime.sighting import Sighting, SightingMetadata, SightingUpdate, apply_update
from detection.runtime.spotter import Spotter, SpotterConfig
from mapping.calibration import StereoRig
from mapping.errors import DetectionError
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState, StereoFrame
from mission.link.outbox import Outbox, OutboxError
from mission.onboard.flight_track import FlightTrack

logger = logging.getLogger(__name__)

DETECT_TIMEOUT_S = 30.0  # the most the background Spotter may take on one frame


class DetectionTimeout(DetectionError, TimeoutError):
    """The background Spotter did not finish a frame in time."""


def load_spotter(
    rig: StereoRig,
    home: LocalTangentPlane,
    config: SpotterConfig | None = None,
    weights=None,
    catalogue_path=None,
    torch_threads: int | None = 1,
) -> tuple[Spotter, list[SpeciesEntry]]:
    """The Spotter with the shipped detector and catalogue (or the given files).

    The Spotter's catalogue is an :class:`OnboardCatalogue` (``spotter.catalogue``): hand it to the drone
    link, and the species the station confirms reach the Spotter during the flight.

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
        onboard = OnboardCatalogue.from_catalogue(catalogue, detector.version)
        species_ids = set(onboard.checker.species_ids)
        entries = [e for e in catalogue.list_species() if e.species_id in species_ids]
    if not species_ids:
        raise ValueError(f"the catalogue has no embeddings for detector {detector.version}: rebuild it")
    return Spotter(detector, onboard, rig, home, config), entries


@dataclass
class PipelineStats:
    """Frames seen by the hook and given to the Spotter, records queued, time in the hook (s)."""

    frames_seen: int = 0
    frames_detected: int = 0
    sightings_queued: int = 0
    updates_queued: int = 0
    sightings_not_queued: int = 0
    updates_not_queued: int = 0
    flight_records_queued: int = 0
    flight_records_not_queued: int = 0
    wall_s: float = 0.0  # in the Spotter
    cpu_s: float = 0.0  # CPU of the thread that ran the Spotter, while it did


class SightingsPipeline:
    """Spotter -> Outbox, as the runner's detector hook.

    Args:
        spotter: the Spotter (its rig must match the frames).
        outbox: where records are queued for the link.
        every_n_frames: run the Spotter on every n-th usable frame (1: all); its track gates and
            ``max_missed_frames`` count the frames it is given.
        flight: the flight's track, given every usable frame's estimate; its record is queued at once
            (the area), every ``flight_record_every_s`` of mission time and at :meth:`finish`.
        background: run the Spotter in a worker thread, one frame at a time, while the caller goes on (its
            network runs without the GIL); a frame's records reach the outbox at the next call or
            :meth:`finish`, in the synchronous order, so the outbox holds the same records either way.

    Raises (from a call or :meth:`finish`, with ``background``):
        DetectionTimeout: the Spotter took over :data:`DETECT_TIMEOUT_S` on a frame.
    """

    def __init__(
        self, spotter: Spotter, outbox: Outbox, every_n_frames: int = 1, flight: FlightTrack | None = None,
        flight_record_every_s: float = 60.0, background: bool = False,
    ) -> None:  # fmt: skip
        if every_n_frames < 1:
            raise ValueError(f"every_n_frames must be >= 1, got {every_n_frames}")
        self.spotter = spotter
        # One worker thread, one frame in it at a time: the next call (or finish) takes its records first.
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="spotter") if background else None
        self._pending: Future | None = None
        self.outbox = outbox
        self.flight = flight
        self.flight_record_every_s = flight_record_every_s
        self._flight_record_t_ns: int | None = None
        self.every_n_frames = every_n_frames
        self.latest: dict[str, SightingMetadata] = {}  # each queued individual's state with its updates
        self.queued: list[tuple[int, Sighting | SightingUpdate]] = []  # (mission t_ns, record), in order
        self.stats = PipelineStats()
        self._now_t_ns = 0
        if flight is not None:
            self._queue_flight(ended=False)

    def __call__(self, frame: StereoFrame, state: NavState) -> None:
        self._take_pending()
        self.stats.frames_seen += 1
        if self.flight is not None:
            self.flight.add(state)
            if self._flight_record_t_ns is None:
                self._flight_record_t_ns = int(frame.t_ns)
            elif (frame.t_ns - self._flight_record_t_ns) * 1e-9 >= self.flight_record_every_s:
                self._flight_record_t_ns = int(frame.t_ns)
                self._queue_flight(ended=False)
        if (self.stats.frames_seen - 1) % self.every_n_frames:
            return
        self.stats.frames_detected += 1
        if self._worker is None:
            self._take(self._detect(frame, state))
        else:
            self._pending = self._worker.submit(self._detect, frame, state)

    def _detect(self, frame: StereoFrame, state: NavState):
        wall, cpu = time.perf_counter(), time.thread_time()
        records = self.spotter.process(frame, state)
        return int(frame.t_ns), records, time.perf_counter() - wall, time.thread_time() - cpu

    def _take(self, detected) -> None:
        t_ns, records, wall_s, cpu_s = detected
        self._now_t_ns = t_ns
        self._queue(records)
        self.stats.wall_s += wall_s
        self.stats.cpu_s += cpu_s

    def _take_pending(self) -> None:
        """Queues the records of the frame in the worker (waiting for it up to ``DETECT_TIMEOUT_S``), so the
        outbox gets them in the order the synchronous pipeline would."""
        if self._pending is None:
            return
        pending, self._pending = self._pending, None
        try:
            detected = pending.result(timeout=DETECT_TIMEOUT_S)
        except FutureTimeout as error:
            raise DetectionTimeout(f"the Spotter took over {DETECT_TIMEOUT_S:g} s on one frame") from error
        self._take(detected)

    def finish(self) -> list[SightingMetadata]:
        """Ends every open track and queues its last records (end of the mission); returns the individuals'
        latest states, in the order they were first queued."""
        self._take_pending()
        if self._worker is not None:
            self._worker.shutdown()
            self._worker = None
        self._queue(self.spotter.flush())
        if self.flight is not None:
            self._queue_flight(ended=True)
        return list(self.latest.values())

    def _queue_flight(self, ended: bool) -> None:
        """Queues the flight's next record; a failure is logged and counted (the flight goes on)."""
        try:
            self.outbox.put(self.flight.record(ended))
            self.stats.flight_records_queued += 1
        except (OutboxError, ValueError) as error:
            logger.error("flight record not queued: %s", error)
            self.stats.flight_records_not_queued += 1

    def _queue(self, records: list[Sighting | SightingUpdate]) -> None:
        for record in records:
            is_update = isinstance(record, SightingUpdate)
            if is_update and record.sighting_id not in self.latest:
                # Its first record never made it into the outbox: the update would name an unknown individual.
                logger.error(
                    "update %s of unqueued individual %s: not sent", record.update_id, record.sighting_id
                )
                self.stats.updates_not_queued += 1
                continue
            try:
                self.outbox.put(record)
            except OutboxError as error:
                # The flight goes on; the report counts what was not queued.
                logger.error("record %s not queued: %s", record.link_id, error)
                if is_update:
                    self.stats.updates_not_queued += 1
                else:
                    self.stats.sightings_not_queued += 1
                continue
            self.queued.append((self._now_t_ns, record))
            if is_update:
                self.latest[record.sighting_id] = apply_update(self.latest[record.sighting_id], record)
                self.stats.updates_queued += 1
                continue
            self.latest[record.sighting_id] = record.metadata
            self.stats.sightings_queued += 1
            kind = "possible new species" if record.novel else record.metadata.species_id
            logger.info("individual %s queued: %s", record.sighting_id, kind)

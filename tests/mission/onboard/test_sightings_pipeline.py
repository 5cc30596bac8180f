"""The onboard pipeline (Spotter -> outbox, one sighting per organism) and the report's truth check."""

from __future__ import annotations

import numpy as np
import pytest

from detection.runtime.sighting import FlightRecord, Sighting, parse_record
from mission.link.outbox import Outbox
from mission.onboard.flight_track import FlightTrack
from mission.onboard.sightings_pipeline import SightingsPipeline
from mission.simulated.sightings_report import markdown_lines, summarise_sightings
from sim.world import WorldObject
from tests.detection.runtime.test_spotter import DUCK, HOME, NOVEL, frame, make_spotter, nav, pixel_of


def _fly(pipeline: SightingsPipeline, frames: range, visible) -> None:
    """The drone faces east and flies north at 1 m/s; at frame t it sees the specimens ``visible(t)``."""
    for t in frames:
        state = nav(t, y_m=-3.0 + 0.1 * t)
        squares = [((255, 0, 0), *pixel_of(DUCK, state))] if "duck" in visible(t) else []
        squares += [((0, 0, 255), *pixel_of(NOVEL, state))] if "novel" in visible(t) else []
        pipeline(frame(t, squares), state)


def test_one_individual_per_organism_its_updates_and_every_nth_frame(tmp_path):
    outbox = Outbox(tmp_path / "outbox.db")
    pipeline = SightingsPipeline(make_spotter(), outbox)
    # The duck, out of view for 12 frames, then in view again beside a novel animal.
    _fly(pipeline, range(72), lambda t: {"duck"} if t < 30 else set() if t < 42 else {"duck", "novel"})
    individuals = pipeline.finish()
    assert pipeline.stats.sightings_queued == 2 and pipeline.stats.updates_queued >= 1
    assert [s.novel for s in individuals] == [False, True]
    assert outbox.sighting_count() == 2 + pipeline.stats.updates_queued  # the outbox counts every record
    duck = individuals[0]
    assert duck.revision >= 1  # its latest state has its updates applied
    queued_t_ns = {r.link_id: t for t, r in pipeline.queued}
    assert duck.observations == 60 and queued_t_ns[duck.sighting_id] < 30 * 100_000_000
    assert pipeline.stats.frames_seen == pipeline.stats.frames_detected == 72
    outbox.close()

    outbox = Outbox(tmp_path / "outbox2.db")
    every_third = SightingsPipeline(make_spotter(), outbox, every_n_frames=3)
    _fly(every_third, range(90), lambda t: {"duck"} if t < 60 else set())
    every_third.finish()
    assert every_third.stats.frames_detected == 30 and every_third.stats.frames_seen == 90
    assert every_third.stats.sightings_queued == 1
    outbox.close()


def test_the_flight_record_goes_at_take_off_as_it_flies_and_at_the_end(tmp_path):
    area = np.array([[0.0, -5.0], [20.0, -5.0], [20.0, 10.0], [0.0, 10.0]])
    flight = FlightTrack(HOME, area, "drone", spacing_m=0.5)
    with Outbox(tmp_path / "outbox.db") as outbox:
        pipeline = SightingsPipeline(make_spotter(), outbox, flight=flight, flight_record_every_s=3.0)
        _fly(pipeline, range(72), lambda t: set())  # 7.1 s at 1 m/s north
        pipeline.finish()
        refs = [ref for ref in outbox.pending(limit=100) if ref.part_index == 0]
        records = [parse_record(outbox.read_part(ref.sighting_id, 0)) for ref in refs]
    flights = sorted((r for r in records if isinstance(r, FlightRecord)), key=lambda r: r.revision)
    # Take-off, 3 s, 6 s, the end: the last with the whole track (0.5 m apart over 7.1 m) and its end time.
    assert [r.revision for r in flights] == [0, 1, 2, 3] and pipeline.stats.flight_records_queued == 4
    assert flights[0].track_latlon_deg == [] and flights[0].area_latlon_deg == flights[-1].area_latlon_deg
    assert flights[-1].ended_utc is not None and all(r.ended_utc is None for r in flights[:-1])
    assert 14 <= len(flights[-1].track_latlon_deg) <= 15 and {r.flight_id for r in flights} == {
        flight.flight_id
    }


def test_bad_settings_are_refused(tmp_path):
    with Outbox(tmp_path / "outbox.db") as outbox:
        with pytest.raises(ValueError, match="every_n_frames"):
            SightingsPipeline(make_spotter(), outbox, every_n_frames=0)


def _sighting_at(east_m: float, north_m: float, species: str | None, novel: bool) -> Sighting:
    lat, lon, alt = HOME.to_wgs84(np.array([east_m, north_m, 0.5]))
    jpeg = bytes.fromhex("ffd8ffe000104a464946") + bytes(16) + bytes.fromhex("ffd9")
    return Sighting.create(
        t_ns=5_000_000_000, lat_deg=lat, lon_deg=lon, alt_m=alt, uncertainty_m=0.3, novel=novel,
        thumbnail_jpeg=jpeg, species_id=species,
    )  # fmt: skip


def _specimen(species: str, east_m: float, north_m: float) -> WorldObject:
    return WorldObject(-1, "specimen", species, np.array([east_m, north_m, 0.0]), 0.3, 1.0)


def test_georeference_errors_against_the_truth():
    specimens = [
        _specimen("sim:duck", 10.0, 0.0),
        _specimen("sim:cat", 10.5, 0.0),
        _specimen("shared:fish", 0, 9),
    ]
    duck = _sighting_at(10.4, 0.3, "sim:duck", novel=False)  # nearest specimen is the cat, 0.3 m away
    fish = _sighting_at(1.0, 9.0, "sim:cat", novel=True)  # novel: measured against non-catalogue species
    ghost = _sighting_at(-20.0, -20.0, "sim:teddy", novel=False)  # no teddy in the world
    summary = summarise_sightings(
        [duck.metadata, fish.metadata, ghost.metadata],
        [duck.sighting_id, fish.sighting_id],
        specimens,
        HOME,
        {"sim:duck", "sim:cat", "sim:teddy"},
        undelivered=[ghost.sighting_id],
        pending_parts=2,
    )
    rows = {r.sighting_id: r for r in summary.items}
    assert rows[duck.sighting_id].georef_error_m == pytest.approx(0.5, abs=1e-3)
    assert rows[duck.sighting_id].nearest_species == "sim:cat"
    assert rows[duck.sighting_id].nearest_distance_m == pytest.approx(np.hypot(0.1, 0.3), abs=1e-3)
    assert rows[fish.sighting_id].georef_error_m == pytest.approx(1.0, abs=1e-3)
    assert rows[ghost.sighting_id].georef_error_m is None and not rows[ghost.sighting_id].delivered
    assert (summary.count, summary.novel, summary.known, summary.delivered) == (3, 1, 2, 2)
    assert summary.by_species == {"novel": 1, "sim:duck": 1, "sim:teddy": 1}
    assert summary.georef_error_median_m == pytest.approx(0.75, abs=1e-3)
    # From the specimens: all three have a sighting within 3 m; the cat has none labelled cat.
    assert (summary.specimens_sighted, summary.specimens_labelled, summary.near_a_specimen) == (3, 2, 2)
    assert summary.specimen_error_median_m == pytest.approx(0.5, abs=1e-3)
    cat = summary.specimens[1]
    assert (
        cat["nearest_sighting_m"] == pytest.approx(np.hypot(0.1, 0.3))
        and cat["nearest_correct_sighting_m"] is None
    )
    text = "\n".join(markdown_lines(summary))
    assert "delivered to the station: **2 of 3**" in text and "still undelivered: 1 (2 parts)" in text
    assert all(s.sighting_id[:8] in text for s in (duck, fish, ghost))
    assert "--no-station" in "\n".join(markdown_lines(None))


def _records(pipeline: SightingsPipeline, outbox: Outbox) -> list[tuple]:
    """What the pipeline queued, in the outbox's order, without the records' random ids."""
    refs = [ref for ref in outbox.pending(limit=1000) if ref.part_index == 0]
    parsed = [parse_record(outbox.read_part(ref.sighting_id, 0)) for ref in refs]
    return [(type(r).__name__, getattr(r, "revision", None)) for r in parsed] + [
        (t_ns, type(r).__name__) for t_ns, r in pipeline.queued
    ]


def test_the_background_spotter_queues_what_the_synchronous_one_does(tmp_path):
    area = np.array([[0.0, -5.0], [20.0, -5.0], [20.0, 10.0], [0.0, 10.0]])
    queued = []
    for background in (False, True):
        with Outbox(tmp_path / f"outbox_{background}.db") as outbox:
            flight = FlightTrack(HOME, area, "drone", spacing_m=0.5)
            pipeline = SightingsPipeline(
                make_spotter(), outbox, flight=flight, flight_record_every_s=2.0, background=background
            )
            _fly(
                pipeline, range(72), lambda t: {"duck"} if t < 30 else set() if t < 42 else {"duck", "novel"}
            )
            individuals = pipeline.finish()
            queued.append(
                (_records(pipeline, outbox), [s.novel for s in individuals], pipeline.stats.frames_detected)
            )
    assert queued[0] == queued[1]
    assert len(queued[0][0]) > 8 and queued[0][1] == [False, True]


def test_a_spotter_that_hangs_is_reported_not_waited_for(tmp_path, monkeypatch):
    import time

    from mission.onboard import sightings_pipeline

    monkeypatch.setattr(sightings_pipeline, "DETECT_TIMEOUT_S", 0.2)
    spotter = make_spotter()
    slow = spotter.process
    spotter.process = lambda frame, nav: (time.sleep(1.0), slow(frame, nav))[1]
    with Outbox(tmp_path / "outbox.db") as outbox:
        pipeline = SightingsPipeline(spotter, outbox, background=True)
        _fly(pipeline, range(1), lambda t: set())
        start = time.perf_counter()
        with pytest.raises(sightings_pipeline.DetectionTimeout, match="over 0.2 s on one frame"):
            _fly(pipeline, range(1, 2), lambda t: set())
        assert time.perf_counter() - start < 0.8

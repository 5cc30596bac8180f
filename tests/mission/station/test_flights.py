"""Flights at the station: the newest revision of each flight wins, its individuals name it, and each photo
carries the detector's box."""

from __future__ import annotations

import numpy as np

from detection.runtime.sighting import Sighting, SightingUpdate
from mapping.messages import NavState
from mission.link.packet import STATUS_OK, STATUS_REJECTED
from mission.onboard.flight_track import FlightTrack
from mission.station.store import StationStore
from tests.mission.link.fixtures import small_jpeg
from tests.mission.station._records import ORIGIN, PLANE, enu, send, sighting
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL

AREA_ENU_M = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]])


def _state(east_m: float, north_m: float) -> NavState:
    pose = np.eye(4)
    pose[:3, 3] = (east_m, north_m, 3.0)
    return NavState(t_ns=0, T_world_body=pose, velocity_world_mps=np.zeros(3))


def _flown(track: FlightTrack, points) -> None:
    for east_m, north_m in points:
        track.add(_state(east_m, north_m))


def test_flight_track_keeps_its_shape_within_its_point_limit():
    track = FlightTrack(PLANE, AREA_ENU_M, "drone-1", spacing_m=2.0, max_points=50)
    first = track.record()
    assert first.revision == 0 and first.track_latlon_deg == [] and first.ended_utc is None
    # The area's corners come back to their ENU positions within a centimetre.
    corners = [PLANE.to_enu(lat, lon, ORIGIN[2])[:2] for lat, lon in first.area_latlon_deg]
    assert np.allclose(corners, AREA_ENU_M, atol=0.01)
    # A 400 m lawnmower line at 0.1 m steps: 200 points at 2 m, halved until 50 fit.
    _flown(track, [(0.1 * i, 0.0) for i in range(4001)] + [(float("nan"), 1.0)])
    last = track.record(ended=True)
    east = [PLANE.to_enu(lat, lon, ORIGIN[2])[0] for lat, lon in last.track_latlon_deg]
    assert last.revision == 1 and last.ended_utc is not None and 25 <= len(east) <= 50
    assert east[0] < 0.5 and east[-1] > 390.0 and np.all(np.diff(east) >= track.spacing_m / 2 - 0.01)


def test_newest_flight_revision_wins_in_any_order_and_individuals_name_their_flight(station_db):  # noqa: F811
    rng = np.random.default_rng(3)
    track = FlightTrack(PLANE, AREA_ENU_M, "drone-1")
    start = track.record()
    _flown(track, [(float(e), 5.0) for e in range(0, 40, 2)])
    end = track.record(ended=True)
    with StationStore(station_db) as store:
        assert send(store, end) == [STATUS_OK]
        assert send(store, start) == [STATUS_OK]  # late and older: kept out, acknowledged
        assert send(store, end) == [STATUS_OK]  # again: idempotent
        (flight,) = store.flights()
        assert flight["flight_id"] == track.flight_id and flight["revision"] == 1
        assert flight["ended_utc"] == end.ended_utc and len(flight["track_latlon_deg"]) == 20
        assert store.get_flight(track.flight_id) == flight and store.get_flight(start.record_id) is None
        # Another drone cannot take the flight over.
        stolen = end.model_copy(update={"drone_id": "drone-2", "record_id": start.record_id[:-1] + "0",
                                        "revision": 5})  # fmt: skip
        assert send(store, stolen) == [STATUS_REJECTED]
        assert store.get_flight(track.flight_id)["drone_id"] == "drone-1"

        base = sighting(rng, east_m=10.0, north_m=5.0)
        seen = Sighting.create(
            **{k: v for k, v in base.metadata.model_dump().items()
               if k not in ("record", "sighting_id", "time_utc", "image_sha256", "image_sizes", "image_boxes",
                            "flight_id")},
            thumbnail_jpeg=base.thumbnail_jpeg, burst_jpeg=base.burst_jpeg,
            image_boxes=[[0.2, 0.2, 0.8, 0.8], [0.25, 0.1, 0.75, 0.9]], flight_id=track.flight_id,
        )  # fmt: skip
        photo = small_jpeg(rng, 32)
        better = SightingUpdate.create(
            sighting_id=seen.sighting_id, drone_id="drone-1", revision=1, t_ns=2, last_seen_t_ns=2,
            observations=2, lat_deg=seen.metadata.lat_deg, lon_deg=seen.metadata.lon_deg,
            alt_m=ORIGIN[2], uncertainty_m=1.0, species_id="sp-1", novel=False, photo_jpeg=photo,
            photo_box=[0.1, 0.2, 0.9, 0.8],
        )  # fmt: skip
        send(store, seen, better)
        (row,) = store.list_sightings(None)
        assert row["flight_id"] == track.flight_id and np.allclose(enu(row), [10.0, 5.0], atol=0.01)
        got = store.get_sighting(seen.sighting_id)
        assert [p["box"] for p in got["all_photos"]] == [
            [0.2, 0.2, 0.8, 0.8], [0.25, 0.1, 0.75, 0.9], [0.1, 0.2, 0.9, 0.8],
        ]  # fmt: skip

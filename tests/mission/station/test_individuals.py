"""Individuals at the station: updates applied by revision (any order, repeats, before their sighting),
reviewers' decisions kept, update photos checked, and one animal of several drones merged into one."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mission.link.packet import STATUS_OK, STATUS_REJECTED
from mission.station import fusion
from mission.station.store import StationStore
from tests.mission.link.fixtures import small_jpeg
from tests.mission.station._records import chunks, enu, send, sighting, unit, update
from tests.mission.station.test_station_postgres import pg_cluster_fixture, station_db  # noqa: F401 - fixtures


def test_updates_apply_by_revision_in_any_order_and_before_their_sighting(station_db):  # noqa: F811
    rng = np.random.default_rng(1)
    with StationStore(station_db) as store:
        first = sighting(rng, east_m=0.0)
        u1, u2 = update(first, 1, east_m=1.0), update(first, 2, east_m=2.0, species_id="sp-2")
        photo = small_jpeg(rng, 24)
        u3 = update(first, 3, east_m=3.0, radius_m=1.0, photo=photo)
        assert send(store, u2) == [STATUS_OK], "an update before its sighting is kept"
        assert store.list_sightings(None) == [], "and makes no individual of its own"
        send(store, first)
        row = store.get_sighting(first.sighting_id)
        assert row["revision"] == 2 and row["species_id"] == "sp-2", "applied when the sighting arrived"
        assert enu(row) == pytest.approx([2.0, 0.0], abs=1e-3)
        send(store, u1)  # older: changes nothing
        send(store, u2)  # repeated: changes nothing, stored once
        assert store.get_sighting(first.sighting_id) == row
        assert store.part_status(u2.update_id, 0) == STATUS_OK
        send(store, u3)
        send(store, u3)
        row = store.get_sighting(first.sighting_id)
        assert (row["revision"], row["species_id"], row["observations"]) == (3, "sp-1", 4)
        assert row["last_seen_t_ns"] == u3.last_seen_t_ns and row["uncertainty_m"] == 1.0
        assert enu(row) == pytest.approx([3.0, 0.0], abs=1e-3)
        assert store.conn.one("SELECT count(*) FROM updates")[0] == 3
        assert store.conn.one("SELECT count(*) FROM sightings")[0] == 1, "one individual, never two"
        # Its photos: its own, then the update's (served by the update's id, as the web page links it).
        assert [(p["link_id"], p["part_index"]) for p in row["photos"]] == [
            (first.sighting_id, 1), (first.sighting_id, 2), (u3.update_id, 1)
        ]  # fmt: skip
        assert row["images"] == [1, 2]
        assert store.get_image(u3.update_id, 1) == photo
        rows = store.image_rows([first.sighting_id])
        assert [(r[1], r[2]) for r in rows][-1] == (u3.update_id, 1) and rows[-1][3] == photo
        assert store.counts()["pending"] == 1 and store.counts()["rejected_parts"] == 0


def test_a_decision_is_never_overwritten_by_an_update(station_db):  # noqa: F811
    rng = np.random.default_rng(2)
    with StationStore(station_db) as store:
        store.add_species("sp-1", "Gentiana lutea")
        first = sighting(rng)
        send(store, first)
        store.decide(first.sighting_id, "assign", "ana", species_id="sp-1")
        send(store, update(first, 1, east_m=1.5, species_id="sp-3"))
        row = store.get_sighting(first.sighting_id)
        assert (row["status"], row["decided_species_id"], row["scientific_name"]) == (
            "assigned", "sp-1", "Gentiana lutea"
        ), "the reviewer's decision stays"  # fmt: skip
        assert row["species_id"] == "sp-3" and row["revision"] == 1, "the update's label: the drone's guess"
        assert enu(row) == pytest.approx([1.5, 0.0], abs=1e-3), "its position is still refined"
        assert store.list_sightings("pending") == []


def test_update_photo_must_match_its_digest_and_drone(station_db):  # noqa: F811
    rng = np.random.default_rng(3)
    with StationStore(station_db) as store:
        first = sighting(rng)
        send(store, first)
        good = update(first, 1, photo=small_jpeg(rng, 24))
        wrong = small_jpeg(rng, 20)
        # The photo after its update: checked on arrival.
        send(store, good, parts=[0])
        bad = [c for c in chunks(good, [1])]
        bad[0] = type(bad[0])(good.update_id, 1, len(wrong), 0, wrong)
        assert [r.status for r in store.add_chunks(bad)] == [STATUS_REJECTED]
        assert store.get_image(good.update_id, 1) is None
        # The photo before its update: removed and rejected when the update says otherwise.
        early = update(first, 2, photo=small_jpeg(rng, 24))
        store.add_chunks([type(bad[0])(early.update_id, 1, len(wrong), 0, wrong)])
        send(store, early, parts=[0])
        assert store.get_image(early.update_id, 1) is None
        assert store.part_status(early.update_id, 1) == STATUS_REJECTED
        # An update from another drone for this individual is refused, and changes nothing.
        foreign = update(first, 9, east_m=50.0, drone_id="drone-9")
        assert send(store, foreign, parts=[0]) == [STATUS_REJECTED]
        row = store.get_sighting(first.sighting_id)
        assert row["revision"] == 2 and [p["source"] for p in row["photos"]] == ["sighting", "sighting"]
        assert store.counts()["rejected_parts"] == 3


def _merged(store, sighting_id) -> str | None:
    return store.get_sighting(sighting_id)["merged_into"]


def test_cross_drone_merge_within_the_gate_only(station_db):  # noqa: F811
    rng = np.random.default_rng(4)
    with StationStore(station_db) as store:
        a = sighting(rng, "drone-1", 0.0, 0.0, radius_m=3.0, embedding=unit(1, 0.1))
        b = sighting(rng, "drone-2", 2.0, 1.0, radius_m=3.0, embedding=unit(1, 0.2))
        send(store, a, b)
        assert _merged(store, b.sighting_id) == a.sighting_id
        far = sighting(rng, "drone-3", 12.0, 0.0, radius_m=3.0)  # 12 m > sqrt(3^2 + r_fused^2)
        other_species = sighting(rng, "drone-3", 0.5, 0.0, species_id="sp-2")
        novel = sighting(rng, "drone-3", 0.5, 0.0, species_id=None)
        same_drone = sighting(rng, "drone-1", 0.5, 0.0, embedding=unit(1, 0.1))
        unlike = sighting(rng, "drone-4", 0.5, 0.0, embedding=unit(0, 1))  # cosine 0.1 < 0.7
        send(store, far, other_species, novel, same_drone, unlike)
        for record in (far, other_species, novel, same_drone, unlike):
            assert _merged(store, record.sighting_id) is None, record.metadata.drone_id
        novel_too = sighting(rng, "drone-5", 0.7, 0.0, species_id=None)  # both novel: merged
        send(store, novel_too)
        assert _merged(store, novel_too.sighting_id) == novel.sighting_id
        pending = {s["sighting_id"] for s in store.list_sightings("pending")}
        assert a.sighting_id in pending and b.sighting_id not in pending, "merged: out of the review queue"
        assert {s["sighting_id"] for s in store.list_sightings("merged")} == {
            b.sighting_id,
            novel_too.sighting_id,
        }
        counts = store.counts()
        assert counts["merged"] == 2 and counts["pending"] == 6
        survivor = store.get_sighting(a.sighting_id)
        assert [m["sighting_id"] for m in survivor["members"]] == [b.sighting_id]
        assert {p["link_id"] for p in survivor["all_photos"]} == {a.sighting_id, b.sighting_id}
        assert {r[1] for r in store.image_rows([a.sighting_id])} == {a.sighting_id, b.sighting_id}
        with pytest.raises(ValueError, match="merged into"):
            store.decide(b.sighting_id, "reject", "ana")


def test_fused_position_lies_between_shrinks_and_follows_updates(station_db):  # noqa: F811
    rng = np.random.default_rng(5)
    with StationStore(station_db) as store:
        a = sighting(rng, "drone-1", 0.0, 0.0, radius_m=4.0)
        b = sighting(rng, "drone-2", 3.0, 0.0, radius_m=2.0, covariance_en_m2=[0.6, 0.0, 0.6])
        send(store, a, b)
        fused = store.get_sighting(a.sighting_id)
        east, north = enu(fused)
        assert 0.0 < east < 3.0 and abs(north) < 1e-3, "between the two, on the line joining them"
        assert east > 1.5, "nearer the more certain report"
        assert fused["uncertainty_m"] < min(2.0, 4.0), "the fused radius is smaller than either"
        member = store.get_sighting(b.sighting_id)
        assert enu(member) == pytest.approx([3.0, 0.0], abs=1e-3), "a merged one keeps its own position"
        # An update to the merged individual moves the survivor's fused position with it.
        send(store, update(b, 1, east_m=1.0, north_m=1.0, radius_m=1.0))
        moved = store.get_sighting(a.sighting_id)
        expected = fusion.fuse([
            {"lat_deg": a.metadata.lat_deg, "lon_deg": a.metadata.lon_deg, "alt_m": a.metadata.alt_m,
             "uncertainty_m": 4.0},
            {key: store.get_sighting(b.sighting_id)[key] for key in fusion_keys()},
        ])  # fmt: skip
        assert (moved["lat_deg"], moved["lon_deg"]) == pytest.approx(
            (expected["lat_deg"], expected["lon_deg"])
        )
        assert moved["uncertainty_m"] == pytest.approx(expected["uncertainty_m"])
        assert moved["covariance_en_m2"] == pytest.approx(expected["covariance_en_m2"])


def fusion_keys() -> tuple[str, ...]:
    return ("lat_deg", "lon_deg", "alt_m", "uncertainty_m", "covariance_en_m2")


def test_fusion_of_two_equal_circles_is_the_midpoint_with_radius_over_sqrt2():
    a = {"lat_deg": 46.5, "lon_deg": 7.9, "alt_m": 1000.0, "uncertainty_m": 5.0}
    plane_b = fusion.LocalTangentPlane(46.5, 7.9, 1000.0).to_wgs84(np.array([4.0, 0.0, 2.0]))
    b = {"lat_deg": plane_b[0], "lon_deg": plane_b[1], "alt_m": plane_b[2], "uncertainty_m": 5.0}
    fused = fusion.fuse([a, b])
    assert fusion.distance_m(a, fused) == pytest.approx(2.0, abs=1e-3)  # on the ellipsoid, not 1 km up
    assert fusion.distance_m(b, fused) == pytest.approx(2.0, abs=1e-3)
    assert fused["uncertainty_m"] == pytest.approx(5.0 / np.sqrt(2), rel=1e-4)
    assert fused["alt_m"] == pytest.approx(1001.0, abs=1e-3)
    assert (
        fusion.gate_m(a, b) == pytest.approx(np.hypot(5, 5))
        and fusion.gate_m({"uncertainty_m": 0}, {"uncertainty_m": 0}) == 2.0
    )


def test_two_stations_on_one_postgres_merge_each_pair_once(pg_cluster_fixture):  # noqa: F811
    """Two station processes' stores ingest the two drones' reports of 12 animals at once: each animal ends
    as one pending individual and one merged into it, whichever station took which."""
    dsn = pg_cluster_fixture.create_database()
    rng = np.random.default_rng(6)
    pairs = [
        (sighting(rng, "drone-1", 30.0 * i, 0.0), sighting(rng, "drone-2", 30.0 * i + 0.5, 0.0))
        for i in range(12)
    ]
    stores = [StationStore(dsn), StationStore(dsn)]
    errors: list = []

    def ingest(store, records):
        try:
            for record in records:
                send(store, record)
        except Exception as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [
        threading.Thread(target=ingest, args=(stores[d], [pair[d] for pair in pairs])) for d in range(2)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    try:
        assert not errors, errors
        for first, second in pairs:
            states = {_merged(stores[0], first.sighting_id), _merged(stores[0], second.sighting_id)}
            assert states in ({None, first.sighting_id}, {None, second.sighting_id}), states
        assert stores[1].counts()["pending"] == 12 and stores[1].counts()["merged"] == 12
    finally:
        for store in stores:
            store.close()

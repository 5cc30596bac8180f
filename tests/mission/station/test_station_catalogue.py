"""The station's catalogue as the fleet's truth: revisions, changes with prototypes, reviewers teaching it,
the shipped catalogue seeded once, a confirmed species reaching a drone over the link, and a version-1
station database migrated with its rows intact."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from detection.runtime.catalogue import Catalogue
from detection.runtime.checkpoints import default_catalogue_path
from mission.link.catalogue_sync import CatalogueChange, CatalogueSource
from mission.link.lossy_channel import run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from mission.station.database import open_database
from mission.station.service import Station
from mission.station.store import SCHEMA_VERSION, StationStore
from tests.mission.link.catalogue_fixtures import MODEL as LINK_MODEL
from tests.mission.link.catalogue_fixtures import onboard
from tests.mission.link.catalogue_fixtures import unit as unit_vector
from tests.mission.link.test_link import KEY as LINK_KEY
from tests.mission.link.test_link import _channels
from tests.mission.station._records import MODEL, send, sighting, unit, update
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL


def _valid(change: CatalogueChange) -> None:
    assert change.revision >= 1 and change.species_id and change.scientific_name
    if change.prototype is not None:
        assert change.prototype.dtype == np.float32 and np.linalg.norm(change.prototype) == pytest.approx(1.0)


def test_revisions_and_changes_follow_the_reviewers(station_db):  # noqa: F811
    rng = np.random.default_rng(11)
    with StationStore(station_db) as store:
        source: CatalogueSource = store
        assert source.catalogue_revision() == 0 and source.catalogue_changes(0, MODEL) == []
        assert store.add_species("sp-1", "Gentiana lutea", "great yellow gentian") == 1
        assert store.add_species("sp-1", "Gentiana lutea", "great yellow gentian") == 1, (
            "no change, no revision"
        )
        new_one = sighting(rng, species_id=None, embedding=unit(3, 4))
        known = sighting(rng, "drone-2", east_m=500.0, embedding=unit(1, 0, 1))
        send(store, new_one, known)
        send(store, update(known, 1, east_m=500.0, embedding=unit(0, 1)))  # its latest embedding counts
        store.decide(
            new_one.sighting_id, "confirm_new", "ana", species_id="new-a", scientific_name="Saxifraga sp. A"
        )
        assert source.catalogue_revision() == 2
        [change] = source.catalogue_changes(1, MODEL)
        assert (change.revision, change.species_id, change.scientific_name, change.removed) == (
            2, "new-a", "Saxifraga sp. A", False
        )  # fmt: skip
        assert change.prototype == pytest.approx(np.array(unit(3, 4), np.float32), abs=1e-6)
        assert source.catalogue_changes(1, "another-detector")[0].prototype is None, "names only"
        store.decide(known.sighting_id, "assign", "ana", species_id="sp-1")
        assert source.catalogue_revision() == 3
        changes = source.catalogue_changes(0, MODEL)
        assert [(c.revision, c.species_id) for c in changes] == [(2, "new-a"), (3, "sp-1")], "latest of each"
        assert changes[1].prototype == pytest.approx(np.array(unit(0, 1), np.float32), abs=1e-6)
        assert changes[1].vernacular_name == "great yellow gentian"
        for change in changes:
            _valid(change)
        assert [c.species_id for c in source.catalogue_changes(0, MODEL, limit=1)] == ["new-a"]
        # A second reference embedding: the prototype is the normalised mean of both.
        assert store.add_reference_embedding("sp-1", MODEL, unit(1, 0)) == 4
        expected = np.array(unit(0, 1)) + np.array(unit(1, 0))
        assert store.catalogue_changes(3, MODEL)[0].prototype == pytest.approx(
            expected / np.linalg.norm(expected), abs=1e-6
        )
        # The reviewer changes their mind: the individual's embedding leaves the species.
        assigned = store.get_sighting(known.sighting_id)["decision_id"]
        store.decide(known.sighting_id, "reject", "ana", expected_decision_id=assigned, reason="a look-alike")
        [change] = store.catalogue_changes(4, MODEL)
        assert change.species_id == "sp-1" and change.prototype == pytest.approx(
            np.array(unit(1, 0)), abs=1e-6
        )
        assert store.remove_species("new-a") == 6
        [removed] = store.catalogue_changes(5, MODEL)
        assert removed.removed and removed.prototype is None and removed.species_id == "new-a"
        assert "new-a" not in {c["species_id"] for c in store.catalogue()}
        with pytest.raises(ValueError, match="unknown"):
            rejected = store.get_sighting(known.sighting_id)["decision_id"]
            store.decide(
                known.sighting_id, "assign", "ana", species_id="new-a", expected_decision_id=rejected,
                reason="a second look",
            )  # fmt: skip


def test_merged_individuals_teach_the_species_too(tmp_path):
    rng = np.random.default_rng(12)
    with StationStore(tmp_path / "station.db") as store:
        a = sighting(rng, "drone-1", species_id=None, embedding=unit(1, 0.2))
        b = sighting(rng, "drone-2", 0.5, 0.0, species_id=None, embedding=unit(1, -0.2))
        send(store, a, b)
        assert store.get_sighting(b.sighting_id)["merged_into"] == a.sighting_id
        store.decide(a.sighting_id, "confirm_new", "ana", scientific_name="Felis sp. nov.")
        [change] = store.catalogue_changes(0, MODEL)
        assert change.prototype == pytest.approx(np.array(unit(1, 0), np.float32), abs=1e-6)


def test_shipped_catalogue_is_seeded_once(tmp_path):
    path = default_catalogue_path()
    with Catalogue.open(path, create=False) as shipped:
        species = shipped.list_species()
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:  # the shipped file's detector
            version = conn.execute("SELECT model_version FROM embeddings LIMIT 1").fetchone()[0]
        ids, prototypes = shipped.prototypes(version)
    db = tmp_path / "station.db"
    station = Station(db, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        store = station.store
        assert store.catalogue_revision() == len(species)
        assert [c["species_id"] for c in store.catalogue()] == sorted(e.species_id for e in species)
        changes = store.catalogue_changes(0, version, limit=100)
        assert [c.revision for c in changes] == list(range(1, len(species) + 1))
        by_id = {c.species_id: c for c in changes}
        for species_id, prototype in zip(ids, prototypes, strict=True):
            assert by_id[species_id].prototype == pytest.approx(prototype, abs=1e-5)
        assert store.seed_catalogue(path) == 0, "seeded once"
    finally:
        station.stop()
    station = Station(db, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        assert station.store.catalogue_revision() == len(species), "a restart adds no revision"
    finally:
        station.stop()
    empty = tmp_path / "empty.db"
    station = Station(empty, http="127.0.0.1:0", link="udp:127.0.0.1:0", seed_catalogue=False).start()
    station.stop()
    with StationStore(empty) as store:
        store.add_species("sp-1", "Gentiana lutea")
        assert store.seed_catalogue(path) == 0, "a station with its own catalogue is not seeded"
        assert store.catalogue_revision() == 1


# The version-1 schema as Sylvan shipped it (before individuals), to write a database the old code would.
V1_SCHEMA = """
CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE sightings (
    sighting_id TEXT PRIMARY KEY, drone_id TEXT NOT NULL, metadata TEXT NOT NULL, t_ns {bigint} NOT NULL,
    time_utc TEXT NOT NULL, lat_deg {real} NOT NULL, lon_deg {real} NOT NULL, alt_m {real} NOT NULL,
    uncertainty_m {real} NOT NULL, species_id TEXT, novel INTEGER NOT NULL, scores TEXT NOT NULL,
    model_version TEXT NOT NULL, part_count INTEGER NOT NULL, received_utc TEXT NOT NULL,
    clock_skew_s {real} NOT NULL, clock_suspect INTEGER NOT NULL DEFAULT 0,
    status TEXT NOT NULL DEFAULT 'pending', scientific_name TEXT, decided_species_id TEXT,
    reviewed_by TEXT, reviewed_utc TEXT);
CREATE INDEX sightings_status ON sightings (status, novel DESC, time_utc);
CREATE TABLE images (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, data {blob} NOT NULL, sha256 TEXT NOT NULL,
    received_utc TEXT NOT NULL, PRIMARY KEY (sighting_id, part_index));
CREATE TABLE chunks (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, "offset" {bigint} NOT NULL,
    total {bigint} NOT NULL, data {blob} NOT NULL, PRIMARY KEY (sighting_id, part_index, "offset"));
CREATE TABLE rejected_parts (
    sighting_id TEXT NOT NULL, part_index INTEGER NOT NULL, reason TEXT NOT NULL, received_utc TEXT NOT NULL,
    PRIMARY KEY (sighting_id, part_index));
CREATE TABLE decisions (
    id {serial_pk}, sighting_id TEXT NOT NULL, action TEXT NOT NULL,
    species_id TEXT, scientific_name TEXT, note TEXT NOT NULL, username TEXT NOT NULL,
    decided_utc TEXT NOT NULL);
CREATE TABLE catalogue (
    species_id TEXT PRIMARY KEY, scientific_name TEXT NOT NULL, vernacular_name TEXT,
    source TEXT NOT NULL, added_by TEXT, added_utc TEXT NOT NULL);
CREATE TABLE users (username TEXT PRIMARY KEY, password_hash TEXT NOT NULL, created_utc TEXT NOT NULL);
CREATE TABLE web_sessions (
    token_sha256 TEXT PRIMARY KEY, username TEXT NOT NULL, csrf TEXT NOT NULL, expires_utc TEXT NOT NULL);
CREATE TABLE schema_version (version INTEGER NOT NULL);
INSERT INTO schema_version (version) VALUES (1)
"""
V2_FIELDS = ("record", "first_seen_t_ns", "last_seen_t_ns", "covariance_en_m2", "embedding", "observations",
             "revision")  # fmt: skip


def _write_v1(location, records) -> None:
    db = open_database(location)
    try:
        with db.transaction():
            for statement in V1_SCHEMA.format(**db.types).split(";"):
                if statement.strip():
                    db.execute(statement)
            for s in records:
                meta = {k: v for k, v in s.metadata.model_dump().items() if k not in V2_FIELDS}
                m = s.metadata
                db.execute(
                    "INSERT INTO sightings (sighting_id, drone_id, metadata, t_ns, time_utc, lat_deg, "
                    "lon_deg, alt_m, uncertainty_m, species_id, novel, scores, model_version, part_count, "
                    "received_utc, clock_skew_s) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (m.sighting_id, m.drone_id, json.dumps(meta), m.t_ns, m.time_utc, m.lat_deg, m.lon_deg,
                     m.alt_m, m.uncertainty_m, m.species_id, int(m.novel), json.dumps(m.scores),
                     m.model_version, m.part_count, "2026-01-01T00:00:00Z", 0.0),
                )  # fmt: skip
                db.execute(
                    "INSERT INTO images (sighting_id, part_index, data, sha256, received_utc) "
                    "VALUES (?,?,?,?,?)",
                    (m.sighting_id, 1, s.thumbnail_jpeg, m.image_sha256[0], "2026-01-01T00:00:00Z"),
                )
            db.execute(
                "INSERT INTO catalogue (species_id, scientific_name, source, added_utc) VALUES (?,?,?,?)",
                ("sp-1", "Gentiana lutea", "catalogue", "2026-01-01T00:00:00Z"),
            )
            db.execute(
                "INSERT INTO decisions (sighting_id, action, species_id, scientific_name, note, username, "
                "decided_utc) VALUES (?,?,?,?,?,?,?)",
                (
                    records[0].sighting_id,
                    "assign",
                    "sp-1",
                    "Gentiana lutea",
                    "",
                    "ana",
                    "2026-01-02T00:00:00Z",
                ),
            )
            db.execute(
                "UPDATE sightings SET status='assigned', decided_species_id='sp-1' WHERE sighting_id=?",
                (records[0].sighting_id,),
            )
    finally:
        db.close()


def test_a_version_1_database_is_migrated_with_its_rows_intact(station_db):  # noqa: F811
    rng = np.random.default_rng(13)
    old = [sighting(rng, "drone-1", 40.0 * i, 0.0, burst=0) for i in range(3)]
    _write_v1(station_db, old)
    with StationStore(station_db) as store:
        assert store.conn.one("SELECT max(version) FROM schema_version")[0] == SCHEMA_VERSION == 3
        rows = {s["sighting_id"]: s for s in store.list_sightings(None)}
        assert set(rows) == {s.sighting_id for s in old}
        first = store.get_sighting(old[0].sighting_id)
        assert first["status"] == "assigned" and first["decisions"][0]["username"] == "ana"
        assert first["decision_id"] == first["decisions"][0]["id"] and first["flight_id"] is None
        assert first["revision"] == 0 and first["merged_into"] is None and first["embedding"] == []
        assert store.get_image(old[1].sighting_id, 1) == old[1].thumbnail_jpeg
        assert store.catalogue_revision() == 1 and store.catalogue_changes(0, MODEL)[0].species_id == "sp-1"
        # The old individuals take updates and new drones' reports like any.
        send(store, update(old[1], 1, east_m=41.0))
        assert store.get_sighting(old[1].sighting_id)["revision"] == 1
        newcomer = sighting(rng, "drone-2", 80.5, 0.0)
        send(store, newcomer)
        assert store.get_sighting(newcomer.sighting_id)["merged_into"] == old[2].sighting_id
    with StationStore(station_db) as store:  # opening again migrates nothing more
        assert store.conn.one("SELECT count(*) FROM schema_version")[0] == 1
        assert store.counts()["merged"] == 1


def test_a_confirmed_species_reaches_a_drone_over_the_link(tmp_path):
    """The station's store is the link's catalogue source: a reviewer's new species, with the individual's
    embedding as its prototype, is in the drone's novelty check after the next contact (10 % loss)."""
    rng = np.random.default_rng(14)
    catalogue = onboard(rng)
    embedding = np.asarray(unit_vector(rng), np.float32)
    novel = sighting(rng, species_id=None, embedding=embedding.tolist(), model_version=LINK_MODEL)
    with StationStore(tmp_path / "station.db") as store, Outbox(tmp_path / "outbox.db") as outbox:
        outbox.put(novel)
        sender = DroneSender(outbox, LINK_KEY, SenderConfig.radio(rate_bps=57600.0), catalogue=catalogue)
        receiver = StationReceiver(store, LINK_KEY, mtu_bytes=255, catalogue=store)
        up, down = _channels(
            15, bandwidth_bps=57600.0, bits_per_byte=10, latency_s=0.1, jitter_s=0.1, loss=0.1
        )
        result = run_link(sender, receiver, up, down, until_s=60.0, stop_when=lambda now: sender.idle())
        assert result.delivered_all and store.list_sightings("pending")[0]["sighting_id"] == novel.sighting_id
        assert "new-x" not in catalogue.checker.species_ids
        store.decide(
            novel.sighting_id, "confirm_new", "ana", species_id="new-x", scientific_name="Genus novus"
        )
        start = result.sim_time_s
        run_link(sender, receiver, up, down, until_s=start + 60.0, start_s=start,
                 stop_when=lambda now: catalogue.revision == store.catalogue_revision())  # fmt: skip
        assert catalogue.revision == store.catalogue_revision() == 1
        index = catalogue.checker.species_ids.index("new-x")
        assert catalogue.checker.prototypes[index] == pytest.approx(
            embedding / np.linalg.norm(embedding), abs=1e-6
        )
        assert catalogue.checker.names["new-x"].scientific_name == "Genus novus"

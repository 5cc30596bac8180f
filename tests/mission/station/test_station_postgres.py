"""The station's store on a real PostgreSQL server: a fleet of drones, several stations on one database.

The fixtures here (``pg_cluster``, ``station_db``) are also used by test_station.py and test_station_web.py
to run their key tests over both stores. The cluster is a throwaway one (temp dir, 127.0.0.1, free port),
started once per test session and stopped at its end. Without PostgreSQL binaries the PostgreSQL cases
skip, saying why, unless SYLVAN_REQUIRE_POSTGRES=1 (CI), where they fail.
"""

from __future__ import annotations

import atexit
import os
import threading
import time

import numpy as np
import pytest

from mission.link.outbox import Outbox
from mission.link.schema import SchemaVersionError
from mission.link.sender import DroneSender
from mission.link.transports import UdpTransport, run_drone_link
from mission.station import pg_cluster
from mission.station.admin import run_key
from mission.station.service import Station
from mission.station.store import StationStore, StoreUnavailableError
from tests.mission.link.fixtures import make_sighting

_CLUSTER: list = []


def _shared_cluster() -> pg_cluster.TemporaryPostgres:
    # One cluster for the whole session, whichever test module asks first; stopped at interpreter exit.
    if not _CLUSTER:
        reason = pg_cluster.unavailable_reason()
        if reason:
            if os.environ.get("SYLVAN_REQUIRE_POSTGRES") == "1":
                pytest.fail(f"{reason} and SYLVAN_REQUIRE_POSTGRES=1")
            pytest.skip(reason)
        cluster = pg_cluster.TemporaryPostgres.start()
        atexit.register(cluster.stop)
        _CLUSTER.append(cluster)
    return _CLUSTER[0]


@pytest.fixture(scope="session")
def pg_cluster_fixture() -> pg_cluster.TemporaryPostgres:
    return _shared_cluster()


@pytest.fixture(params=["sqlite", "postgresql"])
def station_db(request, tmp_path):
    """A fresh, empty station database location: a SQLite path or a PostgreSQL DSN."""
    if request.param == "sqlite":
        return tmp_path / "station.db"
    return _shared_cluster().create_database()


def _outbox(path, sightings) -> None:
    with Outbox(path) as outbox:
        for s in sightings:
            outbox.put(s)


def assert_exactly_once(store: StationStore, sightings) -> None:
    """Every sighting once in the review queue, every image byte-identical, nothing partial or rejected."""
    ids = [r[0] for r in store.conn.execute("SELECT sighting_id FROM sightings")]
    assert sorted(ids) == sorted({s.sighting_id for s in sightings})
    unique = {s.sighting_id: s for s in sightings}.values()
    assert store.counts()["images"] == sum(len(s.images) for s in unique)
    for s in unique:
        for index, image in enumerate(s.images, start=1):
            assert store.get_image(s.sighting_id, index) == image
    counts = store.counts()
    assert counts["partial_chunks"] == 0 and counts["rejected_parts"] == 0


def _send_all(stations_by_drone, outboxes, key) -> list[bool]:
    """Run each drone's link in its own thread, concurrently; returns whether each delivered everything."""
    done = [False] * len(outboxes)

    def fly(i):
        outbox, transport = Outbox(outboxes[i]), UdpTransport()
        try:
            done[i] = run_drone_link(DroneSender(outbox, key), transport, stations_by_drone[i].link_address,
                                     deadline_s=time.monotonic() + 60)  # fmt: skip
        finally:
            transport.close()
            outbox.close()

    threads = [threading.Thread(target=fly, args=(i,)) for i in range(len(outboxes))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(90)
    return done


def test_fleet_of_three_drones_into_one_postgres_station(tmp_path, pg_cluster_fixture):
    """Three drones send at once over UDP to one station on PostgreSQL: every sighting exactly once."""
    dsn = pg_cluster_fixture.create_database()
    rng = np.random.default_rng(21)
    fleet = [
        [make_sighting(rng, 100 * d + i, burst=2, burst_px=32, drone_id=f"drone-{d}") for i in range(40)]
        for d in range(3)
    ]
    outboxes = [tmp_path / f"drone{d}.db" for d in range(3)]
    for path, sightings in zip(outboxes, fleet, strict=True):
        _outbox(path, sightings)
    station = Station(dsn, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        key = station.link_key
        assert _send_all([station] * 3, outboxes, key) == [True] * 3
        assert len(station.receiver._peers) == 3, "three drone sessions"
    finally:
        station.stop()
    store = StationStore(dsn)
    try:
        assert_exactly_once(store, [s for drone in fleet for s in drone])
        drones = {r[0] for r in store.conn.execute("SELECT DISTINCT drone_id FROM sightings")}
        assert drones == {"drone-0", "drone-1", "drone-2"}
    finally:
        store.close()
    for path in outboxes:
        with Outbox(path) as outbox:
            assert outbox.pending_count() == 0


def test_three_stations_on_one_database_share_key_and_deduplicate(tmp_path, pg_cluster_fixture):
    """Three station processes' stores on one database, the same sightings arriving through two of them."""
    dsn = pg_cluster_fixture.create_database()
    # Started together: the schema is created once and all share the first station's link key.
    stations: list = [None] * 3
    errors: list = []

    def open_station(i):
        try:
            stations[i] = Station(dsn, http="127.0.0.1:0", link="udp:127.0.0.1:0")
        except Exception as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=open_station, args=(i,)) for i in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert not errors, errors
    try:
        keys = {s.link_key for s in stations}
        assert len(keys) == 1, "one link key for the fleet"
        for station in stations:
            station.start()
        rng = np.random.default_rng(22)
        shared = [make_sighting(rng, i, burst=2, burst_px=160) for i in range(25)]
        own = [make_sighting(rng, 50 + i, burst=1, burst_px=32) for i in range(25)]
        outboxes = [tmp_path / f"drone{d}.db" for d in range(3)]
        _outbox(outboxes[0], shared)
        _outbox(outboxes[1], shared)  # the same sightings, through a second station, at the same time
        _outbox(outboxes[2], own)
        assert _send_all(stations, outboxes, keys.pop()) == [True] * 3
        assert_exactly_once(stations[0].store, shared + own)
    finally:
        for station in stations:
            if station is not None:
                station.stop()


def test_postgres_errors_are_clear(pg_cluster_fixture, tmp_path):
    dsn = pg_cluster_fixture.create_database()
    StationStore(dsn).close()
    store = StationStore(dsn)
    store.conn.execute("UPDATE schema_version SET version = 9")
    store.close()
    with pytest.raises(SchemaVersionError, match="newer"):
        StationStore(dsn)
    with pytest.raises(StoreUnavailableError, match="cannot connect"):
        StationStore(f"postgresql://sylvan@127.0.0.1:{pg_cluster._free_port()}/nothing")
    with pytest.raises(StoreUnavailableError, match="cannot connect"):
        StationStore(pg_cluster_fixture.dsn("no_such_database"))
    with pytest.raises(ValueError, match="SQLite"):
        StationStore(pg_cluster_fixture.create_database(), max_pages=100)
    with pytest.raises(ValueError, match="DSN"):
        StationStore("postgresql://sylvan@127.0.0.1:notaport/x y=")
    # The key action works against PostgreSQL too (what `sylvan station key --db postgresql://...` does).
    other = pg_cluster_fixture.create_database()
    assert run_key(other, tmp_path / "k").read_text() == run_key(other, tmp_path / "k2").read_text()


def test_lost_server_connection_is_not_acknowledged_then_recovers(pg_cluster_fixture):
    """A dropped connection: StoreUnavailableError for the batch (drones resend), then a reconnect."""
    from mission.link.packet import DataChunk

    dsn = pg_cluster_fixture.create_database()
    store = StationStore(dsn)
    try:
        rng = np.random.default_rng(23)
        first, second = (make_sighting(rng, i) for i in range(2))
        store.add_chunks([DataChunk(first.sighting_id, i, len(p), 0, p) for i, p in enumerate(first.parts())])
        # Another session kills this store's backend, as a server restart would.
        pid = store.conn.one("SELECT pg_backend_pid()")[0]
        import psycopg

        with psycopg.connect(pg_cluster_fixture.dsn(), autocommit=True) as admin:
            admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
        chunks = [DataChunk(second.sighting_id, i, len(p), 0, p) for i, p in enumerate(second.parts())]
        with pytest.raises(StoreUnavailableError):
            store.add_chunks(chunks)
        results = store.add_chunks(chunks)  # the receiver's next batch: reconnected
        assert all(r.done for r in results)
        assert_exactly_once(store, [first, second])
    finally:
        store.close()

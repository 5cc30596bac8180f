"""Base station: UDP and MAVLink TUNNEL ingest, kill -9 of either side, CLI actions, schema version."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.schema import SchemaVersionError
from mission.link.sender import DroneSender, SenderConfig
from mission.link.transports import (
    MavlinkTunnelTransport,
    UdpTransport,
    mavlink2_connection,
    run_drone_link,
    run_station_link,
)
from mission.station import auth
from mission.station.admin import run_adduser, run_key
from mission.station.cli import add_subcommand
from mission.station.database import open_database
from mission.station.service import Station
from mission.station.store import StationStore
from tests.mission.link.fixtures import make_sighting
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL

ROOT = Path(__file__).resolve().parents[3]


def _fill(path: Path, n: int, seed: int, **kwargs) -> list:
    rng = np.random.default_rng(seed)
    sightings = [make_sighting(rng, i, **kwargs) for i in range(n)]
    with Outbox(path) as outbox:
        for s in sightings:
            outbox.put(s)
    return sightings


def _assert_exactly(db: Path, sightings) -> None:
    store = StationStore(db)
    try:
        ids = [r[0] for r in store.conn.execute("SELECT sighting_id FROM sightings")]
        assert sorted(ids) == sorted(s.sighting_id for s in sightings)
        for s in sightings:
            for index, image in enumerate(s.images, start=1):
                assert store.get_image(s.sighting_id, index) == image
        assert store.counts()["partial_chunks"] == 0
    finally:
        store.close()


def test_udp_end_to_end_in_process(tmp_path, station_db):  # noqa: F811
    sightings = _fill(tmp_path / "outbox.db", 50, seed=1)
    station = Station(station_db, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        key = station.link_key
        outbox = Outbox(tmp_path / "outbox.db")
        transport = UdpTransport()
        done = run_drone_link(DroneSender(outbox, key), transport, station.link_address,
                              deadline_s=time.monotonic() + 30)  # fmt: skip
        transport.close()
        outbox.close()
        assert done
    finally:
        station.stop()
    _assert_exactly(station_db, sightings)


def test_mavlink_tunnel_end_to_end(tmp_path):
    sightings = _fill(tmp_path / "outbox.db", 8, seed=2, burst=2, burst_px=32)
    key = os.urandom(32)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gcs = mavlink2_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    drone_conn = mavlink2_connection(f"udpout:127.0.0.1:{port}", source_system=1)
    store = StationStore(tmp_path / "station.db")
    station_transport = MavlinkTunnelTransport(gcs)
    receiver = StationReceiver(store, key, mtu_bytes=station_transport.mtu_bytes)
    stop = threading.Event()
    thread = threading.Thread(target=run_station_link, args=(receiver, station_transport, stop), daemon=True)
    thread.start()
    try:
        outbox = Outbox(tmp_path / "outbox.db")
        transport = MavlinkTunnelTransport(drone_conn)
        sender = DroneSender(outbox, key, SenderConfig.radio(rate_bps=2e6, mtu_bytes=transport.mtu_bytes))
        assert run_drone_link(sender, transport, None, deadline_s=time.monotonic() + 60)
        outbox.close()
    finally:
        stop.set()
        thread.join(5)
        store.close()
        gcs.close()
        drone_conn.close()
    assert receiver.stats["chunks_received"] > 8 * 3, "parts were split into TUNNEL-sized chunks"
    _assert_exactly(tmp_path / "station.db", sightings)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _station_count(db: Path | str) -> int:
    """Images stored so far, read by a separate connection (0 while the database is not there yet)."""
    if isinstance(db, str):
        import psycopg

        try:
            with psycopg.connect(db, connect_timeout=5) as conn:
                return conn.execute("SELECT count(*) FROM images").fetchone()[0]
        except psycopg.Error:
            return 0
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return conn.execute("SELECT count(*) FROM images").fetchone()[0]
        finally:
            conn.close()
    except sqlite3.Error:
        return 0


def _wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_sigkill_drone_and_station_mid_transfer(tmp_path, station_db):  # noqa: F811
    """Real processes over UDP on loopback, each killed with SIGKILL mid-transfer and restarted."""
    n = 150
    sightings = _fill(tmp_path / "outbox.db", n, seed=3, burst=2, burst_px=48)
    key_file = tmp_path / "link.key"
    key_file.write_text(os.urandom(32).hex())
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    link_port, http_port = _free_port(), _free_port()
    station_cmd = [sys.executable, "-m", "mission.station.cli", "station",
                   "--db", str(station_db),
                   "--http", f"127.0.0.1:{http_port}", "--link", f"udp:127.0.0.1:{link_port}",
                   "--key-file", str(key_file)]  # fmt: skip
    # Paced so the transfer lasts several seconds and both kills land mid-transfer.
    drone_cmd = [sys.executable, "-m", "mission.link.cli", "link-send",
                 "--outbox", str(tmp_path / "outbox.db"),
                 "--key-file", str(key_file), "--to", f"udp:127.0.0.1:{link_port}", "--timeout", "120",
                 "--rate-bps", "600000"]  # fmt: skip
    procs = []

    def start(cmd):
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        return procs[-1]

    images_total = 3 * n
    try:
        station = start(station_cmd)
        drone = start(drone_cmd)
        assert _wait_for(lambda: _station_count(station_db) > images_total // 5, 60)
        drone.send_signal(signal.SIGKILL)
        drone.wait(10)
        drone = start(drone_cmd)
        assert _wait_for(lambda: _station_count(station_db) > images_total // 2, 60)
        station.send_signal(signal.SIGKILL)
        station.wait(10)
        assert _station_count(station_db) < images_total, "the kill landed mid-transfer"
        station = start(station_cmd)
        assert drone.wait(120) == 0, "the drone delivered everything after both restarts"
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
    _assert_exactly(station_db, sightings)
    with Outbox(tmp_path / "outbox.db") as outbox:
        assert outbox.pending_count() == 0


def test_adduser_key_and_cli_parsing(tmp_path, station_db):  # noqa: F811
    import argparse

    db = station_db
    run_adduser(db, "ana", "correct horse battery")
    with pytest.raises(ValueError, match="already exists"):
        run_adduser(db, "ana", "another password")
    with pytest.raises(ValueError, match="at least"):
        run_adduser(db, "bob", "short")
    store = StationStore(db)
    assert auth.authenticate(store, "ana", "correct horse battery")
    assert not auth.authenticate(store, "ana", "wrong password!")
    assert not auth.authenticate(store, "nobody", "correct horse battery")
    stored = store.conn.execute("SELECT password_hash FROM users").fetchone()[0]
    assert stored.startswith("scrypt$") and "correct" not in stored
    store.close()
    key_path = run_key(db, tmp_path / "link.key")
    assert len(bytes.fromhex(key_path.read_text())) == 32 and (key_path.stat().st_mode & 0o777) == 0o600
    assert run_key(db, tmp_path / "again.key").read_text() == key_path.read_text(), "the key is stable"
    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["station", "--db", "x.db", "--http", "127.0.0.1:9", "--link", "udp:127.0.0.1:8"]
    )
    assert (args.db, args.http, args.link, args.station_action) == ("x.db", "127.0.0.1:9",
                                                                     "udp:127.0.0.1:8", None)  # fmt: skip
    dsn = "postgresql://sylvan@db.example:5433/station"
    assert parser.parse_args(["station", "--db", dsn]).db == dsn, "a DSN is kept as typed"
    export = ["station", "export", "--db", dsn, "--format", "csv", "--out", "o.csv"]
    assert parser.parse_args(export).db == dsn
    args = parser.parse_args(["station", "adduser", "--db", "x.db", "--username", "ana"])
    assert args.station_action == "adduser" and args.username == "ana"


def test_bad_addresses_and_newer_schema(tmp_path, station_db):  # noqa: F811
    with pytest.raises(ValueError, match="udp:"):
        Station(tmp_path / "a.db", http="127.0.0.1:0", link="tcp:127.0.0.1:5")
    with pytest.raises(ValueError, match="--http"):
        Station(tmp_path / "b.db", http="nonsense", link="udp:127.0.0.1:0")
    # An HTTP port that is taken fails after the link socket was bound: that socket is closed again.
    with (
        socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe,
    ):
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        probe.bind(("127.0.0.1", 0))
        udp_port = probe.getsockname()[1]
        probe.close()
        with pytest.raises(OSError, match="--http") as failed:
            Station(
                tmp_path / "c.db",
                http=f"127.0.0.1:{taken.getsockname()[1]}",
                link=f"udp:127.0.0.1:{udp_port}",
            )
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
            again.bind(("127.0.0.1", udp_port))  # raises if the station left it bound
        del failed  # (its traceback holds the station: the port is checked while it lives)
    store = StationStore(station_db)
    store.add_species("sp-1", "Gentiana lutea")
    store.conn.execute("UPDATE schema_version SET version = 7")  # as a newer Sylvan would leave it
    store.close()
    with pytest.raises(SchemaVersionError, match="newer"):
        StationStore(station_db)
    with pytest.raises(SchemaVersionError, match="newer"):
        Station(station_db, http="127.0.0.1:0", link="udp:127.0.0.1:0")
    # Nothing was lost or changed: read the tables directly.
    db = open_database(str(station_db))
    try:
        assert db.one("SELECT scientific_name FROM catalogue")[0] == "Gentiana lutea"
        assert db.one("SELECT max(version) FROM schema_version")[0] == 7, "the database was left untouched"
    finally:
        db.close()

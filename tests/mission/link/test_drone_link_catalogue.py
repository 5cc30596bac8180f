"""A drone pulls the station's catalogue before it flies: DroneLink.sync_catalogue over UDP on loopback."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from mission.link.drone_link import DroneLink
from mission.link.receiver import StationReceiver
from mission.link.transports import UdpTransport, run_station_link
from tests.mission.link.catalogue_fixtures import detections, near, onboard, station_catalogue, unit
from tests.mission.link.fixtures import make_sighting
from tests.mission.link.test_link_contracts import MemoryInbox

KEY = bytes(range(32))


def test_sync_catalogue_gets_in_step_then_takes_changes_in_flight(tmp_path):
    rng = np.random.default_rng(30)
    source = station_catalogue(rng, 25)
    inbox = MemoryInbox()
    transport = UdpTransport()
    receiver = StationReceiver(inbox, KEY, mtu_bytes=transport.mtu_bytes, catalogue=source)
    stop = threading.Event()
    station = threading.Thread(target=run_station_link, args=(receiver, transport, stop), daemon=True)
    station.start()
    catalogue = onboard(rng)
    try:
        with DroneLink(tmp_path / "outbox.db", KEY, transport.address, catalogue=catalogue) as drone:
            assert drone.sync_catalogue(timeout_s=20.0)
            assert catalogue.revision == source.catalogue_revision() == 25
            assert set(source.state()) <= set(catalogue.checker.species_ids)
            # In flight: a sighting goes up while a species the station confirms comes down.
            sighting = make_sighting(rng, 0)
            drone.outbox.put(sighting)
            newcomer = unit(rng)
            seen = detections([near(rng, newcomer)])
            assert catalogue.checker.match(seen)[0].novel
            source.add("gbif:confirmed", newcomer)
            deadline = time.monotonic() + 20.0
            while catalogue.revision < 26 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not catalogue.checker.match(seen)[0].novel
            drone.wait_delivered(timeout_s=20.0)
            assert drone.outbox.pending_count() == 0
    finally:
        stop.set()
        station.join(5)
        transport.close()
    assert {key[0] for key in inbox.parts} == {sighting.sighting_id}


def test_sync_catalogue_without_a_station_says_so_and_returns_false(tmp_path, caplog):
    rng = np.random.default_rng(31)
    silent = UdpTransport()  # bound, never read: the station is not there
    catalogue = onboard(rng)
    try:
        with DroneLink(tmp_path / "outbox.db", KEY, silent.address, catalogue=catalogue) as drone:
            with caplog.at_level(logging.WARNING):
                start = time.monotonic()
                assert not drone.sync_catalogue(timeout_s=0.5)
                assert time.monotonic() - start < 3.0
        assert "no answer from the station" in caplog.text and "flying with revision 0" in caplog.text
    finally:
        silent.close()
    with DroneLink(tmp_path / "outbox2.db", KEY, ("127.0.0.1", 9)) as plain:
        assert not plain.sync_catalogue(timeout_s=0.1), "no onboard catalogue to keep in step"

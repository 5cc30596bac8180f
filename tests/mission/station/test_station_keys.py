"""A station handed its link key keeps it; a drone link handed the same key delivers into it; the station's
errors sit on the one root with the bases their callers catch."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.errors import ConfigError, StationError
from mission.link.drone_link import DroneLink
from mission.link.keys import write_key_file
from mission.link.packet import new_key
from mission.link.schema import LinkStoreFullError
from mission.station.admin import run_key
from mission.station.link_key import SEALED_SETTING
from mission.station.service import Station
from mission.station.sql import DatabaseUnavailableError
from mission.station.store import ReviewError, StationStore, StoreFullError, StoreUnavailableError
from tests.mission.link.fixtures import make_sighting


def _deliver(station: Station, outbox_path, key: bytes, sightings) -> set[str]:
    """Send ``sightings`` through a drone link handed ``key``; the ids the station then holds."""
    with DroneLink(outbox_path, key, station.link_address) as drone:
        for sighting in sightings:
            drone.outbox.put(sighting)
        drone.wait_delivered(timeout_s=30.0)
        assert drone.outbox.pending_count() == 0, "every part was acknowledged"
    return {row["sighting_id"] for row in station.store.list_sightings(None, 100)}


def test_a_given_key_is_kept_and_a_drone_given_it_delivers(tmp_path):
    key = new_key()
    rng = np.random.default_rng(5)
    first = [make_sighting(rng, i) for i in range(6)]
    later = [make_sighting(rng, 10 + i) for i in range(2)]
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0", key=key).start()
    try:
        assert _deliver(station, tmp_path / "outbox.db", key, first) == {s.sighting_id for s in first}
    finally:
        station.stop()
    # The database kept the key: `sylvan station key` hands out the same one, and a restart still takes
    # what drones holding it send.
    assert bytes.fromhex(run_key(tmp_path / "station.db", tmp_path / "link.key").read_text()) == key
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        stored = _deliver(station, tmp_path / "outbox.db", key, later)
    finally:
        station.stop()
    assert stored == {s.sighting_id for s in first + later}


def test_key_and_key_file_together_or_a_short_key_are_refused(tmp_path):
    key_file = write_key_file(new_key(), tmp_path / "link.key")
    with pytest.raises(ValueError, match="not both"):
        Station(tmp_path / "a.db", "127.0.0.1:0", "udp:127.0.0.1:0", key=new_key(), key_file=key_file)
    with pytest.raises(ValueError, match="at least"):
        Station(tmp_path / "b.db", http="127.0.0.1:0", link="udp:127.0.0.1:0", key=b"short")
    store = StationStore(tmp_path / "b.db")
    try:
        assert store.setting(SEALED_SETTING) is None, "a refused key is not kept"
    finally:
        store.close()


def test_bad_addresses_name_their_option(tmp_path):
    with pytest.raises(ConfigError, match=r"\[--link\]"):
        Station(tmp_path / "a.db", http="127.0.0.1:0", link="udp:nowhere")
    with pytest.raises(ConfigError, match=r"\[--http\]"):
        Station(tmp_path / "a.db", http="127.0.0.1", link="udp:127.0.0.1:0")


@pytest.mark.parametrize(
    ("error", "bases"),
    [
        (StoreFullError, (LinkStoreFullError, RuntimeError)),
        (StoreUnavailableError, (StoreFullError, LinkStoreFullError)),
        (ReviewError, (ValueError,)),
        (DatabaseUnavailableError, (RuntimeError,)),
    ],
)
def test_station_errors_sit_on_the_station_area(error, bases):
    assert issubclass(error, StationError)
    for base in bases:
        assert issubclass(error, base), base

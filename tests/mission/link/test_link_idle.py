"""A sender that sat idle after the handshake (no sightings yet) still sends what is queued later."""

from __future__ import annotations

import numpy as np

from mission.link.lossy_channel import run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender
from mission.station.store import StationStore
from tests.mission.link.fixtures import make_sighting
from tests.mission.link.test_link import KEY, _channels


def test_sightings_queued_after_a_long_idle_spell_are_delivered(tmp_path):
    outbox = Outbox(tmp_path / "outbox.db")
    store = StationStore(tmp_path / "station.db")
    sender, receiver = DroneSender(outbox, KEY), StationReceiver(store, KEY)
    up, down = _channels(5, bandwidth_bps=1e6, latency_s=0.02)
    # Handshake, then 30 s with nothing to send (the station has nothing to say either).
    run_link(sender, receiver, up, down, until_s=30.0, stop_when=lambda now: False)
    assert sender.station_session is not None
    sightings = [make_sighting(np.random.default_rng(k), k) for k in range(3)]
    for sighting in sightings:
        assert outbox.put(sighting)
    result = run_link(sender, receiver, up, down, until_s=60.0, start_s=30.0)
    assert result.delivered_all
    assert {s["sighting_id"] for s in store.list_sightings(None)} == {s.sighting_id for s in sightings}
    outbox.close()
    store.close()

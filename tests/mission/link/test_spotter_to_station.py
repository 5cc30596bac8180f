"""The Spotter's sightings travel the real outbox and lossy link into the station's review queue."""

from __future__ import annotations

import numpy as np

from detection.runtime.sighting import Sighting
from mission.link.lossy_channel import run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from mission.station.store import StationStore
from tests.detection.runtime.test_spotter import HOME, fly, make_spotter
from tests.mission.link.test_link import KEY, _channels, _check_delivered_exactly


def test_spotter_sightings_reach_the_review_queue_novel_first(tmp_path):
    spotter = make_spotter()
    # A known animal (red) in view for 30 frames, a novel one (blue) for the first 20; then nothing.
    records = fly(
        spotter, range(40), lambda t: set() if t >= 30 else {"duck", "novel"} if t < 20 else {"duck"}
    )
    sightings = [r for r in records if isinstance(r, Sighting)]
    assert len(sightings) == 2

    outbox = Outbox(tmp_path / "outbox.db")
    for sighting in sightings:
        assert outbox.put(sighting)
    store = StationStore(tmp_path / "station.db")
    up, down = _channels(3, bandwidth_bps=57_600, latency_s=0.1, jitter_s=0.05, loss=0.2)
    result = run_link(
        DroneSender(outbox, KEY, SenderConfig(rate_bps=57_600)),
        StationReceiver(store, KEY),
        up,
        down,
        until_s=600.0,
    )
    assert result.delivered_all
    _check_delivered_exactly(store, sightings)

    queue = store.list_sightings("pending")
    assert [row["novel"] for row in queue] == [True, False]  # reviewers see the possible new species first
    known = next(s for s in sightings if not s.novel)
    row = next(r for r in queue if r["sighting_id"] == known.sighting_id)
    assert row["metadata"]["species_id"] == "sim:duck"
    position = HOME.to_enu(row["metadata"]["lat_deg"], row["metadata"]["lon_deg"], row["metadata"]["alt_m"])
    sent = HOME.to_enu(known.metadata.lat_deg, known.metadata.lon_deg, known.metadata.alt_m)
    np.testing.assert_allclose(position, sent, atol=1e-6)

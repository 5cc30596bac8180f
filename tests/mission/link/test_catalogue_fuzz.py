"""Authenticated garbage in catalogue packets, both ways: never a crash, never applied, counted once."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.link import catalogue_sync as cs
from mission.link import packet as pk
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender
from tests.mission.link.catalogue_fixtures import MODEL, onboard, station_catalogue
from tests.mission.link.test_link_contracts import MemoryInbox

KEY = bytes(range(32))
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck), database=None)
STATION, DRONE = b"stationC", b"droneCCC"

# Well-formed heads with random bodies reach deeper than random bytes alone.
PAYLOADS = st.one_of(
    st.binary(max_size=400),
    st.builds(lambda head, body: cs.FRAGMENT_HEAD.pack(1, 7, 0, 1) + head + body,
              st.builds(lambda b, t, h, n: struct.pack("!IIIBB", b, t, h, n, len(MODEL)) + MODEL.encode(),
                        st.integers(0, 5), st.integers(0, 9), st.integers(0, 12), st.integers(0, 4)),
              st.binary(max_size=300)),
)  # fmt: skip


class _Outbox:
    """The sender only needs an outbox to read from; this one is empty."""

    def pending(self, *args, **kwargs):
        return []

    def pending_count(self) -> int:
        return 0


def _drone() -> tuple[DroneSender, pk.PacketCodec]:
    catalogue = onboard(np.random.default_rng(0))
    sender = DroneSender(_Outbox(), KEY, session=DRONE, catalogue=catalogue)
    sender.station_session = STATION
    return sender, pk.PacketCodec(KEY, session=STATION)


@FUZZ
@given(payload=PAYLOADS)
def test_garbage_catalogue_payloads_never_crash_the_drone(payload):
    sender, station = _drone()
    catalogue = sender.catalogue.sink
    before = catalogue.snapshot()
    sender.receive(station.encode(pk.CATALOGUE, DRONE, payload), 1.0)
    after = catalogue.snapshot()
    if after is not before:  # only a well-formed message may change anything, and it moves forward
        assert after[0] > before[0]
    taken_or_dropped = ("catalogue_received", "catalogue_refused", "malformed")
    assert sum(sender.stats[k] for k in taken_or_dropped) == 1, sender.stats


@FUZZ
@given(payload=st.binary(max_size=300), hello=st.booleans())
def test_garbage_statuses_never_crash_the_station(payload, hello):
    receiver = StationReceiver(MemoryInbox(), KEY, mtu_bytes=255, session=STATION,
                               catalogue=station_catalogue(np.random.default_rng(1), 3))  # fmt: skip
    drone = pk.PacketCodec(KEY, session=DRONE)
    ptype, peer = (pk.HELLO, pk.NO_SESSION) if hello else (pk.CATALOGUE_STATUS, STATION)
    receiver.receive(drone.encode(ptype, peer, payload), ("fuzz", 1), 0.0)
    for data, _ in receiver.poll(0.0):
        assert len(data) <= 255

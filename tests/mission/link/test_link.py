"""The sightings link: wire format, authentication, replay, and delivery through a lossy simulated link."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mission.link import packet as pk
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from mission.station.store import StationStore
from tests.mission.link.fixtures import make_sighting

KEY = bytes(range(32))


def _check_delivered_exactly(store: StationStore, sightings) -> None:
    """Every sighting exactly once in the review queue, every image byte-identical."""
    rows = store.conn.execute("SELECT sighting_id FROM sightings").fetchall()
    assert sorted(r[0] for r in rows) == sorted(s.sighting_id for s in sightings)
    assert store.counts()["images"] == sum(len(s.images) for s in sightings)
    for s in sightings:
        for index, image in enumerate(s.images, start=1):
            assert store.get_image(s.sighting_id, index) == image
    assert store.counts().get("partial_chunks") == 0
    assert store.counts().get("rejected_parts") == 0


def _channels(seed: int, **kwargs) -> tuple[SimChannel, SimChannel]:
    profile = ChannelProfile(**kwargs)
    return SimChannel(profile, np.random.default_rng(seed)), SimChannel(
        profile, np.random.default_rng(seed + 1)
    )


# -- wire format --------------------------------------------------------------------------------------
def test_codec_roundtrip_and_rejections():
    a, b = pk.PacketCodec(KEY), pk.PacketCodec(KEY)
    data = a.encode(pk.DATA, b.session, b"hello sightings")
    packet = b.decode(data)
    assert (packet.ptype, packet.sender_session, packet.peer_session, packet.payload) == (
        pk.DATA, a.session, b.session, b"hello sightings",
    )  # fmt: skip
    assert b"hello sightings" not in data, "payload is encrypted"
    with pytest.raises(pk.PacketError) as wrong_key:
        pk.PacketCodec(bytes(32)).decode(data)
    assert wrong_key.value.reason == "bad_auth"
    for i in range(len(data)):
        tampered = bytearray(data)
        tampered[i] ^= 0x01
        with pytest.raises(pk.PacketError):
            b.decode(bytes(tampered))
    for cut in (0, 5, pk.OVERHEAD_BYTES - 1):
        with pytest.raises(pk.PacketError) as short:
            b.decode(data[:cut])
        assert short.value.reason == "malformed"


def test_replay_window():
    window = pk.ReplayWindow(size=64)
    assert [window.accept(s) for s in (1, 3, 2, 3, 1)] == [True, True, True, False, False]
    assert window.accept(100)
    assert not window.accept(30), "older than the window"
    assert window.accept(99) and not window.accept(99)


def test_data_and_ack_payload_bounds():
    chunk = pk.DataChunk("12345678-1234-5678-1234-567812345678", 2, 100, 90, b"x" * 10)
    assert pk.decode_data(pk.encode_data(chunk), 1000) == chunk
    with pytest.raises(pk.PacketError):
        pk.decode_data(pk.encode_data(chunk), 50)  # part larger than the limit
    with pytest.raises(pk.PacketError):
        pk.decode_data(pk.encode_data(pk.DataChunk(chunk.sighting_id, 2, 95, 90, b"x" * 10)), 1000)
    entries = [pk.AckEntry(chunk.sighting_id, 1, pk.PART_DONE, pk.STATUS_REJECTED)]
    assert pk.decode_acks(pk.encode_acks(entries)) == entries
    with pytest.raises(pk.PacketError):
        pk.decode_acks(pk.encode_acks(entries)[:-1])


# -- delivery -----------------------------------------------------------------------------------------
def test_1000_sightings_30pct_loss_reordering_60s_outage(tmp_path):
    """The issue's figure: all 1000 arrive exactly once, images byte-identical."""
    rng = np.random.default_rng(8)
    sightings = [make_sighting(rng, i, thumb_px=8, burst_px=8) for i in range(1000)]
    outbox = Outbox(tmp_path / "outbox.db")
    for s in sightings:
        outbox.put(s)
    store = StationStore(tmp_path / "station.db")
    sender = DroneSender(outbox, KEY, SenderConfig(rate_bps=2e6))
    receiver = StationReceiver(store, KEY)
    # Outage from 20 s to 80 s: the transfer takes about 45 s without it, so it falls in the middle.
    up, down = _channels(1, bandwidth_bps=2e6, latency_s=0.05, jitter_s=0.1, loss=0.3, outages=[(20.0, 80.0)])
    result = run_link(sender, receiver, up, down, until_s=900.0)
    assert result.delivered_all, (result, sender.stats, receiver.stats)
    assert result.sim_time_s > 80.0, "the outage happened during the transfer"
    assert up.stats["lost"] > 0.25 * up.stats["sent"] and up.stats["outage_drop"] > 0
    assert receiver.stats["duplicate_parts"] > 0, "retransmitted duplicates reached the station"
    _check_delivered_exactly(store, sightings)
    assert outbox.pending_count() == 0


def test_corruption_duplication_and_restarts_of_both_sides(tmp_path):
    rng = np.random.default_rng(9)
    # Multi-chunk parts at a radio MTU so partial transfers must resume across restarts.
    sightings = [make_sighting(rng, i, thumb_px=24, burst=2, burst_px=48) for i in range(30)]
    outbox = Outbox(tmp_path / "outbox.db")
    for s in sightings:
        outbox.put(s)
    store = StationStore(tmp_path / "station.db")
    config = SenderConfig.radio(rate_bps=57600.0)
    profile = dict(bandwidth_bps=57600.0, bits_per_byte=10, latency_s=0.1, jitter_s=0.2, loss=0.1,
                   corrupt=0.05, duplicate=0.05)  # fmt: skip
    receiver = StationReceiver(store, KEY, mtu_bytes=config.mtu_bytes)
    sender = DroneSender(outbox, KEY, config)
    t = 0.0
    for phase, restart in enumerate(["station", "drone", "both", None]):
        up, down = _channels(10 + 2 * phase, **profile)
        stop = (lambda now, t0=t: now > t0 + 4.0) if restart else None
        result = run_link(sender, receiver, up, down, until_s=t + 600.0, start_s=t, stop_when=stop)
        t += result.sim_time_s + 1.0
        if restart in ("station", "both"):
            store.close()
            store = StationStore(tmp_path / "station.db")
            receiver = StationReceiver(store, KEY, mtu_bytes=config.mtu_bytes)
        if restart in ("drone", "both"):
            outbox.close()
            outbox = Outbox(tmp_path / "outbox.db")
            sender = DroneSender(outbox, KEY, config)
        if restart == "station":
            assert store.counts()["partial_chunks"] > 0, "a part was in transfer at the restart"
    assert result.delivered_all
    assert receiver.stats["bad_auth"] > 0 or sender.stats["bad_auth"] > 0, "corrupted packets were dropped"
    _check_delivered_exactly(store, sightings)


def test_wrong_key_injects_nothing(tmp_path):
    rng = np.random.default_rng(10)
    outbox = Outbox(tmp_path / "outbox.db")
    for i in range(5):
        outbox.put(make_sighting(rng, i))
    store = StationStore(tmp_path / "station.db")
    receiver = StationReceiver(store, KEY)
    sender = DroneSender(outbox, os.urandom(32))
    up, down = _channels(3)
    result = run_link(sender, receiver, up, down, until_s=10.0)
    assert not result.delivered_all
    assert receiver.stats["bad_auth"] > 0
    assert store.counts() == {"images": 0, "partial_chunks": 0, "rejected_parts": 0}


def test_replayed_packets_are_dropped_and_counted(tmp_path):
    rng = np.random.default_rng(11)
    outbox = Outbox(tmp_path / "outbox.db")
    sightings = [make_sighting(rng, i) for i in range(3)]
    for s in sightings:
        outbox.put(s)
    store = StationStore(tmp_path / "station.db")
    receiver = StationReceiver(store, KEY)
    sender = DroneSender(outbox, KEY)
    captured: list[bytes] = []
    up, down = _channels(4)
    original_send = up.send
    up.send = lambda data, now: (captured.append(data), original_send(data, now))[1]
    assert run_link(sender, receiver, up, down, until_s=30.0).delivered_all
    n_data = sum(1 for d in captured if d[0] & 0x0F == pk.DATA)
    # Same station session: replays fall in the replay window.
    for data in captured:
        receiver.receive(data, ("attacker", 1), 100.0)
    assert receiver.stats["replayed"] == len(captured)
    # After a station restart (new session): the old packets name a stale session.
    store.conn.execute("DELETE FROM images")  # were the replays accepted, they would come back
    fresh = StationReceiver(store, KEY)
    for data in captured:
        fresh.receive(data, ("attacker", 1), 200.0)
    fresh.poll(200.0)
    assert fresh.stats["stale_session"] == n_data
    assert store.counts()["images"] == 0


def test_clock_skew_is_flagged_not_dropped(tmp_path):
    rng = np.random.default_rng(12)
    future = make_sighting(rng, 0)
    meta = future.metadata.model_copy(update={"time_utc": "2999-01-01T00:00:00.000000Z"})
    skewed = type(future)(metadata=meta, thumbnail_jpeg=future.thumbnail_jpeg, burst_jpeg=future.burst_jpeg)
    outbox = Outbox(tmp_path / "outbox.db")
    outbox.put(skewed)
    store = StationStore(tmp_path / "station.db")
    up, down = _channels(5)
    assert run_link(DroneSender(outbox, KEY), StationReceiver(store, KEY), up, down, 30.0).delivered_all
    row = store.get_sighting(skewed.sighting_id)
    assert row["clock_suspect"] and row["clock_skew_s"] > 1e9


def test_station_disk_full_keeps_drone_queue(tmp_path):
    rng = np.random.default_rng(13)
    sightings = [make_sighting(rng, i, burst=3, burst_px=64) for i in range(40)]
    outbox = Outbox(tmp_path / "outbox.db")
    for s in sightings:
        outbox.put(s)
    store = StationStore(tmp_path / "station.db")
    store.conn.execute("PRAGMA max_page_count=30")
    receiver = StationReceiver(store, KEY)
    sender = DroneSender(outbox, KEY)
    up, down = _channels(6)
    result = run_link(sender, receiver, up, down, until_s=20.0)
    assert not result.delivered_all
    assert receiver.stats["store_full"] > 0
    assert outbox.pending_count() > 0
    store.conn.execute("PRAGMA max_page_count=1000000")  # room again
    result = run_link(sender, receiver, up, down, until_s=300.0, start_s=result.sim_time_s)
    assert result.delivered_all
    _check_delivered_exactly(store, sightings)

"""The catalogue downlink: the station's changes reach the drone's novelty check over the secured link."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mission.link import catalogue_sync as cs
from mission.link import packet as pk
from mission.link.catalogue_link import CatalogueServer
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from tests.mission.link.catalogue_fixtures import (
    DIMS,
    MODEL,
    ListSource,
    detections,
    near,
    onboard,
    station_catalogue,
    unit,
)
from tests.mission.link.fixtures import make_sighting
from tests.mission.link.test_link_contracts import MemoryInbox

KEY = bytes(range(32))
RADIO = SenderConfig.radio(rate_bps=57600.0)
RADIO_PROFILE = dict(bandwidth_bps=57600.0, bits_per_byte=10, latency_s=0.1, jitter_s=0.1, loss=0.1)


def _channels(seed: int, **kwargs) -> tuple[SimChannel, SimChannel]:
    profile = ChannelProfile(**kwargs)
    return SimChannel(profile, np.random.default_rng(seed)), SimChannel(
        profile, np.random.default_rng(seed + 1)
    )


def _assert_in_step(catalogue, source: ListSource, shipped: set[str], atol: float = 1e-3) -> None:
    """The drone holds the station's species (plus its shipped ones) with the station's prototypes."""
    checker = catalogue.checker
    state = source.state()
    assert catalogue.revision == source.catalogue_revision()
    assert set(checker.species_ids) == shipped | {s for s, p in state.items() if p is not None}
    rows = dict(zip(checker.species_ids, checker.prototypes, strict=True))
    for species, prototype in state.items():
        np.testing.assert_allclose(rows[species], prototype, atol=atol)
        assert checker.names[species].scientific_name.startswith("Genus species")


# -- wire format ------------------------------------------------------------------------------------------
def test_a_change_with_a_32_float_prototype_fits_a_radio_packet():
    rng = np.random.default_rng(1)
    change = cs.CatalogueChange(
        7, "gbif:2498252", "Anas platyrhynchos", "Stockente (mallard)", MODEL, unit(rng)
    )
    server = CatalogueServer(ListSource([change]), mtu_bytes=255)
    status = cs.CatalogueStatus(cs.CATALOGUE_SCHEMA_VERSION, 0, MODEL)
    assert cs.decode_status(cs.encode_status(status)) == status
    payloads = server.poll_peer(server.on_status(None, status), 0.0)
    assert len(payloads) == 1 and len(payloads[0]) + pk.OVERHEAD_BYTES <= 255
    fragment = cs.decode_fragment(payloads[0])
    message = cs.decode_message(fragment.data)
    assert (message.base, message.through, message.head, message.model_version) == (0, 7, 7, MODEL)
    (got,) = message.changes
    assert (got.revision, got.species_id, got.scientific_name, got.vernacular_name) == (
        7, "gbif:2498252", "Anas platyrhynchos", "Stockente (mallard)",
    )  # fmt: skip
    np.testing.assert_allclose(got.prototype, change.prototype, atol=1e-3)


def test_a_new_change_is_pushed_at_once_and_resent_unprompted_a_few_times():
    rng = np.random.default_rng(2)
    source = ListSource()
    server = CatalogueServer(source, mtu_bytes=255, retry_s=1.5)
    peer = server.on_status(None, cs.CatalogueStatus(cs.CATALOGUE_SCHEMA_VERSION, 0, MODEL))
    assert len(server.poll_peer(peer, 0.0)) == 1  # "in step at 0"
    assert not server.push_due(peer, 5.0)  # in step: nothing to push
    source.add("new:bluebird", unit(rng))
    # Nothing from the drone: the change goes at once, then (lost, say) every retry_s, three times in all
    # after the last status heard; then it waits for the drone's next status.
    ticks = np.round(np.arange(6.0, 30.0, 0.1), 1)
    sent = [t for t in ticks if server.push_due(peer, t) and server.poll_peer(peer, t)]
    assert np.allclose(sent, [6.0, 7.5, 9.0])
    # A status that shows the drone still lacks it: answered, and the unprompted resends start again.
    server.on_status(peer, cs.CatalogueStatus(cs.CATALOGUE_SCHEMA_VERSION, 0, MODEL, 1))
    assert server.poll_peer(peer, 30.0) and server.push_due(peer, 31.5)
    # Once the drone says it has the change, nothing more goes.
    server.on_status(peer, cs.CatalogueStatus(cs.CATALOGUE_SCHEMA_VERSION, 1, MODEL, 3))
    server.poll_peer(peer, 32.0)
    assert not server.push_due(peer, 40.0)


def test_a_change_larger_than_a_tunnel_packet_is_fragmented_and_joined():
    """A MAVLink TUNNEL packet (128 bytes) cannot hold a prototype: the message travels in fragments."""
    from mission.link.catalogue_link import CatalogueClient

    rng = np.random.default_rng(2)
    source = station_catalogue(rng, 3)
    server = CatalogueServer(source, mtu_bytes=128)
    catalogue = onboard(rng)
    client = CatalogueClient(catalogue)
    payloads = server.poll_peer(server.on_status(None, cs.decode_status(client.status_payload())), 0.0)
    assert len(payloads) > 3 and all(len(p) + pk.OVERHEAD_BYTES <= 128 for p in payloads)
    by_message: dict[int, list[bytes]] = {}
    for payload in payloads:
        by_message.setdefault(cs.decode_fragment(payload).message_id, []).append(payload)
    assert any(len(group) > 1 for group in by_message.values())
    for group in by_message.values():
        for payload in reversed(group):  # fragments reordered on the way
            client.receive(payload, 1.0)
    assert client.in_step
    _assert_in_step(catalogue, source, {"shipped:0", "shipped:1", "shipped:2"})


def test_malformed_and_newer_schema_payloads():
    rng = np.random.default_rng(3)
    server = CatalogueServer(station_catalogue(rng, 2), mtu_bytes=1200)
    status = cs.CatalogueStatus(1, 0, MODEL)
    (payload,) = server.poll_peer(server.on_status(None, status), 0.0)
    for cut in range(1, len(payload)):
        with pytest.raises(pk.PacketError) as error:
            fragment = cs.decode_fragment(payload[:cut])
            cs.decode_message(fragment.data)
        assert error.value.reason == "malformed"
    with pytest.raises(cs.CatalogueSyncError, match="schema 2"):
        cs.decode_fragment(bytes([2]) + payload[1:])
    with pytest.raises(pk.PacketError):
        cs.decode_status(cs.encode_status(status) + b"x")


# -- the link ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mtu_bytes", [255, 128])  # a 57.6 kbit/s radio; a MAVLink TUNNEL (fragments)
def test_drone_converges_to_the_station_catalogue_over_10pct_loss_alongside_sightings(tmp_path, mtu_bytes):
    """40 species (renamed, re-embedded and removed ones, some while the drone catches up), 20 sightings."""
    rng = np.random.default_rng(4)
    source = station_catalogue(rng, 40)
    source.add("gbif:1003", unit(rng), scientific_name="Genus species3 renamed")
    source.add("gbif:1007", None, removed=True)
    catalogue = onboard(rng)
    outbox = Outbox(tmp_path / "outbox.db")
    sightings = [make_sighting(rng, i, burst=1, burst_px=24) for i in range(20)]
    for s in sightings:
        outbox.put(s)
    inbox = MemoryInbox()
    config = SenderConfig.radio(rate_bps=57600.0, mtu_bytes=mtu_bytes)
    sender = DroneSender(outbox, KEY, config, catalogue=catalogue)
    receiver = StationReceiver(inbox, KEY, mtu_bytes=mtu_bytes, catalogue=source)
    up, down = _channels(5, **RADIO_PROFILE)
    mid_sync: list[int] = []

    def done(now: float) -> bool:
        if now > 1.5 and not mid_sync:  # the station changes its catalogue while the drone catches up
            mid_sync.append(catalogue.revision)
            for species in ("gbif:1001", "gbif:1038"):
                source.add(species, unit(rng), scientific_name="Genus species re-embedded")
            source.add("gbif:1039", None, removed=True)
            source.add("gbif:late", unit(rng), scientific_name="Genus species late")
        return sender.catalogue_in_step() and sender.idle()

    result = run_link(sender, receiver, up, down, until_s=300.0, stop_when=done)
    assert result.delivered_all, (sender.stats, receiver.stats)
    assert 0 < mid_sync[0] < 40, "the changes came while the drone was catching up"
    assert result.sim_time_s < 60.0
    assert down.stats["lost"] > 0 and up.stats["lost"] > 0, "the link lost packets both ways"
    assert sender.stats["catalogue_gap"] > 0, "catalogue packets were lost and sent again"
    _assert_in_step(catalogue, source, {"shipped:0", "shipped:1", "shipped:2"})
    assert "gbif:1007" not in catalogue.checker.names and "gbif:1039" not in catalogue.checker.species_ids
    assert catalogue.checker.names["gbif:1003"].scientific_name == "Genus species3 renamed"
    assert set(inbox.parts) == {(s.sighting_id, i) for s in sightings for i in range(len(s.parts()))}
    assert outbox.pending_count() == 0
    # In step, the drone's periodic status gets only the short "in step" answer: no change is sent again.
    sent = receiver.stats["catalogue_packets_sent"]
    run_link(sender, receiver, up, down, until_s=result.sim_time_s + 30.0, start_s=result.sim_time_s,
             stop_when=lambda now: False)  # fmt: skip
    assert sender.stats["catalogue_status_sent"] > 3 and receiver.stats["catalogue_packets_sent"] == sent
    outbox.close()


def test_a_species_confirmed_mid_flight_is_known_after_the_next_contact(tmp_path):
    """The issue's figure: novel before the station confirms it, known by the drone after its next contact."""
    rng = np.random.default_rng(6)
    source = station_catalogue(rng, 5)
    catalogue = onboard(rng)
    outbox = Outbox(tmp_path / "outbox.db")
    for i in range(30):
        outbox.put(make_sighting(rng, i, burst=2, burst_px=32))
    sender = DroneSender(outbox, KEY, RADIO, catalogue=catalogue)
    receiver = StationReceiver(MemoryInbox(), KEY, mtu_bytes=RADIO.mtu_bytes, catalogue=source)
    up, down = _channels(7, **RADIO_PROFILE)
    result = run_link(sender, receiver, up, down, until_s=60.0, stop_when=lambda now: now > 8.0)
    assert sender.catalogue_in_step() and not sender.idle(), "in step, sightings still in transfer"
    newcomer = unit(rng)
    seen = detections([near(rng, newcomer) for _ in range(5)])
    assert all(m.novel for m in catalogue.checker.match(seen)), "novel before the station knows it"
    revision = catalogue.revision
    source.add("gbif:new", newcomer, scientific_name="Genus novus", vernacular_name="newcomer")
    t0 = result.sim_time_s
    result = run_link(sender, receiver, up, down, until_s=t0 + 60.0, start_s=t0,
                      stop_when=lambda now: catalogue.revision > revision)  # fmt: skip
    assert result.delivered_all and result.sim_time_s < 10.0, "reached the drone at its next contact"
    matches = catalogue.checker.match(seen)
    assert all(not m.novel and m.species_id == "gbif:new" for m in matches)
    assert catalogue.checker.names["gbif:new"].vernacular_name == "newcomer"
    assert catalogue.changes_since(revision)[0].species_id == "gbif:new"
    assert run_link(
        sender, receiver, up, down, until_s=t0 + 600.0, start_s=t0 + result.sim_time_s
    ).delivered_all
    outbox.close()


def _in_step_pair(tmp_path, seed: int):
    rng = np.random.default_rng(seed)
    source = station_catalogue(rng, 4)
    catalogue = onboard(rng)
    outbox = Outbox(tmp_path / "outbox.db")
    sender = DroneSender(outbox, KEY, catalogue=catalogue)
    receiver = StationReceiver(MemoryInbox(), KEY, catalogue=source)
    up, down = _channels(seed)
    captured: list[bytes] = []
    original = down.send
    down.send = lambda data, now: (captured.append(data), original(data, now))[1]
    assert run_link(
        sender, receiver, up, down, until_s=30.0, stop_when=lambda now: sender.catalogue_in_step()
    ).delivered_all
    return rng, source, catalogue, sender, receiver, captured, (up, down, outbox)


def test_a_newer_schema_update_is_refused_with_a_reason_and_not_applied(tmp_path, caplog):
    rng, source, catalogue, sender, receiver, _, (up, down, outbox) = _in_step_pair(tmp_path, 8)
    before = catalogue.snapshot()
    source.add("gbif:future", unit(rng))
    payloads = receiver.catalogue.poll_peer(next(p.catalogue for p in receiver._peers.values()), 100.0)
    assert payloads
    with caplog.at_level(logging.WARNING):
        for payload in payloads:
            newer = bytes([cs.CATALOGUE_SCHEMA_VERSION + 1]) + payload[1:]
            sender.receive(receiver.codec.encode(pk.CATALOGUE, sender.codec.session, newer), 100.0)
    assert catalogue.snapshot() == before and "gbif:future" not in catalogue.checker.species_ids
    assert sender.stats["catalogue_refused"] == len(payloads)
    assert "schema 2" in sender.catalogue.refused and "not applied" in sender.catalogue.refused
    assert sum("schema 2" in r.getMessage() for r in caplog.records) == 1, "logged once, not per packet"
    # A station speaking the drone's schema is then taken up.
    taken = run_link(sender, receiver, up, down, until_s=200.0, start_s=100.0,
                     stop_when=lambda now: "gbif:future" in catalogue.checker.species_ids)  # fmt: skip
    assert taken.delivered_all
    outbox.close()


def test_tampered_replayed_and_garbage_catalogue_packets_are_dropped_and_counted(tmp_path):
    rng, source, catalogue, sender, receiver, captured, (_, _, outbox) = _in_step_pair(tmp_path, 9)
    catalogue_packets = [d for d in captured if d[0] & 0x0F == pk.CATALOGUE]
    assert catalogue_packets
    before = catalogue.snapshot()
    stats = dict(sender.stats)
    for data in catalogue_packets:
        sender.receive(data, 50.0)  # replayed
        tampered = bytearray(data)
        tampered[-20] ^= 0x40
        sender.receive(bytes(tampered), 50.0)
    garbage = receiver.codec.encode(pk.CATALOGUE, sender.codec.session, b"\x01\x00\x09\x00\x01not a message")
    sender.receive(garbage, 50.0)
    assert sender.stats["replayed"] - stats.get("replayed", 0) == len(catalogue_packets)
    assert sender.stats["bad_auth"] - stats.get("bad_auth", 0) == len(catalogue_packets)
    assert sender.stats["malformed"] - stats.get("malformed", 0) == 1
    assert catalogue.snapshot() == before
    # Forged statuses from a drone without the key are not answered.
    forger = pk.PacketCodec(bytes(32))
    receiver.receive(forger.encode(pk.CATALOGUE_STATUS, receiver.codec.session, b"\x01"), ("x", 1), 60.0)
    assert receiver.stats["bad_auth"] == 1 and all(addr != ("x", 1) for _, addr in receiver.poll(60.0))
    outbox.close()


def test_a_station_without_a_catalogue_and_a_drone_without_one_still_move_sightings(tmp_path):
    rng = np.random.default_rng(10)
    outbox = Outbox(tmp_path / "outbox.db")
    for i in range(3):
        outbox.put(make_sighting(rng, i))
    catalogue = onboard(rng)
    sender = DroneSender(outbox, KEY, catalogue=catalogue)
    up, down = _channels(11)
    assert run_link(sender, StationReceiver(MemoryInbox(), KEY), up, down, until_s=30.0).delivered_all
    assert not sender.catalogue_in_step() and sender.catalogue.station_revision is None
    outbox.close()
    outbox = Outbox(tmp_path / "outbox2.db")
    outbox.put(make_sighting(rng, 9))
    plain = DroneSender(outbox, KEY)
    receiver = StationReceiver(MemoryInbox(), KEY, catalogue=station_catalogue(rng, 2))
    assert run_link(plain, receiver, up, down, until_s=60.0, start_s=30.0).delivered_all
    assert receiver.stats["catalogue_packets_sent"] == 0 and plain.catalogue_revision is None
    outbox.close()


def test_a_change_for_another_detector_is_skipped_but_counted_as_seen(tmp_path):
    rng = np.random.default_rng(12)
    source = station_catalogue(rng, 2)
    source.add("gbif:other", unit(rng, DIMS), model_version="sylvan-det-v0-other")
    source.add("gbif:mine", unit(rng))
    catalogue = onboard(rng)
    outbox = Outbox(tmp_path / "outbox.db")
    sender = DroneSender(outbox, KEY, catalogue=catalogue)
    up, down = _channels(13, loss=0.1)
    receiver = StationReceiver(MemoryInbox(), KEY, catalogue=source)
    assert run_link(
        sender, receiver, up, down, until_s=60.0, stop_when=lambda now: sender.catalogue_in_step()
    ).delivered_all
    assert "gbif:mine" in catalogue.checker.species_ids and "gbif:other" not in catalogue.checker.species_ids
    assert catalogue.revision == source.catalogue_revision()
    outbox.close()


def test_an_idle_drone_in_step_gets_a_new_species_at_its_periodic_status(tmp_path):
    """With no sightings to send, the drone's periodic status is its contact: the change follows it."""
    rng, source, catalogue, sender, receiver, _, (up, down, outbox) = _in_step_pair(tmp_path, 14)
    revision = catalogue.revision
    t0 = 40.0
    run_link(sender, receiver, up, down, until_s=t0, start_s=30.0, stop_when=lambda now: False)
    source.add("gbif:idle", unit(rng))
    result = run_link(sender, receiver, up, down, until_s=t0 + 60.0, start_s=t0,
                      stop_when=lambda now: catalogue.revision > revision)  # fmt: skip
    assert result.delivered_all and result.sim_time_s <= sender.config.catalogue_interval_s + 0.5
    assert "gbif:idle" in catalogue.checker.species_ids
    outbox.close()

"""Fuzzing (hypothesis, bounded examples): packet decoder, receiver with key-holding garbage, web API."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from detection.runtime.sighting import SightingMetadata, is_jpeg
from mission.link import packet as pk
from mission.link.receiver import StationReceiver
from mission.station import auth
from mission.station.store import StationStore
from mission.station.web import create_app
from tests.mission.link.fixtures import make_sighting

KEY = bytes(range(32))
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), database=None)


def assert_no_garbage(store: StationStore) -> None:
    """Everything stored validates: metadata against the schema, images as JPEG matching their digests."""
    for (raw,) in store.conn.execute("SELECT metadata FROM sightings"):
        SightingMetadata.model_validate_json(raw)
    for sid, part, data, digest in store.conn.execute(
        "SELECT sighting_id, part_index, data, sha256 FROM images"
    ):
        assert is_jpeg(bytes(data))
        row = store.conn.execute("SELECT metadata FROM sightings WHERE sighting_id=?", (sid,)).fetchone()
        if row:
            assert SightingMetadata.model_validate_json(row[0]).image_sha256[part - 1] == digest
    statuses = {r[0] for r in store.conn.execute("SELECT DISTINCT status FROM sightings")}
    assert statuses <= {"pending", "confirmed_new", "assigned", "rejected"}


@pytest.fixture(scope="module")
def receiver(tmp_path_factory):
    store = StationStore(tmp_path_factory.mktemp("fuzz") / "station.db", max_part_bytes=64 * 1024)
    receiver = StationReceiver(store, KEY, session=b"stationA")
    yield receiver
    store.close()


@FUZZ
@given(data=st.binary(max_size=1500))
def test_random_bytes_never_crash_or_store(receiver, data):
    receiver.receive(data, ("fuzz", 1), 0.0)
    receiver.poll(0.0)
    assert receiver.store.counts() == {"images": 0, "partial_chunks": 0, "rejected_parts": 0}


_VALID = []


def _valid_packets() -> list[bytes]:
    if not _VALID:
        codec = pk.PacketCodec(KEY, session=b"droneAAA")
        s = make_sighting(np.random.default_rng(1), 0)
        for index, part in enumerate(s.parts()):
            chunk = pk.DataChunk(s.sighting_id, index, len(part), 0, part)
            _VALID.append(codec.encode(pk.DATA, b"stationA", pk.encode_data(chunk)))
    return _VALID


EDITS = st.lists(st.tuples(st.integers(0, 2000), st.integers(1, 255)), min_size=1, max_size=8)


@FUZZ
@given(which=st.integers(0, 2), edits=EDITS, cut=st.integers(0, 3000))
def test_mutated_packets_are_dropped(receiver, which, edits, cut):
    data = bytearray(_valid_packets()[which])
    for position, xor in edits:
        data[position % len(data)] ^= xor
    mutated = bytes(data[:cut] if cut < len(data) else data)
    assume(mutated != _valid_packets()[which])
    before = dict(receiver.stats)
    receiver.receive(mutated, ("fuzz", 2), 0.0)
    receiver.poll(0.0)
    assert sum(receiver.stats.values()) == sum(before.values()) + 1, "counted once as dropped"
    assert receiver.store.counts()["images"] == 0


JSON_OBJECTS = st.builds(
    lambda d: json.dumps(d).encode(),
    st.dictionaries(
        st.text(max_size=12),
        st.one_of(st.none(), st.floats(), st.text(max_size=20), st.integers()),
        max_size=8,
    ),
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(
    ptype=st.sampled_from(pk.PACKET_TYPES),
    part=st.integers(0, 40),
    total=st.integers(0, 2**32 - 1),
    offset=st.integers(0, 2**32 - 1),
    body=st.one_of(st.binary(max_size=600), st.just(b"\xff\xd8\xff\xe0junk\xff\xd9"), JSON_OBJECTS),
    raw=st.booleans(),
)  # fmt: skip
def test_authenticated_garbage_is_rejected_not_stored(
    tmp_path_factory, ptype, part, total, offset, body, raw
):
    """Even a sender with the key cannot get malformed sightings into the review queue."""
    store = StationStore(tmp_path_factory.mktemp("auth") / "s.db", max_part_bytes=64 * 1024)
    try:
        rx = StationReceiver(store, KEY, session=b"stationB")
        codec = pk.PacketCodec(KEY)
        sid = "12345678-1234-5678-1234-567812345678"
        if raw or ptype != pk.DATA:
            payload = body
        else:
            payload = (
                pk.DATA_HEADER.pack(bytes.fromhex(sid.replace("-", "")), part % 256, total, offset) + body
            )
        rx.receive(codec.encode(ptype, b"stationB", payload), ("fuzz", 3), 0.0)
        rx.poll(0.0)
        assert store.counts().get("pending", 0) == 0
        assert_no_garbage(store)
    finally:
        store.close()


@pytest.fixture(scope="module")
def web(tmp_path_factory):
    store = StationStore(tmp_path_factory.mktemp("web") / "station.db")
    auth.add_user(store, "ana", "fuzzing password")
    store.add_species("sp-1", "Gentiana lutea")
    s = make_sighting(np.random.default_rng(2), 0)
    store.add_chunks([pk.DataChunk(s.sighting_id, i, len(p), 0, p) for i, p in enumerate(s.parts())])
    client = create_app(store).test_client()
    page = client.get("/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    client.post("/login", data={"username": "ana", "password": "fuzzing password", "csrf_token": token})
    csrf = re.search(r'name="csrf_token" value="([^"]+)"', client.get("/").get_data(as_text=True)).group(1)
    yield store, client, csrf, s.sighting_id
    store.close()


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=30)),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=12,
)


@FUZZ
@given(
    body=st.one_of(json_values, st.fixed_dictionaries({
        "action": st.one_of(st.sampled_from(["confirm_new", "assign", "reject", ""]), st.text(max_size=10)),
        "species_id": st.one_of(st.none(), st.just("sp-1"), st.text(max_size=10), st.integers()),
        "scientific_name": st.one_of(st.none(), st.text(max_size=300)),
        "note": st.one_of(st.none(), st.text(max_size=50), st.lists(st.integers())),
    })),
    target=st.one_of(st.none(), st.text(max_size=40)),
    query=st.text(max_size=30),
)  # fmt: skip
def test_web_api_survives_malformed_input(web, body, target, query):
    store, client, csrf, sid = web
    sighting = sid if target is None else target
    response = client.post(f"/api/sightings/{sighting}/decision", json=body, headers={"X-CSRF-Token": csrf})
    assert response.status_code < 500
    assert client.get("/api/sightings", query_string={"status": query, "limit": query}).status_code < 500
    assert client.get(f"/sightings/{sighting}").status_code < 500
    assert (
        client.post(f"/sightings/{sighting}/decision", data={"action": query, "csrf_token": csrf}).status_code
        < 500
    )
    assert_no_garbage(store)
    for decision in store.get_sighting(sid)["decisions"]:
        assert decision["username"] == "ana" and decision["action"] in ("confirm_new", "assign", "reject")

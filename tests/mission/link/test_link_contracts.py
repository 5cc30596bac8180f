"""The link's contracts: it imports nothing of the station, its receiver needs only the Inbox protocol, its
errors sit on the one root, and key files round-trip."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mapping.errors import LinkError, SylvanError
from mission.link import packet as pk
from mission.link.inbox import ChunkResult
from mission.link.keys import read_key_file, write_key_file
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_link
from mission.link.outbox import Outbox, OutboxError, OutboxFullError, SightingTooLargeError
from mission.link.receiver import StationReceiver
from mission.link.schema import LinkStoreError, LinkStoreFullError, SchemaVersionError
from mission.link.sender import DroneSender
from tests.mission.link.fixtures import make_sighting

KEY = bytes(range(32))
LINK_MODULES = (
    "packet", "keys", "schema", "outbox", "sender", "inbox", "receiver", "transports", "drone_link",
    "lossy_channel", "send", "cli", "catalogue_sync", "catalogue_link",
)  # fmt: skip


class MemoryInbox:
    """An Inbox in a dict: chunks reassembled by offset; a part is done once its bytes are contiguous."""

    max_part_bytes = 1 << 20

    def __init__(self, full: bool = False) -> None:
        self.full = full
        self.parts: dict[tuple[str, int], bytes] = {}
        self._chunks: dict[tuple[str, int], dict[int, bytes]] = {}

    def part_status(self, sighting_id: str, part_index: int) -> int | None:
        return pk.STATUS_OK if (sighting_id, part_index) in self.parts else None

    def add_chunks(self, chunks: list[pk.DataChunk]) -> list[ChunkResult]:
        if self.full:
            raise LinkStoreFullError("memory inbox is full")
        results = []
        for chunk in chunks:
            key = (chunk.sighting_id, chunk.part_index)
            if key not in self.parts:
                pieces = self._chunks.setdefault(key, {})
                pieces[chunk.offset] = chunk.data
                data = b"".join(pieces[offset] for offset in sorted(pieces))
                if len(data) == chunk.total:
                    self.parts[key] = data
            results.append(ChunkResult(chunk, key in self.parts))
        return results


def _channels(seed: int, **kwargs) -> tuple[SimChannel, SimChannel]:
    profile = ChannelProfile(**kwargs)
    up = SimChannel(profile, np.random.default_rng(seed))
    return up, SimChannel(profile, np.random.default_rng(seed + 1))


def test_the_link_imports_nothing_of_the_station():
    modules = ", ".join(f"mission.link.{name}" for name in LINK_MODULES)
    code = (
        f"import sys, {modules}\n"
        "bad = sorted(m for m in sys.modules if m.startswith('mission.station'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_receiver_delivers_into_any_inbox(tmp_path):
    """A lossy link into an in-memory inbox: every part arrives byte-identical, the outbox empties."""
    rng = np.random.default_rng(21)
    sightings = [make_sighting(rng, i, burst=2, burst_px=48) for i in range(30)]
    outbox = Outbox(tmp_path / "outbox.db")
    for s in sightings:
        outbox.put(s)
    inbox = MemoryInbox()
    up, down = _channels(3, loss=0.2, jitter_s=0.05)
    result = run_link(DroneSender(outbox, KEY), StationReceiver(inbox, KEY, mtu_bytes=400), up, down, 300.0)
    assert result.delivered_all
    expected = {(s.sighting_id, i): part for s in sightings for i, part in enumerate(s.parts())}
    assert inbox.parts == expected
    assert outbox.pending_count() == 0
    outbox.close()


def test_a_full_inbox_acknowledges_nothing(tmp_path):
    rng = np.random.default_rng(22)
    outbox = Outbox(tmp_path / "outbox.db")
    for i in range(5):
        outbox.put(make_sighting(rng, i))
    receiver = StationReceiver(MemoryInbox(full=True), KEY)
    up, down = _channels(4)
    result = run_link(DroneSender(outbox, KEY), receiver, up, down, until_s=10.0)
    assert not result.delivered_all
    assert receiver.stats["store_full"] > 0 and receiver.stats["parts_done"] == 0
    assert outbox.pending_count() == 5 * 3, "every part of every sighting is still queued"
    outbox.close()


@pytest.mark.parametrize(
    ("error", "bases"),
    [
        (OutboxError, (LinkStoreError, RuntimeError)),
        (OutboxFullError, (OutboxError, LinkStoreFullError, RuntimeError)),
        (SightingTooLargeError, (OutboxError, ValueError)),
        (SchemaVersionError, (LinkStoreError, ValueError)),
        (LinkStoreFullError, (LinkStoreError, RuntimeError)),
        (pk.PacketError, (ValueError,)),
    ],
)
def test_link_errors_sit_on_the_link_area(error, bases):
    assert issubclass(error, LinkError) and issubclass(error, SylvanError)
    for base in bases:
        assert issubclass(error, base), base


def test_packet_error_keeps_its_reason_and_message():
    error = pk.PacketError("bad_auth", "authentication tag mismatch")
    assert error.reason == "bad_auth" and str(error) == "authentication tag mismatch"


def test_key_file_round_trip_and_errors(tmp_path):
    key = pk.new_key()
    path = write_key_file(key, tmp_path / "link.key")
    assert read_key_file(path) == key
    assert path.stat().st_mode & 0o777 == 0o600
    (tmp_path / "bad.key").write_text("not hex\n")
    with pytest.raises(ValueError, match="bad.key"):
        read_key_file(tmp_path / "bad.key")
    with pytest.raises(FileNotFoundError):
        read_key_file(tmp_path / "missing.key")

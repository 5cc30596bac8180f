"""Outbox: priority order, idempotence, persistence, crash safety (SIGKILL), full disk, schema version."""

from __future__ import annotations

import hashlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from detection.runtime.sighting import Sighting, SightingMetadata
from mission.link.outbox import Outbox, OutboxFullError, SightingTooLargeError
from mission.link.schema import SchemaVersionError
from tests.mission.link.fixtures import make_sighting, small_jpeg

ROOT = Path(__file__).resolve().parents[3]


def test_priority_metadata_then_thumbnails_then_bursts_novel_first_in_each(tmp_path):
    rng = np.random.default_rng(0)
    known = [make_sighting(rng, i, novel=False, burst=2) for i in range(3)]
    novel = [make_sighting(rng, 10 + i, novel=True, burst=2) for i in range(2)]
    with Outbox(tmp_path / "o.db") as outbox:
        for s in [known[0], novel[0], known[1], novel[1], known[2]]:
            assert outbox.put(s)
        order = [(r.sighting_id, r.part_index) for r in outbox.pending(limit=100)]
    assert len(order) == 5 * 4
    novel_ids = {s.sighting_id for s in novel}
    tiers = [min(part, 2) for _, part in order]
    assert tiers == sorted(tiers), "every metadata, then every thumbnail, then the bursts"
    for tier in (0, 1, 2):
        kinds = [sid in novel_ids for (sid, part), t in zip(order, tiers, strict=True) if t == tier]
        assert kinds == sorted(kinds, reverse=True), "novel first within a tier"
    # Oldest first within a tier.
    assert [sid for sid, part in order if part == 0] == [s.sighting_id for s in novel + known]


def test_put_is_idempotent_and_persistent(tmp_path):
    rng = np.random.default_rng(1)
    sightings = [make_sighting(rng, i) for i in range(5)]
    with Outbox(tmp_path / "o.db") as outbox:
        assert all(outbox.put(s) for s in sightings)
        assert not outbox.put(sightings[0])
        outbox.mark_delivered([(sightings[0].sighting_id, 0), (sightings[1].sighting_id, 1)])
    with Outbox(tmp_path / "o.db") as outbox:
        assert outbox.sighting_count() == 5
        assert outbox.pending_count() == 5 * 3 - 2
        for s in sightings:
            for index, data in enumerate(s.parts()):
                assert outbox.read_part(s.sighting_id, index) == data
        pending = {(r.sighting_id, r.part_index) for r in outbox.pending(100)}
        assert (sightings[0].sighting_id, 0) not in pending
        for index in range(3):
            outbox.mark_delivered([(sightings[2].sighting_id, index)])
        assert outbox.purge_delivered() == 1
        assert not outbox.put(sightings[2]), "a purged sighting stays known: no resend"


_WRITER = """
import sys, numpy as np
from mission.link.outbox import Outbox
from tests.mission.link.fixtures import make_sighting
rng = np.random.default_rng(int(sys.argv[2]))
outbox = Outbox(sys.argv[1])
i = 0
while True:
    outbox.put(make_sighting(rng, i, burst=3))
    i += 1
"""


def _count(path: Path) -> int:
    try:
        conn = sqlite3.connect(path, timeout=5)
        try:
            return conn.execute("SELECT count(*) FROM sightings").fetchone()[0]
        finally:
            conn.close()
    except sqlite3.Error:
        return 0


@pytest.mark.parametrize("seed", [1, 2])
def test_sigkill_while_writing_leaves_whole_sightings(tmp_path, seed):
    db = tmp_path / "o.db"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(db), str(seed)], env=env)
    try:
        deadline = time.monotonic() + 30
        while _count(db) < 20 + 10 * seed and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.01 * seed)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    with Outbox(db) as outbox:
        count = outbox.sighting_count()
        assert count >= 20
        conn = sqlite3.connect(db)
        ids = [r[0] for r in conn.execute("SELECT sighting_id FROM sightings")]
        conn.close()
        for sid in ids:
            meta = SightingMetadata.from_json_bytes(outbox.read_part(sid, 0))
            assert meta.part_count == 5
            for index, digest in enumerate(meta.image_sha256, start=1):
                assert hashlib.sha256(outbox.read_part(sid, index)).hexdigest() == digest
        assert outbox.pending_count() == 5 * count
        assert outbox.put(make_sighting(np.random.default_rng(99), 0)), "still writable after the crash"


@pytest.mark.parametrize("cap", ["soft", "sqlite_full"])
def test_full_disk_keeps_queue_and_raises_clear_error(tmp_path, cap):
    rng = np.random.default_rng(2)
    with Outbox(tmp_path / "o.db", max_pages=40 if cap == "soft" else None) as outbox:
        if cap == "sqlite_full":
            outbox._conn.execute("PRAGMA max_page_count=40")  # SQLite itself answers SQLITE_FULL
        stored = []
        with pytest.raises(OutboxFullError, match="full"):
            for i in range(10_000):
                s = make_sighting(rng, i, burst=4, burst_px=64)
                outbox.put(s)
                stored.append(s)
        assert len(stored) > 3
        assert outbox.sighting_count() == len(stored)
        for s in stored:
            assert outbox.read_part(s.sighting_id, len(s.parts()) - 1) == s.parts()[-1]
        if cap == "sqlite_full":
            outbox._conn.execute("PRAGMA max_page_count=1000000")  # the disk got room again
        # Delivering and purging frees room again.
        for s in stored:
            outbox.mark_delivered([(s.sighting_id, i) for i in range(len(s.parts()))])
        outbox.purge_delivered()
        assert outbox.put(make_sighting(rng, 0))


def test_newer_schema_is_refused_untouched(tmp_path):
    db = tmp_path / "o.db"
    Outbox(db).close()
    conn = sqlite3.connect(db)
    conn.execute("UPDATE schema_version SET version = 99")
    conn.commit()
    conn.close()
    before = db.read_bytes()
    with pytest.raises(SchemaVersionError, match="newer"):
        Outbox(db)
    assert db.read_bytes() == before


def test_oversized_image_rejected(tmp_path):
    rng = np.random.default_rng(3)
    big = make_sighting(rng, burst=1, burst_px=256)
    with Outbox(tmp_path / "o.db", max_image_bytes=2000) as outbox:
        with pytest.raises(SightingTooLargeError, match="part 2"):
            outbox.put(big)
        assert outbox.sighting_count() == 0


def test_sighting_validation_names_the_field():
    rng = np.random.default_rng(4)
    good = small_jpeg(rng)
    with pytest.raises(ValueError, match="lat_deg"):
        Sighting.create(t_ns=0, lat_deg=91, lon_deg=0, alt_m=0, uncertainty_m=1, novel=True,
                        thumbnail_jpeg=good)  # fmt: skip
    with pytest.raises(ValueError, match="not a JPEG"):
        Sighting.create(t_ns=0, lat_deg=0, lon_deg=0, alt_m=0, uncertainty_m=1, novel=True,
                        thumbnail_jpeg=b"\x89PNG....")  # fmt: skip
    with pytest.raises(ValueError, match="species_id"):
        Sighting.create(t_ns=0, lat_deg=0, lon_deg=0, alt_m=0, uncertainty_m=1, novel=False,
                        thumbnail_jpeg=good)  # fmt: skip
    s = Sighting.create(
        t_ns=5, lat_deg=1, lon_deg=2, alt_m=3, uncertainty_m=4, novel=True, thumbnail_jpeg=good
    )
    assert SightingMetadata.from_json_bytes(s.parts()[0]) == s.metadata
    assert s.metadata.time_utc.endswith("Z")

"""Receiving parts: chunks assembled into whole parts, each part validated, then stored (or rejected).

A part is keyed by (link id, part index): a sighting's id, an update's or a flight record's. Part 0 is a
record (:func:`detection.runtime.sighting.parse_record`: a sighting's metadata or an update, handed to
:mod:`mission.station.individuals`, or a flight, handed to :mod:`mission.station.flights`); parts 1.. are
JPEG images that must match the SHA-256 their record declares (checked when they arrive after it, or when it
arrives after them). A part that fails is recorded
in ``rejected_parts``. Every function runs inside the store's ingest transaction.
"""

from __future__ import annotations

import hashlib
import json
import logging
from datetime import UTC, datetime

from detection.runtime.sighting import (
    PART_METADATA,
    FlightRecord,
    SightingError,
    SightingMetadata,
    SightingUpdate,
    is_jpeg,
    parse_record,
)
from mission.link.packet import STATUS_OK, STATUS_REJECTED, DataChunk
from mission.station import flights, individuals
from mission.station.sql import Database

log = logging.getLogger(__name__)

FUTURE_SKEW_LIMIT_S = 300.0


def utc_now_iso() -> str:
    """The station's UTC time, ISO 8601 with microseconds and ``Z``."""
    return datetime.now(tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _parse_utc(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def part_status(db: Database, key: tuple[str, int]) -> int | None:
    """STATUS_OK / STATUS_REJECTED if the part (link id, part index) is stored or rejected, else None."""
    # One round trip (it matters on a PostgreSQL server): rejected?, stored?
    if key[1] == PART_METADATA:
        stored = (
            "(SELECT count(*) FROM sightings WHERE sighting_id=?) + "
            "(SELECT count(*) FROM updates WHERE update_id=?) + "
            "(SELECT count(*) FROM flights WHERE record_id=?)"
        )
        stored_args = (key[0], key[0], key[0])
    else:
        stored, stored_args = "SELECT count(*) FROM images WHERE sighting_id=? AND part_index=?", key
    rejected, found = db.one(
        f"SELECT (SELECT count(*) FROM rejected_parts WHERE sighting_id=? AND part_index=?), ({stored})",
        (*key, *stored_args),
    )
    if rejected:
        return STATUS_REJECTED
    return STATUS_OK if found else None


def add_chunk(db: Database, key: tuple[str, int], chunk: DataChunk, max_part_bytes: int) -> int | None:
    """Keep a chunk; the part's status once it is whole (stored or rejected), else None."""
    if chunk.total > max_part_bytes:
        return reject(db, key, f"part of {chunk.total} bytes over the {max_part_bytes}-byte limit")
    if chunk.offset == 0 and len(chunk.data) == chunk.total:
        return complete_part(db, key, chunk.data)
    row = db.one("SELECT total FROM chunks WHERE sighting_id=? AND part_index=? LIMIT 1", key)
    if row is not None and row[0] != chunk.total:
        log.warning("chunk of %s declares %d bytes, earlier chunks %d: dropped", key, chunk.total, row[0])
        return None
    db.execute(
        'INSERT INTO chunks (sighting_id, part_index, "offset", total, data) VALUES (?,?,?,?,?) '
        "ON CONFLICT DO NOTHING",
        (*key, chunk.offset, chunk.total, chunk.data),
    )
    rows = db.all(
        'SELECT "offset", data FROM chunks WHERE sighting_id=? AND part_index=? ORDER BY "offset"', key
    )
    buffer, covered = bytearray(), 0
    for offset, data in rows:
        if offset > covered:
            return None  # a gap: not complete yet
        end = offset + len(data)
        if end > covered:
            buffer += data[covered - offset :]
            covered = end
    if covered < chunk.total:
        return None
    db.execute("DELETE FROM chunks WHERE sighting_id=? AND part_index=?", key)
    return complete_part(db, key, bytes(buffer))


def reject(db: Database, key: tuple[str, int], reason: str) -> int:
    """Record a part as rejected (the reason is logged and kept); STATUS_REJECTED."""
    log.warning("rejected part %s: %s", key, reason)
    db.execute(
        "INSERT INTO rejected_parts (sighting_id, part_index, reason, received_utc) VALUES (?,?,?,?) "
        "ON CONFLICT DO NOTHING",
        (*key, reason, utc_now_iso()),
    )
    return STATUS_REJECTED


def complete_part(db: Database, key: tuple[str, int], data: bytes) -> int:
    """Validate and store a whole part: a record (part 0) or an image; its status."""
    link_id, part_index = key
    now = utc_now_iso()
    if part_index == PART_METADATA:
        try:
            record = parse_record(data)
        except SightingError as error:
            return reject(db, key, str(error)[:500])
        if (record.sighting_id if isinstance(record, SightingMetadata) else record.link_id) != link_id:
            return reject(db, key, f"{record.record} id differs from the packet's")
        if isinstance(record, FlightRecord):
            refused = flights.store_flight(db, record, data, now)
            return STATUS_OK if refused is None else reject(db, key, refused)
        # Individuals are applied and merged one transaction at a time (see individuals.py).
        db.lock_keys([individuals.MERGE_LOCK])
        if isinstance(record, SightingUpdate):
            refused = individuals.store_update(db, record, data, now)
            if refused is not None:
                return reject(db, key, refused)
            check_images(db, link_id, [record.photo_sha256] if record.photo_sha256 else [])
            return STATUS_OK
        skew_s = (_parse_utc(record.time_utc) - _parse_utc(now)).total_seconds()
        individuals.insert_sighting(db, record, data, now, skew_s, skew_s > FUTURE_SKEW_LIMIT_S)
        if skew_s > FUTURE_SKEW_LIMIT_S:
            log.warning("sighting %s is dated %.0f s in the future: drone clock skew", link_id, skew_s)
        check_images(db, link_id, record.image_sha256)
        return STATUS_OK
    if not is_jpeg(data):
        return reject(db, key, "image part is not a JPEG")
    digest = hashlib.sha256(data).hexdigest()
    declared = declared_images(db, link_id)
    if declared is not None and (part_index > len(declared) or declared[part_index - 1] != digest):
        return reject(db, key, "image does not match the SHA-256 in the metadata")
    db.execute(
        "INSERT INTO images (sighting_id, part_index, data, sha256, received_utc) VALUES (?,?,?,?,?) "
        "ON CONFLICT DO NOTHING",
        (link_id, part_index, data, digest, now),
    )
    return STATUS_OK


def declared_images(db: Database, link_id: str) -> list[str] | None:
    """The image digests (parts 1..) the record of ``link_id`` declares, or None before it arrived."""
    row = db.one("SELECT metadata FROM sightings WHERE sighting_id=?", (link_id,))
    if row is not None:
        return list(json.loads(row[0])["image_sha256"])
    row = db.one("SELECT metadata FROM updates WHERE update_id=?", (link_id,))
    if row is not None:
        digest = json.loads(row[0]).get("photo_sha256")
        return [digest] if digest else []
    return None


def check_images(db: Database, link_id: str, declared: list[str]) -> None:
    """Images that arrived before their record must match it; mismatches are removed and logged."""
    for part_index, digest in db.all("SELECT part_index, sha256 FROM images WHERE sighting_id=?", (link_id,)):
        if part_index > len(declared) or declared[part_index - 1] != digest:
            log.error("image %s/%d does not match its metadata: removed", link_id, part_index)
            db.execute("DELETE FROM images WHERE sighting_id=? AND part_index=?", (link_id, part_index))
            reject(db, (link_id, part_index), "image did not match the metadata")

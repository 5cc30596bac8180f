"""Individuals at the station: a sighting is an individual's first record, updates refine it, and the
reports of one animal from several drones are merged into one.

The functions here run inside the store's ingest transaction, after it has taken the ``merge`` lock key
(so two station processes on one PostgreSQL database apply and merge one individual at a time, in the same
order): :func:`insert_sighting` and :func:`store_update` are called by
:meth:`~mission.station.store.StationStore.add_chunks` for each whole part 0.

Rules:

- Updates are kept in ``updates`` (one row per update id, so a repeat changes nothing). An individual's row
  takes the state of the highest revision stored for it (position, uncertainty, covariance, label, scores,
  embedding, last seen, observations, ``revision``); an older or repeated update changes nothing, an update
  that arrives before its sighting is applied when the sighting arrives. Updates never touch a reviewer's
  decision (status, scientific name): their label is the drone's guess.
- A new individual is merged into one of another drone (whose group holds nothing of the new one's drone)
  when it lies within the gate of :func:`~mission.station.fusion.gate_m`, has the same label (same
  species, or both novel; for an individual a reviewer confirmed or assigned, the species the reviewer
  gave it) and, where both have embeddings under one ``model_version``, a cosine
  similarity of at least 0.7. The nearest such (by distance over gate, then id) survives; the new row
  gets ``status='merged'`` and ``merged_into``. The survivor's shown position is the inverse-covariance
  fusion of its own latest state and every member's, recomputed whenever one of them changes.
"""

from __future__ import annotations

import json
import logging

import numpy as np

from detection.runtime.sighting import SightingMetadata, SightingUpdate
from mission.station import fusion
from mission.station.sql import Database

log = logging.getLogger(__name__)

MERGE_LOCK = "merge"
METRES_PER_DEG_LAT = 110_000.0  # a little under the true ~111 km: the latitude prefilter errs wide
_POSITION = ("lat_deg", "lon_deg", "alt_m", "uncertainty_m", "covariance_en_m2")


def embedding_blob(embedding: list[float]) -> bytes | None:
    """An embedding as float32 bytes (None for an empty one)."""
    return np.asarray(embedding, np.float32).tobytes() if embedding else None


def embedding_list(blob: bytes | None) -> list[float]:
    """The float32 bytes of :func:`embedding_blob` as a list (empty for None)."""
    return np.frombuffer(bytes(blob), np.float32).tolist() if blob else []


def insert_sighting(
    db: Database, meta: SightingMetadata, data: bytes, now: str, skew_s: float, clock_suspect: bool
) -> bool:
    """Store a sighting's metadata (once), apply its waiting updates and merge it; True if it was new.

    Args:
        meta, data: the parsed part 0 and its bytes (kept as sent).
        now: the station's UTC time (ISO 8601), the time received.
        skew_s: how far (s) the sighting's UTC time lies ahead of the station's; ``clock_suspect`` when
            too far.
    """
    cursor = db.execute(
        "INSERT INTO sightings (sighting_id, drone_id, metadata, t_ns, time_utc, lat_deg, lon_deg, alt_m, "
        "uncertainty_m, species_id, novel, scores, model_version, part_count, received_utc, clock_skew_s, "
        "clock_suspect, revision, first_seen_t_ns, last_seen_t_ns, observations, covariance_en_m2, "
        "embedding, flight_id) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) "
        "ON CONFLICT DO NOTHING",
        (
            meta.sighting_id, meta.drone_id, data.decode(), meta.t_ns, meta.time_utc, meta.lat_deg,
            meta.lon_deg, meta.alt_m, meta.uncertainty_m, meta.species_id, int(meta.novel),
            json.dumps(meta.scores), meta.model_version, meta.part_count, now, skew_s, int(clock_suspect),
            0, meta.first_seen_t_ns if meta.first_seen_t_ns is not None else meta.t_ns,
            meta.last_seen_t_ns if meta.last_seen_t_ns is not None else meta.t_ns, meta.observations,
            json.dumps(meta.covariance_en_m2) if meta.covariance_en_m2 else None,
            embedding_blob(meta.embedding), meta.flight_id,
        ),
    )  # fmt: skip
    if cursor.rowcount == 0:
        return False
    apply_latest_update(db, meta.sighting_id)
    merge_new(db, meta.sighting_id)
    return True


def store_update(db: Database, update: SightingUpdate, data: bytes, now: str) -> str | None:
    """Store an update (once) and apply it if its individual is known; the reason when it is refused."""
    row = db.one("SELECT drone_id FROM sightings WHERE sighting_id=?", (update.sighting_id,))
    if row is not None and row[0] != update.drone_id:
        return f"update from drone {update.drone_id!r} names an individual of drone {row[0]!r}"
    cursor = db.execute(
        "INSERT INTO updates (update_id, sighting_id, drone_id, revision, metadata, received_utc) "
        "VALUES (?,?,?,?,?,?) ON CONFLICT DO NOTHING",
        (update.update_id, update.sighting_id, update.drone_id, update.revision, data.decode(), now),
    )
    if cursor.rowcount and row is not None:
        apply_latest_update(db, update.sighting_id)
    return None


def apply_latest_update(db: Database, sighting_id: str) -> None:
    """Give the individual the state of its highest stored revision, if above the one it has."""
    row = db.one("SELECT drone_id, revision, merged_into FROM sightings WHERE sighting_id=?", (sighting_id,))
    if row is None:
        return
    drone_id, revision, merged_into = row
    best = db.one(
        "SELECT metadata FROM updates WHERE sighting_id=? AND drone_id=? AND revision>? "
        "ORDER BY revision DESC, update_id LIMIT 1",
        (sighting_id, drone_id, revision),
    )
    if best is None:
        return
    update = json.loads(best[0])
    # An update without an embedding keeps the one the individual has.
    db.execute(
        "UPDATE sightings SET lat_deg=?, lon_deg=?, alt_m=?, uncertainty_m=?, covariance_en_m2=?, "
        "species_id=?, novel=?, scores=?, embedding=COALESCE(?, embedding), last_seen_t_ns=?, "
        "observations=?, revision=? WHERE sighting_id=?",
        (
            update["lat_deg"], update["lon_deg"], update["alt_m"], update["uncertainty_m"],
            json.dumps(update["covariance_en_m2"]) if update.get("covariance_en_m2") else None,
            update.get("species_id"), int(update["novel"]), json.dumps(update.get("scores") or {}),
            embedding_blob(update.get("embedding") or []), update["last_seen_t_ns"], update["observations"],
            update["revision"], sighting_id,
        ),
    )  # fmt: skip
    fuse_group(db, merged_into or sighting_id)


def own_position(db: Database, sighting_id: str) -> dict:
    """An individual's own latest position (not fused): from the update of its revision, or its sighting."""
    metadata, revision, drone_id = db.one(
        "SELECT metadata, revision, drone_id FROM sightings WHERE sighting_id=?", (sighting_id,)
    )
    record = None
    if revision:
        record = db.one(
            "SELECT metadata FROM updates WHERE sighting_id=? AND drone_id=? AND revision=? "
            "ORDER BY update_id LIMIT 1",
            (sighting_id, drone_id, revision),
        )
    state = json.loads(record[0] if record else metadata)
    return {key: state.get(key) for key in _POSITION}


def members(db: Database, survivor_id: str) -> list[str]:
    """The ids merged into an individual, in id order."""
    return [r[0] for r in db.all("SELECT sighting_id FROM sightings WHERE merged_into=? ORDER BY sighting_id",
                                 (survivor_id,))]  # fmt: skip


def fuse_group(db: Database, survivor_id: str) -> None:
    """Set the survivor's shown position from its own latest state and its members' (fused)."""
    group = [survivor_id, *members(db, survivor_id)]
    positions = [own_position(db, sighting_id) for sighting_id in group]
    shown = fusion.fuse(positions) if len(positions) > 1 else positions[0]
    cov = shown.get("covariance_en_m2")
    db.execute(
        "UPDATE sightings SET lat_deg=?, lon_deg=?, alt_m=?, uncertainty_m=?, covariance_en_m2=? "
        "WHERE sighting_id=?",
        (shown["lat_deg"], shown["lon_deg"], shown["alt_m"], shown["uncertainty_m"],
         json.dumps(cov) if cov else None, survivor_id),
    )  # fmt: skip


MERGEABLE = "('pending', 'confirmed_new', 'assigned')"  # statuses an individual may be merged into


def _label_clause(novel: bool, species_id: str | None) -> tuple[str, tuple]:
    return ("novel=1", ()) if novel else ("novel=0 AND species_id=?", (species_id,))


def merge_new(db: Database, sighting_id: str) -> str | None:
    """Merge a just-stored individual into one of another drone, if one matches; the survivor.

    The other may be pending with the same label, or reviewed (confirmed new or assigned) as the species
    the new one carries.
    """
    new = db.dicts(
        "SELECT sighting_id, drone_id, lat_deg, lon_deg, uncertainty_m, species_id, novel, model_version, "
        "embedding FROM sightings WHERE sighting_id=? AND status='pending' AND merged_into IS NULL",
        (sighting_id,),
    )
    if not new:
        return None
    new = new[0]
    widest = db.one(
        f"SELECT max(uncertainty_m) FROM sightings WHERE status IN {MERGEABLE} AND merged_into IS NULL "
        "AND drone_id<>?",
        (new["drone_id"],),
    )[0]
    if widest is None:
        return None
    # Prefilter on latitude: the gate is at most max(2 m, r_new + r_widest).
    reach_deg = max(fusion.GATE_MIN_M, new["uncertainty_m"] + widest) / METRES_PER_DEG_LAT
    label, label_args = _label_clause(bool(new["novel"]), new["species_id"])
    # A pending candidate must carry the same label; a reviewed one the species the reviewer gave it (so
    # a drone that learnt a confirmed species reports its individual into the confirmed one).
    candidates = db.dicts(
        "SELECT sighting_id, lat_deg, lon_deg, uncertainty_m FROM sightings WHERE merged_into IS NULL "
        f"AND drone_id<>? AND sighting_id<>? AND ((status='pending' AND {label}) OR (status IN "
        "('confirmed_new', 'assigned') AND decided_species_id=?)) AND lat_deg BETWEEN ? AND ? "
        "ORDER BY sighting_id",
        (
            new["drone_id"], sighting_id, *label_args, None if new["novel"] else new["species_id"],
            new["lat_deg"] - reach_deg, new["lat_deg"] + reach_deg,
        ),
    )  # fmt: skip
    new_embedding = embedding_list(new["embedding"])
    best: tuple[float, str] | None = None
    for candidate in candidates:
        ratio = fusion.distance_m(new, candidate) / fusion.gate_m(new, candidate)
        if ratio > 1.0 or (best is not None and (ratio, candidate["sighting_id"]) >= best):
            continue
        if _same_appearance(db, candidate["sighting_id"], new, new_embedding):
            best = (ratio, candidate["sighting_id"])
    if best is None:
        return None
    survivor = best[1]
    db.execute(
        "UPDATE sightings SET status='merged', merged_into=? WHERE sighting_id=?", (survivor, sighting_id)
    )
    fuse_group(db, survivor)
    log.info("individual %s (%s) merged into %s", sighting_id, new["drone_id"], survivor)
    return survivor


def _same_appearance(db: Database, survivor_id: str, new: dict, new_embedding: list[float]) -> bool:
    """No member of the survivor's group is of the new one's drone, and the best comparable embedding
    similarity (same model_version and length) reaches the threshold (no comparable one: True)."""
    group = db.dicts(
        "SELECT drone_id, model_version, embedding FROM sightings WHERE sighting_id=? OR merged_into=?",
        (survivor_id, survivor_id),
    )
    if any(member["drone_id"] == new["drone_id"] for member in group):
        return False
    similarities = [
        s
        for member in group
        if member["model_version"] == new["model_version"]
        and (s := fusion.cosine(embedding_list(member["embedding"]), new_embedding)) is not None
    ]
    return not similarities or max(similarities) >= fusion.MIN_SIMILARITY


def photos(db: Database, sighting_id: str) -> list[dict]:
    """An individual's photos: its own images (part order), then its updates' (revision order).

    Each is ``{"link_id", "part_index", "source": "sighting" | "update", "revision", "box"}``, ``box`` the
    detector's box in the photo (``[x0, y0, x1, y1]`` fractions of it) or None when its record gave none;
    the bytes are :meth:`~mission.station.store.StationStore.get_image` of ``(link_id, part_index)``.
    """
    return photos_of(db, [sighting_id])[sighting_id]


BATCH = 500  # ids per IN (...) list: well under either engine's limit on parameters


def batches(ids: list[str]) -> list[list[str]]:
    """``ids`` in slices of at most :data:`BATCH`."""
    return [ids[i : i + BATCH] for i in range(0, len(ids), BATCH)]


def photos_of(db: Database, sighting_ids: list[str]) -> dict[str, list[dict]]:
    """:func:`photos` of many individuals in three queries per :data:`BATCH` (a page of the review grid)."""
    out: dict[str, list[dict]] = {sighting_id: [] for sighting_id in sighting_ids}
    for batch in batches(list(out)):
        marks = ",".join("?" * len(batch))
        own = db.all(
            f"SELECT sighting_id, part_index FROM images WHERE sighting_id IN ({marks}) "
            "ORDER BY sighting_id, part_index",
            batch,
        )
        with_images = sorted({r[0] for r in own})
        boxes = {}
        if with_images:
            records = db.all(
                f"SELECT sighting_id, metadata FROM sightings WHERE sighting_id IN "
                f"({','.join('?' * len(with_images))})",
                with_images,
            )
            boxes = {r[0]: json.loads(r[1]).get("image_boxes", []) for r in records}
        for link_id, part_index in own:
            found = boxes.get(link_id, [])
            out[link_id].append({
                "link_id": link_id, "part_index": part_index, "source": "sighting", "revision": 0,
                "box": found[part_index - 1] if 0 < part_index <= len(found) else None,
            })  # fmt: skip
        from_updates = db.all(
            "SELECT u.sighting_id, i.sighting_id, i.part_index, u.revision, u.metadata FROM images i "
            "JOIN updates u ON u.update_id = i.sighting_id JOIN sightings s ON s.sighting_id = u.sighting_id "
            f"WHERE u.sighting_id IN ({marks}) AND u.drone_id = s.drone_id "
            "ORDER BY u.sighting_id, u.revision, u.update_id, i.part_index",
            batch,
        )
        for sighting_id, link_id, part_index, revision, metadata in from_updates:
            out[sighting_id].append({
                "link_id": link_id, "part_index": part_index, "source": "update", "revision": revision,
                "box": json.loads(metadata).get("photo_box"),
            })  # fmt: skip
    return out

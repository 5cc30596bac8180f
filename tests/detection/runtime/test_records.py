"""An individual's records: the first (Sighting) and its updates, parsed from the link, applied by revision,
and bad ones refused with the field named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from detection.runtime.sighting import (
    SightingError,
    SightingMetadata,
    SightingUpdate,
    apply_update,
    parse_record,
)
from tests.mission.link.fixtures import make_sighting, small_jpeg


def update_of(sighting, revision: int, **fields) -> SightingUpdate:
    m = sighting.metadata
    base = dict(
        sighting_id=m.sighting_id, drone_id=m.drone_id, revision=revision, t_ns=m.t_ns + revision,
        last_seen_t_ns=m.t_ns + revision, observations=3 + revision, lat_deg=m.lat_deg + 1e-6 * revision,
        lon_deg=m.lon_deg, alt_m=m.alt_m, uncertainty_m=1.0 / revision, novel=m.novel,
        species_id=m.species_id,
        covariance_en_m2=[0.04, 0.0, 0.04], embedding=[0.6, 0.8],
    )  # fmt: skip
    return SightingUpdate.create(**{**base, **fields})


def test_updates_parse_back_and_apply_by_revision():
    rng = np.random.default_rng(0)
    sighting = make_sighting(rng, novel=False)
    photo = small_jpeg(rng)
    second = update_of(sighting, 2, photo_jpeg=photo)
    first = update_of(sighting, 1)
    assert parse_record(second.to_json_bytes()) == second.model_copy(update={"photo_jpeg": None})
    assert isinstance(parse_record(sighting.metadata.to_json_bytes()), SightingMetadata)
    assert second.parts() == [second.to_json_bytes(), photo] and first.parts() == [first.to_json_bytes()]
    assert second.link_id == second.update_id != sighting.link_id == sighting.sighting_id
    # The latest revision wins whatever the order they come in; an older one changes nothing.
    state = apply_update(apply_update(sighting.metadata, second), first)
    assert state.revision == 2 and state.uncertainty_m == 0.5 and state.observations == 5
    assert state.sighting_id == sighting.sighting_id and state.image_sha256 == sighting.metadata.image_sha256
    with pytest.raises(SightingError, match="is of"):
        apply_update(make_sighting(rng).metadata, first)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"embedding": [0.1, math.nan]}, "embedding"),
        ({"covariance_en_m2": [0.01, 0.5, 0.01]}, "positive semi-definite"),
        ({"covariance_en_m2": [0.01, 0.0]}, "covariance_en_m2"),
        ({"scores": {"detector": math.inf}}, "not finite"),
        ({"novel": False, "species_id": None}, "species_id is required"),
        ({"uncertainty_m": -1.0}, "uncertainty_m"),
        ({"photo_sha256": "0" * 64}, "come together"),
    ],
)
def test_bad_updates_are_refused_naming_the_field(fields, message):
    sighting = make_sighting(np.random.default_rng(1), novel=False)
    with pytest.raises(ValueError, match=message):
        update_of(sighting, 1, **fields)


def test_bad_records_on_the_link_are_refused():
    rng = np.random.default_rng(2)
    update = update_of(make_sighting(rng), 1)
    with pytest.raises(SightingError, match="unknown record kind"):
        parse_record(update.to_json_bytes().replace(b'"update"', b'"gossip"'))
    with pytest.raises(SightingError, match="update, not a sighting"):
        SightingMetadata.from_json_bytes(update.to_json_bytes())
    with pytest.raises(SightingError, match="not UTF-8 JSON"):
        parse_record(b"\xff\x00")
    with pytest.raises(ValueError, match="photo does not match"):
        SightingUpdate(
            **{**update.model_dump(), "photo_sha256": "0" * 64, "photo_size": 4}, photo_jpeg=small_jpeg(rng)
        )
    meta = make_sighting(rng).metadata.model_dump()
    with pytest.raises(ValueError, match="last_seen_t_ns is before"):
        SightingMetadata(**{**meta, "first_seen_t_ns": 10, "last_seen_t_ns": 5})

"""The detection runtime's errors are Sylvan detection errors and still ValueErrors at a boundary."""

from __future__ import annotations

import pytest

from detection.runtime.catalogue import Catalogue, CatalogueError
from detection.runtime.checkpoints import CheckpointError, load_checkpoint
from detection.runtime.sighting import SightingError, SightingMetadata
from mapping.errors import DetectionError, SylvanError


def test_checkpoint_catalogue_and_sighting_errors_share_the_detection_root(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError) as checkpoint:
        load_checkpoint(garbage)
    not_a_catalogue = tmp_path / "catalogue.sqlite"
    not_a_catalogue.write_bytes(b"not an SQLite file" * 10)
    with pytest.raises(CatalogueError) as catalogue:
        Catalogue.open(not_a_catalogue, create=False)
    with pytest.raises(SightingError) as sighting:
        SightingMetadata.from_json_bytes(b"[1, 2]")
    for error in (checkpoint.value, catalogue.value, sighting.value):
        assert isinstance(error, DetectionError) and isinstance(error, SylvanError)
        assert isinstance(error, ValueError)  # callers that catch ValueError keep working

"""Fixtures for the detection tests: a tiny rendered dataset and the shipped weights."""

from __future__ import annotations

from pathlib import Path

import pytest

from detection.runtime.checkpoints import default_weights_path
from detection.training.dataset import RenderConfig, build_dataset

TINY = RenderConfig(width_px=160, height_px=120, views_per_world=6, specimens_per_world=10)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """Views of train world 0 and validation world 4 at 160x120."""
    root = tmp_path_factory.mktemp("tiny_dataset")
    build_dataset(root, [0, 4], TINY, progress=False)
    return root


@pytest.fixture(scope="session")
def shipped_detector():
    from detection.runtime.detector import SpeciesDetector

    path = default_weights_path()
    if not path.is_file():
        pytest.fail(f"shipped checkpoint {path} is missing (python -m detection.training.reproduce)")
    return SpeciesDetector.load(path)

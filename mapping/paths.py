"""Where Sylvan finds the shared real data and its own generated caches."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    """The real recorded data folder: ``$SYLVAN_DATA_DIR``, else ``../shared/data`` beside the repository.

    The folder may not exist (a user's fresh clone); callers check.
    """
    env = os.environ.get("SYLVAN_DATA_DIR")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def cache_dir() -> Path:
    """A writable folder for generated assets (textures, meshes): ``$SYLVAN_CACHE_DIR`` or ~/.cache/sylvan."""
    path = Path(os.environ.get("SYLVAN_CACHE_DIR", Path.home() / ".cache" / "sylvan"))
    path.mkdir(parents=True, exist_ok=True)
    return path

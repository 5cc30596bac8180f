"""Shared fixtures: access to ../shared/data with skip-or-fail semantics."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mapping.paths import shared_data_dir


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data folder. Skips when absent, fails instead when SYLVAN_REQUIRE_DATA=1 (CI)."""
    path = shared_data_dir()
    if not path.is_dir():
        message = f"real data folder {path} is missing"
        if os.environ.get("SYLVAN_REQUIRE_DATA") == "1":
            pytest.fail(message + " and SYLVAN_REQUIRE_DATA=1")
        pytest.skip(message)
    return path


@pytest.fixture(scope="session", autouse=True)
def station_secret_file(tmp_path_factory) -> Path:
    """Stations the tests start seal their link key with a secret of this session, not of the home folder."""
    path = tmp_path_factory.mktemp("station-secret") / "station-secret"
    previous = os.environ.get("SYLVAN_STATION_SECRET_FILE")
    os.environ["SYLVAN_STATION_SECRET_FILE"] = str(path)
    yield path
    if previous is None:
        os.environ.pop("SYLVAN_STATION_SECRET_FILE", None)
    else:
        os.environ["SYLVAN_STATION_SECRET_FILE"] = previous

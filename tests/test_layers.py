"""The layering rule (docs/architecture.md).

import-linter's contracts hold on the tree and break on a forbidden import; the flight code, the vehicle
client, the link and the station run with ``sim`` and pybullet unimportable.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
PACKAGES = ("mapping", "detection", "mission", "sim")


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}  # the copy's packages, not the installed ones
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"], cwd=root, env=env, capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory) -> Path:
    """The packages and pyproject.toml copied, so a test can add an import without touching the repo."""
    root = tmp_path_factory.mktemp("layers")
    for package in PACKAGES:
        skip = shutil.ignore_patterns("__pycache__", "weights")
        shutil.copytree(ROOT / package, root / package, ignore=skip)
    shutil.copy(ROOT / "pyproject.toml", root / "pyproject.toml")
    clean = lint_imports(root)
    assert clean.returncode == 0, clean.stdout  # so that a failure below is the added import's
    return root


def test_contracts_hold_on_the_tree():
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"Contracts: \d+ kept, 0 broken\.", result.stdout), result.stdout


@pytest.mark.parametrize(
    "module, line, contract",
    [
        ("mission/onboard/runner.py", "import sim.world", "drone and station code import no sim"),
        ("mission/vehicle/connection.py", "import pybullet", "drone and station code import no sim"),
        ("mapping/frames.py", "import mission.onboard.survey", "mapping imports nothing"),
        ("detection/runtime/spotter.py", "import detection.training.dataset", "runtime imports only"),
        ("mission/link/packet.py", "import mission.station.store", "link imports only"),
        ("mapping/messages.py", "import mapping.estimator", "no import circles"),
    ],
)
def test_a_forbidden_import_breaks_a_contract(tree_copy, module, line, contract):
    path = tree_copy / module
    original = path.read_text()
    try:
        path.write_text(original + f"\n{line}  # added by the test\n")
        result = lint_imports(tree_copy)
    finally:
        path.write_text(original)
    assert result.returncode != 0
    broken = [row for row in result.stdout.splitlines() if row.endswith("BROKEN")]
    assert any(contract in row for row in broken), result.stdout


# Tests that need neither sim nor pybullet, of the onboard navigator, the vehicle client, the link and the
# station: run in a process where importing sim or pybullet raises ImportError.
NO_SIM_TESTS = [
    "tests/mission/onboard/test_runner_logic.py",
    "tests/mission/onboard/test_state_machine.py",
    "tests/mission/onboard/test_tangent_bug.py",
    "tests/mission/onboard/test_follower.py",
    "tests/mission/onboard/test_mission_config.py",
    "tests/mission/vehicle/test_vehicle_link_peer.py",
    "tests/mission/vehicle/test_log_replay.py",
    "tests/mission/vehicle/test_errors.py",
    "tests/mission/link/test_link.py",
    "tests/mission/link/test_outbox.py",
    "tests/mission/link/test_link_contracts.py",
    "tests/mission/station/test_station_keys.py",
    "tests/mission/station/test_exports.py",
]


def test_flight_code_runs_without_sim_or_pybullet():
    blocker = (
        "import sys\n"
        "class Blocked:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('sim', 'pybullet', 'pybullet_data'):\n"
        "            raise ImportError(f'{name} is made unimportable by tests/test_layers.py')\n"
        "sys.meta_path.insert(0, Blocked())\n"
        "import pytest\n"
        "import mission.onboard.runner, mission.vehicle.vehicle_link, mission.station.service\n"
        "sys.exit(pytest.main(sys.argv[1:]))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", blocker, "-q", "-p", "no:cacheprovider", "-m", "not slow", *NO_SIM_TESTS]
        + ["-k", "not 1000_sightings"],  # the link's long soak runs once, in the suite itself
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert " passed" in result.stdout and "error" not in result.stdout.splitlines()[-1]

"""`sylvan suite run --ray ADDRESS` on a real two-node Ray cluster on 127.0.0.1 (one CPU per node): the
worlds fly on both nodes and their rows are the local pool's, digest for digest."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from mission.simulated.suite_run import run_suite
from tests.mission.simulated.test_suite import tiny_suite, without_wall_clock

pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[3]
# `ray start` with loopback addresses kept (see mapping.tasks.loopback_addresses_kept).
RAY_START = (
    "import sys; from mapping.tasks import loopback_addresses_kept; loopback_addresses_kept(); "
    "from ray.scripts.scripts import main; sys.argv[0] = 'ray'; main()"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(groups: list[int], deadline_s: float = 15.0) -> None:
    """Ends the process groups of the `ray start`s this test ran (TERM, then KILL after the deadline)."""
    for group in groups:
        with _quiet():
            os.killpg(group, signal.SIGTERM)
    end = time.monotonic() + deadline_s
    while groups and time.monotonic() < end:
        alive = []
        for group in groups:
            try:
                os.killpg(group, 0)
                alive.append(group)
            except ProcessLookupError:
                pass
        groups = alive
        time.sleep(0.2)
    for group in groups:
        with _quiet():
            os.killpg(group, signal.SIGKILL)


class _quiet:
    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        return kind is ProcessLookupError


@pytest.fixture
def two_node_cluster(monkeypatch):
    """A head (`ray start --head`) and a second node (`ray start --address`) on 127.0.0.1, one CPU each."""
    temp = Path(tempfile.mkdtemp(prefix="sylvan-ray-", dir="/tmp"))  # short: Ray's socket paths live here
    token = temp / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    port = _free_port()
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--object-store-memory", "80000000"]
    groups: list[int] = []
    try:
        for args in (
            ["--head", "--port", str(port), "--include-dashboard", "false", "--temp-dir", str(temp / "t")],
            ["--address", f"127.0.0.1:{port}"],
        ):
            process = subprocess.Popen(
                [sys.executable, "-c", RAY_START, "start", *args, *common, "--disable-usage-stats"],
                env=env,
                start_new_session=True,  # the daemons it starts stay in its process group: stopped by id
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            groups.append(process.pid)
            output, _ = process.communicate(timeout=90)
            assert process.returncode == 0, output[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        _stop(groups)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.sim
def test_a_suite_on_a_two_node_cluster_matches_the_local_run(two_node_cluster, tmp_path):
    listening = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, timeout=10).stdout
    port = two_node_cluster.rsplit(":", 1)[1]
    assert f"127.0.0.1]:{port}" in listening or f"127.0.0.1:{port}" in listening
    config = tiny_suite("11,12")
    on_ray = run_suite(config, tmp_path / "ray", ray=two_node_cluster, progress=False)
    local = run_suite(config, tmp_path / "local", workers=2, progress=False)
    rows_ray, rows_local = on_ray["worlds"], local["worlds"]
    assert [r["key"] for r in rows_ray] == ["seed011_tangent_bug", "seed012_tangent_bug"]
    assert all("failed" not in r for r in rows_ray), [r.get("failed") for r in rows_ray]
    assert len({r["ray_node"] for r in rows_ray}) == 2  # one world on each node
    for a, b in zip(rows_ray, rows_local, strict=True):
        assert a["flight_digest"] == b["flight_digest"] and a["map_digest"] == b["map_digest"]
        a = {k: v for k, v in without_wall_clock(a).items() if k != "ray_node"}
        assert json.dumps(a, sort_keys=True) == json.dumps(without_wall_clock(b), sort_keys=True)

"""A suite's worlds as Ray tasks (``sylvan suite run --ray auto|ADDRESS``; ``pip install sylvan[ray]``).

Each world is one task of one CPU; its worker process starts with
:data:`mission.simulated.determinism.SINGLE_THREAD_ENV` (Ray's ``runtime_env``), as the local pool's do, so
the rows are the same world by world. Ray retries a task once when its worker dies (``max_retries=1``); a
second death, or a world that raised, is a failed row and the suite goes on. ``ADDRESS`` is a running
cluster's GCS (``HOST:PORT`` as ``ray start --head`` prints it); it is checked with a TCP connect first, so
an address that does not answer fails in seconds with :class:`~mapping.errors.SimulationError`, not after
Ray's own minute-long retries. On one machine the workers import this checkout through ``PYTHONPATH``; on a
cluster of several machines install the same Sylvan on every node.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from mapping.errors import ConfigError, SimulationError
from mission.simulated.determinism import SINGLE_THREAD_ENV
from mission.simulated.suite_pool import WORLD_DEADLINE_S, failed_row, fly_one
from mission.simulated.suite_world import WorldSpec

logger = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 10.0


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> tuple[str, int]:
    """``HOST:PORT`` of a Ray GCS -> (host, port), once a TCP connect to it succeeded.

    Raises:
        ConfigError: not ``HOST:PORT``.
        SimulationError: nothing answers there within ``timeout_s``.
    """
    text = address.removeprefix("ray://")
    host, _, port_text = text.rpartition(":")
    if not host or not port_text.isdigit():
        raise ConfigError(f"--ray {address!r}: expected 'auto' or HOST:PORT", origin="--ray")
    try:
        with socket.create_connection((host, int(port_text)), timeout=timeout_s):
            pass
    except OSError as error:
        raise SimulationError(
            f"Ray address {address} does not answer ({error}); is `ray start --head` running there?",
            origin="--ray",
        ) from None
    return host, int(port_text)


def loopback_addresses_kept() -> None:
    """Makes this process's Ray keep a 127.0.0.1 address as given.

    Ray (2.61) rewrites a loopback address (``--address 127.0.0.1:PORT``, ``--node-ip-address 127.0.0.1``)
    into the machine's routable IP, where a cluster bound to loopback does not answer (and a cluster that
    does listen there listens on every interface). A suite driver of a loopback cluster, and the test's
    ``ray start`` of one, keep the address as given.
    """
    from ray._private import services

    services.resolve_ip_for_localhost = lambda host: host


def _task(spec: WorldSpec, out_dir: str) -> tuple[dict, str]:
    import ray

    return fly_one(spec, out_dir), ray.get_runtime_context().get_node_id()


def fly_worlds_ray(specs: list[WorldSpec], out_dir: Path, address: str) -> Iterator[tuple[WorldSpec, dict]]:
    """Flies ``specs`` as Ray tasks on the cluster at ``address`` ("auto": a local one); yields as done.

    Each row gains ``ray_node`` (the node that flew it). Raises as :func:`check_address`; ConfigError when
    Ray is not installed.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'sylvan[ray]'", origin="--ray") from None
    if address != "auto":
        check_address(address)
    root = str(Path(__file__).resolve().parents[2])
    env = {
        **SINGLE_THREAD_ENV,
        "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p),
    }
    for key in ("SYLVAN_DATA_DIR",):
        if key in os.environ:
            env[key] = os.environ[key]
    started_here = not ray.is_initialized()
    if started_here:
        if address != "auto" and check_address(address)[0] in ("127.0.0.1", "localhost"):
            loopback_addresses_kept()
        ray.init(
            address=None if address == "auto" else address,
            runtime_env={"env_vars": env},
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
    try:
        remote = ray.remote(num_cpus=1, max_retries=1)(_task)
        refs = {remote.remote(spec, str(out_dir)): spec for spec in specs}
        deadline = time.monotonic() + WORLD_DEADLINE_S * max(1, len(specs))
        while refs:
            left = deadline - time.monotonic()
            done, _ = ray.wait(list(refs), num_returns=1, timeout=max(1.0, min(left, 60.0)))
            if not done and left <= 0:
                for ref, spec in refs.items():
                    ray.cancel(ref, force=True)
                    yield spec, failed_row(spec, "no result before the suite's deadline")
                return
            for ref in done:
                spec = refs.pop(ref)
                try:
                    row, node = ray.get(ref, timeout=60.0)
                    row["ray_node"] = node
                except Exception as error:  # noqa: BLE001 - worker died twice, or Ray lost the task
                    row = failed_row(spec, f"Ray task failed: {type(error).__name__}: {error}")
                yield spec, row
    finally:
        if started_here:
            ray.shutdown()

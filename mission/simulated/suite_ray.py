"""A suite's worlds as Ray tasks (``sylvan suite run --ray auto|ADDRESS``; ``pip install sylvan[ray]``).

Each world is one task of one CPU; its worker process starts with :data:`mapping.tasks.SINGLE_THREAD_ENV`
(Ray's ``runtime_env``), as the local pool's do, so the rows are the same world by world. Ray retries a task
once when its worker dies (``max_retries=1``); a second death, or a world that raised, is a failed row and
the suite goes on. The connection is :func:`mapping.tasks.ray_session`'s: ``ADDRESS`` is a running
cluster's GCS (``HOST:PORT`` as ``ray start --head`` prints it), checked with a TCP connect first, so an
address that does not answer fails in seconds with :class:`~mapping.errors.SimulationError`, not after
Ray's own minute-long retries. On one machine the workers import this checkout through ``PYTHONPATH``; on a
cluster of several machines install the same Sylvan on every node.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

from mapping.tasks import ray_session
from mission.simulated.suite_pool import WORLD_DEADLINE_S, failed_row, fly_one
from mission.simulated.suite_world import WorldSpec


def _task(spec: WorldSpec, out_dir: str) -> tuple[dict, str]:
    import ray

    return fly_one(spec, out_dir), ray.get_runtime_context().get_node_id()


def fly_worlds_ray(specs: list[WorldSpec], out_dir: Path, address: str) -> Iterator[tuple[WorldSpec, dict]]:
    """Flies ``specs`` as Ray tasks on the cluster at ``address`` (``"auto"``: this machine's, or a local
    one); yields (spec, row) as each finishes.

    Each row gains ``ray_node`` (the node that flew it). Raises as :func:`mapping.tasks.ray_session`.
    """
    with ray_session(address) as ray:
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

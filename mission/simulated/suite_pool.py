"""Where a suite's worlds fly: :meth:`mapping.tasks.TaskRunner.as_completed`'s worker processes or Ray tasks.

Every world flies in a fresh worker process started with :data:`mapping.tasks.SINGLE_THREAD_ENV` (one
BLAS/OpenMP thread), serial runs included (one worker), so a world's flight is the same bit for bit
whichever executor flew it. :func:`fly_worlds` yields ``(spec, row)`` as worlds finish; a world whose worker
died is flown once more, then reported failed with the reason, and the suite goes on (a world that raised is
reported failed at once: flying it again would raise again). On Ray each row gains ``ray_node`` (the node
that flew it); the connection is :func:`mapping.tasks.ray_session`'s (an address that does not answer fails
in seconds). On one machine Ray's workers import this checkout through ``PYTHONPATH``; on a cluster of
several machines install the same Sylvan on every node.
"""

from __future__ import annotations

import functools
import logging
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path

from mapping.tasks import TaskRunner
from mission.simulated.suite_world import WorldSpec, fly_world

logger = logging.getLogger(__name__)

WORLD_DEADLINE_S = 3600.0  # no world finished in this wall time: the ones left are reported failed
RETRIES = 1  # flights again after the worker died


def failed_row(spec: WorldSpec, reason: str) -> dict:
    """The row of a world that did not fly to the end."""
    return {"key": spec.key, "seed": spec.seed, "planner": spec.planner, "failed": reason, "success": False}


def fly_one(spec: WorldSpec, out_dir: str) -> dict:
    """A worker's job: one world; an exception becomes a failed row (with its last lines)."""
    try:
        row = fly_world(spec, Path(out_dir) / spec.key)
    except Exception as error:  # noqa: BLE001 - reported in the row, the suite goes on
        logger.exception("world %s failed", spec.key)
        tail = traceback.format_exc().strip().splitlines()[-1]
        return failed_row(spec, f"{type(error).__name__}: {error} ({tail})")
    ray = sys.modules.get("ray")  # imported in a Ray worker only
    if ray is not None and ray.is_initialized():
        row["ray_node"] = ray.get_runtime_context().get_node_id()
    return row


def fly_worlds(
    specs: list[WorldSpec], out_dir: Path, workers: int = 1, ray: str | None = None
) -> Iterator[tuple[WorldSpec, dict]]:
    """Flies ``specs`` in ``workers`` spawned processes, or as Ray tasks on the cluster at ``ray`` ("auto":
    this machine's, or a local one); yields (spec, row) as each finishes.

    Raises:
        ConfigError, SimulationError: a bad ``ray``, or nothing answers there (before any world flies).
    """
    runner = TaskRunner(ray=ray, workers=workers, task_deadline_s=WORLD_DEADLINE_S)
    job = functools.partial(fly_one, out_dir=str(out_dir))
    for k, result in runner.as_completed(job, specs, retries=RETRIES):
        spec = specs[k]
        if isinstance(result, BaseException):
            result = failed_row(spec, f"{type(result).__name__}: {result}")
        yield spec, result

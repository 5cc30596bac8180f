"""Where a suite's worlds fly: worker processes of this machine, or Ray tasks (``--ray``).

Every world flies in a fresh worker process started with :data:`mapping.tasks.SINGLE_THREAD_ENV` (one
BLAS/OpenMP thread), serial runs included (one worker), so a world's flight is the same bit for bit
whichever executor flew it. :func:`fly_worlds_local` yields ``(spec, row)`` as worlds finish; a world whose
worker died is flown once more, then reported failed with the reason, and the suite goes on (a world that
raised is reported failed at once: flying it again would raise again).
"""

from __future__ import annotations

import logging
import multiprocessing
import traceback
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from mapping.tasks import single_thread_environment
from mission.simulated.suite_world import WorldSpec, fly_world

logger = logging.getLogger(__name__)

WORLD_DEADLINE_S = 3600.0  # a world that has not finished in this wall time is reported failed
RETRIES = 1  # flights again after the worker died


def failed_row(spec: WorldSpec, reason: str) -> dict:
    """The row of a world that did not fly to the end."""
    return {"key": spec.key, "seed": spec.seed, "planner": spec.planner, "failed": reason, "success": False}


def fly_one(spec: WorldSpec, out_dir: str) -> dict:
    """A worker's job: one world; an exception becomes a failed row (with its last lines)."""
    try:
        return fly_world(spec, Path(out_dir) / spec.key)
    except Exception as error:  # noqa: BLE001 - reported in the row, the suite goes on
        logger.exception("world %s failed", spec.key)
        tail = traceback.format_exc().strip().splitlines()[-1]
        return failed_row(spec, f"{type(error).__name__}: {error} ({tail})")


def fly_worlds_local(specs: list[WorldSpec], out_dir: Path, workers: int) -> Iterator[tuple[WorldSpec, dict]]:
    """Flies ``specs`` in ``workers`` spawned processes; yields (spec, row) as each finishes."""
    attempts = dict.fromkeys((s.key for s in specs), 0)
    pending = list(specs)
    context = multiprocessing.get_context("spawn")  # a fresh interpreter: the environment is read at start
    while pending:
        with single_thread_environment(), ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = {pool.submit(fly_one, spec, str(out_dir)): spec for spec in pending}
            pending = []
            while futures:
                done, _ = wait(futures, timeout=WORLD_DEADLINE_S, return_when=FIRST_COMPLETED)
                if not done:
                    for future, spec in futures.items():
                        future.cancel()
                        yield spec, failed_row(spec, f"no result within {WORLD_DEADLINE_S:.0f} s")
                    for process in list(getattr(pool, "_processes", {}).values()):
                        process.kill()  # hung workers: the pool's shutdown would wait for them
                    return
                for future in done:
                    spec = futures.pop(future)
                    try:
                        yield spec, future.result()
                    except BrokenProcessPool as error:
                        attempts[spec.key] += 1
                        if attempts[spec.key] > RETRIES:
                            yield spec, failed_row(spec, f"worker died twice ({error})")
                        else:
                            logger.warning("worker of %s died; flying it again", spec.key)
                            pending.append(spec)

"""A seed sweep: ``sylvan train policy NAME --seeds A-B [--workers N | --ray auto|ADDRESS]``.

One training run per seed, each the single run of ``--seed S`` with the same other arguments, run as the
tasks of a :class:`~mapping.tasks.TaskRunner` (one after another here by default, in N local worker
processes, or as Ray tasks): a run's result does not depend on where it ran. Each run writes its checkpoint
to ``OUT/NAME-seedS.pt`` (``OUT`` is ``--out``, by default ``DATA/sweeps/NAME``) and keeps its training state
where the single run keeps it, so ``--resume`` continues every run of an interrupted sweep.
A ``prepare`` step (the supervised policies' rendering of their worlds) runs first, once, on the same
runner, so the runs share the rendered cache and no two processes render one shard.

``OUT/sweep.json``: the policy, the seeds, every run's summary in seed order (its ``seed`` added), and, over
the runs, the mean and the sample standard deviation of each numeric validation metric.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import statistics
from collections.abc import Callable
from pathlib import Path

from mapping.errors import ConfigError
from mapping.tasks import TaskRunner, runner_from_args

logger = logging.getLogger(__name__)

RUN_DEADLINE_S = 24 * 3600.0  # wall seconds allowed per training run
SWEEP_FILE = "sweep.json"


def sweep_dir(args: argparse.Namespace) -> Path:
    """The sweep's folder: ``--out``, or ``DATA/sweeps/NAME``."""
    return Path(args.out) if args.out is not None else Path(args.data) / "sweeps" / args.name


def run_jobs(args: argparse.Namespace) -> list[argparse.Namespace]:
    """The per-seed arguments of the sweep ``args`` (``args.seeds``): each the single run's, with its seed,
    its checkpoint in :func:`sweep_dir`, run serially inside its task and without progress bars when the
    runs go in parallel.

    Raises:
        ConfigError: no seeds, or a seed twice.
    """
    seeds = [int(s) for s in args.seeds or ()]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must name distinct seeds, got {args.seeds}", origin="--seeds")
    out = sweep_dir(args)
    parallel = runner_from_args(args).parallel
    return [
        argparse.Namespace(
            **{
                **vars(args),
                "seed": seed,
                "seeds": None,
                "out": out / f"{args.name}-seed{seed}.pt",
                "workers": 1,
                "ray": None,
                "progress": not parallel and getattr(args, "progress", True),
            }
        )
        for seed in seeds
    ]


def run_sweep(
    trainer: Callable[[argparse.Namespace], dict],
    args: argparse.Namespace,
    prepare: Callable[[argparse.Namespace, TaskRunner], None] | None = None,
) -> dict:
    """Runs ``trainer`` once per seed of ``args.seeds`` (see the module docstring) -> the sweep's summary,
    also written to ``OUT/sweep.json``.

    Args:
        trainer: a picklable function of one run's arguments -> its summary (with ``checkpoint``).
        args: the policy command's parsed arguments, ``seeds``, ``workers`` and ``ray`` among them.
        prepare: run first with ``args`` and the runner (None: nothing to prepare).

    Raises:
        ConfigError, SimulationError: as :class:`~mapping.tasks.TaskRunner` (a bad ``--ray``, before anything
            runs); a run's own error.
        TaskError: a run's worker died, or a run took longer than :data:`RUN_DEADLINE_S`.
    """
    jobs = run_jobs(args)
    render_runner = runner_from_args(args)
    render_runner.check()
    runner = dataclasses.replace(render_runner, task_deadline_s=RUN_DEADLINE_S)
    out = sweep_dir(args)
    out.mkdir(parents=True, exist_ok=True)
    with runner.session():
        if prepare is not None:
            prepare(args, render_runner)
        runs = []
        for job, summary in zip(jobs, runner.map(trainer, jobs), strict=True):
            logger.info("%s seed %d: %s", args.name, job.seed, summary["checkpoint"])
            runs.append({"seed": job.seed, **summary})
    sweep = {
        "policy": args.name,
        "seeds": [job.seed for job in jobs],
        "runs": runs,
        "validation": validation_spread(runs),
    }
    (out / SWEEP_FILE).write_text(json.dumps(sweep, indent=1, default=str))
    return sweep


def validation_spread(runs: list[dict]) -> dict[str, dict[str, float | None]]:
    """Metric -> {"mean", "std"} over the runs' ``validation`` metrics that are numbers in every run
    (``std``: the sample standard deviation, None for one run)."""
    metrics = [run.get("validation") or {} for run in runs]
    names = [k for k in metrics[0] if all(_number(m.get(k)) for m in metrics)] if metrics else []
    spread = {}
    for name in names:
        values = [float(m[name]) for m in metrics]
        spread[name] = {
            "mean": statistics.fmean(values),
            "std": statistics.stdev(values) if len(values) > 1 else None,
        }
    return spread


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

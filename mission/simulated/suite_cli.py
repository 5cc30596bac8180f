"""``sylvan suite``'s command line: ``run`` a simulated-world suite, ``compare`` two runs.

``sylvan suite run (SUITE.yaml | --seeds A-B) --out DIR [--ray auto|ADDRESS] [--workers N]
[--navigator NAME]`` flies the suite (:func:`mission.simulated.suite_run.run_suite`) and writes
``DIR/summary.json`` and ``DIR/junit.xml``; exits 0 when every world succeeded, 1 otherwise. ``sylvan
suite compare BASELINE_DIR CURRENT_DIR`` prints the table of :mod:`mission.simulated.suite_compare` and exits
0 when nothing regressed beyond tolerance, 1 otherwise. Bad input (a suite file, a seed range, another
suite's baseline, a Ray address that does not answer) exits 2 with the reason.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mapping.errors import SylvanError

log = logging.getLogger("sylvan")


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``suite run`` and ``suite compare``."""
    parser = subparsers.add_parser("suite", help="simulated-world regression suites (run, compare)")
    actions = parser.add_subparsers(dest="suite_command", required=True)
    run = actions.add_parser("run", help="fly a suite's worlds; write summary.json and junit.xml")
    run.add_argument("suite_file", type=Path, nargs="?", default=None, help="suite YAML")
    run.add_argument("--seeds", default=None, help="instead of a file: seeded suite worlds A-B or A,B,C")
    run.add_argument("--navigator", default="tangent_bug", help="with --seeds: tangent_bug or bug2")
    run.add_argument("--out", type=Path, required=True, help="output folder (resumes a partial run)")
    run.add_argument("--ray", default=None, help="run worlds as Ray tasks: 'auto' or a cluster's HOST:PORT")
    run.add_argument("--workers", type=int, default=1, help="local worker processes without --ray")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(func=_run)
    compare = actions.add_parser("compare", help="exit 1 when CURRENT regressed against BASELINE")
    compare.add_argument("baseline", type=Path)
    compare.add_argument("current", type=Path)
    compare.set_defaults(func=_compare)
    return parser


def _config(args):
    from mission.simulated.suite_config import load_suite, validate_suite

    if (args.suite_file is None) == (args.seeds is None):
        raise SylvanError("give a suite file or --seeds A-B (one of them)", origin="suite run")
    if args.suite_file is not None:
        return load_suite(args.suite_file)
    return validate_suite(
        {"name": f"seeds-{args.seeds}", "worlds": [{"seeds": args.seeds}], "navigators": [args.navigator]},
        origin="--seeds/--navigator",
    )


def _run(args) -> int:
    from mission.simulated.suite_run import run_suite

    try:
        config = _config(args)
        summary = run_suite(config, args.out, args.ray, args.workers, progress=not args.no_progress)
    except SylvanError as error:
        log.error("%s", error)
        return 2
    t = summary["totals"]
    log.info(
        "suite %s: %d worlds, %d failed to fly, success %.0f %%, %d collisions; %s",
        config.name,
        t["worlds"],
        t["failed"],
        100 * (t["success_rate"] or 0.0),
        t["collisions"],
        args.out / "summary.json",
    )
    return 0 if t["worlds"] and t["success_rate"] == 1.0 else 1


def _compare(args) -> int:
    from mission.simulated.suite_compare import compare

    try:
        result = compare(args.baseline, args.current)
    except SylvanError as error:
        log.error("%s", error)
        return 2
    sys.stdout.write(result.table + "\n")
    return 0 if result.ok else 1

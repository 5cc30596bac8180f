"""The navigator bench for BENCHMARKS.md: every navigator on the same seeded worlds, static and moving.

Flies :func:`mission.simulated.navigator_bench.run_bench` (the flights of ``sylvan bench navigators``;
resumable from ``--out/rows.json``), prints the tables and the contract lines, and writes the tables into
BENCHMARKS.md's "Learned navigators (issue 19)" section, subsection "Navigator bench" (created at the end of
the file when missing; the subsection is replaced, the rest of the file kept)::

    nice -n 10 .venv/bin/python bench/navigators.py --seeds 0-29 --published-seeds 0-9 --workers 2 \
        --out /tmp/navbench

Every figure of the tables comes from the rows of that one run.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import statistics
import sys
from pathlib import Path

from benchmarks_md import BENCHMARKS_MD, write_subsection  # the sibling module (bench/ is on sys.path)

from mapping.cli_args import parse_seed_range
from mission.simulated.navigator_bench import (
    NAVIGATOR_NAMES,
    WORLD_TYPES,
    contract_lines,
    parse_navigators,
    parse_world_types,
    run_bench,
    tables,
)

SECTION = "## Learned navigators (issue 19)"
SUBSECTION = "### Navigator bench"


def subsection(rows: list[dict], navigators, command: str, machine: str) -> str:
    """The subsection's Markdown: how it was run, then the tables."""
    flown = [r for r in rows if not r.get("failed")]
    wall = [r["wall_s"] for r in flown]
    cpu = [r["cpu_s"] for r in flown]
    per_type = {t: len({r["seed"] for r in flown if r.get("world_type") == t}) for t in WORLD_TYPES}
    head = [
        SUBSECTION,
        "",
        f"Command: `{command}` ({datetime.date.today().isoformat()}; {machine}). "
        + ", ".join(f"{n} {t} worlds" for t, n in per_type.items() if n)
        + f"; {len(flown)} flights ({len(rows) - len(flown)} failed to fly), per flight median "
        + (f"{statistics.median(wall):.0f} s wall, {statistics.median(cpu):.0f} s CPU" if flown else "n/a")
        + " (upper bounds: a loaded machine).",
        "",
    ]
    return "\n".join(head) + "\n" + tables(rows, navigators) + "\n"


def write_benchmarks(text: str, path: Path = BENCHMARKS_MD) -> None:
    """Replaces (or adds) the subsection inside the issue's section of BENCHMARKS.md."""
    write_subsection(SECTION, SUBSECTION, text, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=parse_seed_range, default="0-29")
    parser.add_argument("--navigators", type=parse_navigators, default=NAVIGATOR_NAMES)
    parser.add_argument("--world-type", type=parse_world_types, default=WORLD_TYPES)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--published-seeds", type=parse_seed_range, default=None, help="as-published flights on these only"
    )
    parser.add_argument("--out", type=Path, default=Path("/tmp/sylvan_navbench"))
    parser.add_argument("--machine", default="2-core AMD EPYC VM, shared with other jobs")
    parser.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md alone")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = run_bench(
        args.seeds,
        args.navigators,
        args.world_type,
        args.out,
        args.workers,
        published_seeds=args.published_seeds,
    )
    text = subsection(
        rows,
        args.navigators,
        "nice -n 10 .venv/bin/python bench/navigators.py " + " ".join(sys.argv[1:]),
        args.machine,
    )
    print(text)
    for line in contract_lines(rows, args.navigators):
        print(line)
    if not args.no_write:
        write_benchmarks(text)


if __name__ == "__main__":
    main()

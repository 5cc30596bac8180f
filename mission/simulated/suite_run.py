"""``sylvan suite run``: flies a suite's worlds and writes ``summary.json`` and ``junit.xml`` under ``--out``.

Layout of ``OUT``: ``suite.json`` (the suite's definition, written before any world flies), ``rows/KEY.json``
(one per finished world, written as it finishes), ``KEY/`` (each world's flight report), ``summary.json``
(``suite``, ``definition``, ``worlds``: one row per world in suite order, ``totals``) and ``junit.xml`` (one
test case per world: failed when it collided, missed a reachable waypoint, or did not fly) and
``index.html`` (:mod:`mission.simulated.suite_page`: a thumbnail of each flight). All are rewritten after
every world, so an interrupted suite leaves a valid summary of what it flew; run again into
the same ``OUT`` and it resumes: the rows already written are kept and only the missing worlds fly. A
different suite definition in that ``OUT`` is refused, naming what differs.

Row fields (stable, outside checks read them): ``seed``, ``collisions``, ``waypoints_reached``,
``waypoints_reachable``, ``path_ratio``, ``ate_rmse_m``, ``flight_digest`` and the rest of the flight
report's figures (:func:`mission.simulated.suite_world.fly_world`), ``fault`` and ``fault_reaction`` among
them (null without a fault; a suite with ``faults`` counts ``faults`` and ``faults_handled`` in its totals);
a world that did not fly has ``failed`` (the reason) instead.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from xml.etree import ElementTree

from mapping.errors import ConfigError
from mission.simulated.suite_config import SuiteConfig, suite_worlds
from mission.simulated.suite_page import write_page
from mission.simulated.suite_world import WorldSpec, success

logger = logging.getLogger(__name__)


def definition_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The fields where two suite definitions differ, as ``field: A != B`` lines."""
    lines = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            lines += definition_differences(va, vb, name + ".")
        elif va != vb:
            lines.append(f"{name}: {va!r} != {vb!r}")
    return lines


def totals(rows: list[dict]) -> dict:
    """The suite's figures over its rows: worlds, failed, success rate, collisions, medians."""
    flown = [r for r in rows if "failed" not in r]
    ratios = sorted(r["path_ratio"] for r in flown if r.get("path_ratio"))
    ates = sorted(
        r["ate_rmse_m"] for r in flown if r.get("ate_rmse_m") is not None and math.isfinite(r["ate_rmse_m"])
    )

    def median(values):
        if not values:
            return None
        n = len(values)
        return values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2])

    figures = {
        "worlds": len(rows),
        "failed": len(rows) - len(flown),
        "success_rate": sum(bool(r.get("success")) for r in rows) / len(rows) if rows else None,
        "collisions": sum(r["collisions"] for r in flown),
        "waypoints_reached": sum(r["waypoints_reached"] for r in flown),
        "path_ratio_median": median(ratios),
        "ate_rmse_m_median": median(ates),
    }
    faulty = [r for r in flown if r.get("fault") is not None]
    if faulty:
        # Handled: zero collisions and the documented reaction (mission.simulated.fault_reaction).
        figures["faults"] = len(faulty)
        figures["faults_handled"] = sum(bool(r.get("success")) for r in faulty)
    return figures


def write_junit(path: Path, name: str, rows: list[dict]) -> None:
    """JUnit XML: one test case per world (a CI shows the failed worlds and why)."""
    suite = ElementTree.Element(
        "testsuite",
        name=name,
        tests=str(len(rows)),
        failures=str(sum(not r.get("success") and "failed" not in r for r in rows)),
        errors=str(sum("failed" in r for r in rows)),
    )
    for row in rows:
        case = ElementTree.SubElement(
            suite, "testcase", classname=name, name=row["key"], time=f"{row.get('wall_s', 0.0):.1f}"
        )
        if "failed" in row:
            ElementTree.SubElement(case, "error", message=row["failed"])
        elif not row["success"]:
            message = (
                f"{row['collisions']} collision(s), {row['waypoints_reached']}/{row['waypoints_reachable']} "
                "reachable waypoints reached"
            )
            if row.get("fault") is not None:
                reaction = row.get("fault_reaction") or {}
                message = (
                    f"{row['collisions']} collision(s); fault {row['fault']['kind']}: "
                    f"{reaction.get('reaction', 'n/a')} (expected: {reaction.get('expected', 'n/a')})"
                )
            ElementTree.SubElement(case, "failure", message=message)
    ElementTree.ElementTree(suite).write(path, encoding="utf-8", xml_declaration=True)


def _prepare(out: Path, config: SuiteConfig) -> None:
    """Writes suite.json, or checks that the one there is this suite's definition (resume)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "rows").mkdir(exist_ok=True)
    path = out / "suite.json"
    definition = config.definition()
    if path.exists():
        previous = json.loads(path.read_text())["definition"]
        differences = definition_differences(previous, definition)
        if differences:
            raise ConfigError(
                f"{out} holds another suite's results; differs in: " + "; ".join(differences),
                origin=str(path),
            )
    else:
        path.write_text(json.dumps({"suite": config.name, "definition": definition}, indent=1))


def write_summary(out: Path, config: SuiteConfig, specs: list[WorldSpec]) -> dict:
    """summary.json and junit.xml from the rows written so far (suite order); returns the summary."""
    rows = []
    for spec in specs:
        path = out / "rows" / f"{spec.key}.json"
        if path.exists():
            rows.append(json.loads(path.read_text()))
    summary = {
        "suite": config.name,
        "definition": config.definition(),
        "tolerances": config.all_tolerances(),
        "complete": len(rows) == len(specs),
        "totals": totals(rows),
        "worlds": rows,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    write_junit(out / "junit.xml", config.name, rows)
    write_page(out, summary)
    return summary


def run_suite(
    config: SuiteConfig,
    out: str | Path,
    ray: str | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Flies the suite's missing worlds into ``out`` and returns the summary (see the module docstring).

    Args:
        config: the suite.
        out: the output folder; one holding a partial run of the same suite resumes it.
        ray: None flies in local worker processes; "auto" or a GCS ``HOST:PORT`` as Ray tasks.
        workers: local worker processes (without ``ray``); 1 flies the worlds one after another.
        progress: a tqdm bar over the worlds.

    Raises:
        ConfigError: ``out`` holds another suite's results (naming what differs), or a bad ``--ray``.
        SimulationError: the Ray address does not answer.
    """
    out = Path(out)
    specs = suite_worlds(config)
    if ray not in (None, "auto"):
        from mapping.tasks import check_address

        check_address(ray)  # before anything is written or flies
    _prepare(out, config)
    todo = [s for s in specs if not (out / "rows" / f"{s.key}.json").exists()]
    if len(todo) < len(specs):
        logger.info("resuming: %d of %d worlds already flown", len(specs) - len(todo), len(specs))
    from mission.simulated.suite_pool import fly_worlds

    flights = fly_worlds(todo, out, max(1, workers), ray) if todo else iter(())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=len(specs), initial=len(specs) - len(todo), desc=f"suite {config.name}", unit="world"
        )
    try:
        for spec, row in flights:
            (out / "rows" / f"{spec.key}.json").write_text(json.dumps(row, indent=1, default=float))
            write_summary(out, config, specs)
            if bar is not None:
                ok = "ok" if row.get("success") else ("FAILED" if "failed" in row else "fail")
                bar.set_postfix_str(f"{spec.key} {ok}", refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return write_summary(out, config, specs)


__all__ = ["run_suite", "success", "totals", "write_summary", "definition_differences"]

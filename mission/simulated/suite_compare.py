"""``sylvan suite compare BASELINE CURRENT``: did a metric regress beyond its tolerance, world by world?

Both folders hold a ``summary.json`` of :mod:`mission.simulated.suite_run`. Summaries of different suite
definitions are refused (:class:`~mapping.errors.ConfigError` naming the fields that differ). Per world the
compared metrics are ``collisions`` and ``path_ratio``, ``ate_rmse_m`` (regress when they grow beyond the
tolerance) and ``waypoints_reached`` (when it drops beyond it); over the suite, ``success_rate`` (when it
drops). A world that flew in the baseline and failed to fly now regresses; a world missing from one side is
listed and regresses. Tolerances are absolute, the current summary's (suite file ``tolerances`` over
:data:`mission.simulated.suite_config.DEFAULT_TOLERANCES`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from mapping.errors import ConfigError
from mission.simulated.suite_config import DEFAULT_TOLERANCES
from mission.simulated.suite_run import definition_differences

# metric -> +1 when larger is worse, -1 when smaller is worse.
WORLD_METRICS = {"collisions": +1, "waypoints_reached": -1, "path_ratio": +1, "ate_rmse_m": +1}


@dataclass
class Comparison:
    """The outcome: ``regressions`` (one line each) and the printable ``table``."""

    regressions: list[str]
    table: str

    @property
    def ok(self) -> bool:
        return not self.regressions


def load_summary(folder: str | Path) -> dict:
    """``folder/summary.json`` (ConfigError when absent or not JSON)."""
    path = Path(folder) / "summary.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist: not a suite output folder", origin=str(path)) from None
    except json.JSONDecodeError as error:
        raise ConfigError(f"{path} is not JSON: {error}", origin=str(path)) from None


def _worse_by(direction: int, before, after) -> float | None:
    """How much worse ``after`` is than ``before`` (<= 0: not worse); None when either is missing."""
    if before is None or after is None:
        return None if before is None and after is None else math.inf if after is None else 0.0
    if isinstance(before, float) and math.isnan(before):
        return 0.0
    if isinstance(after, float) and math.isnan(after):
        return math.inf
    return direction * (after - before)


def _fmt(value) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def compare_summaries(baseline: dict, current: dict) -> Comparison:
    """Compares two summaries (see the module docstring)."""
    differences = definition_differences(baseline["definition"], current["definition"])
    if differences:
        raise ConfigError(
            "the baseline is another suite's; its definition differs in: " + "; ".join(differences),
            origin="definition",
        )
    tolerances = {**DEFAULT_TOLERANCES, **current.get("tolerances", {})}
    before = {r["key"]: r for r in baseline["worlds"]}
    after = {r["key"]: r for r in current["worlds"]}
    regressions: list[str] = []
    header = f"{'world':<28}" + "".join(f"{m:>24}" for m in WORLD_METRICS) + "  verdict"
    lines = [header, "-" * len(header)]
    for key in list(before) + [k for k in after if k not in before]:
        b, a = before.get(key), after.get(key)
        if b is None or a is None:
            regressions.append(f"{key}: only in the {'current' if b is None else 'baseline'} run")
            lines.append(f"{key:<28}{'(missing on one side)':>24}  REGRESSED")
            continue
        if "failed" in a and "failed" not in b:
            regressions.append(f"{key}: did not fly ({a['failed']})")
            lines.append(f"{key:<28}{'failed: ' + a['failed'][:60]:>24}  REGRESSED")
            continue
        if "failed" in b:
            lines.append(f"{key:<28}{'(baseline failed)':>24}  -")
            continue
        cells, worse = [], []
        for metric, direction in WORLD_METRICS.items():
            by = _worse_by(direction, b.get(metric), a.get(metric))
            bad = by is not None and by > tolerances[metric] + 1e-12
            if bad:
                worse.append(metric)
                regressions.append(
                    f"{key}: {metric} {_fmt(b.get(metric))} -> {_fmt(a.get(metric))} "
                    f"(tolerance {tolerances[metric]:g})"
                )
            cells.append(f"{_fmt(b.get(metric))} -> {_fmt(a.get(metric))}{' !' if bad else '  '}")
        lines.append(f"{key:<28}" + "".join(f"{c:>24}" for c in cells) + ("  REGRESSED" if worse else "  ok"))
    rate_b, rate_a = baseline["totals"].get("success_rate"), current["totals"].get("success_rate")
    by = _worse_by(-1, rate_b, rate_a)
    rate_bad = by is not None and by > tolerances["success_rate"] + 1e-12
    if rate_bad:
        regressions.append(
            f"success_rate {_fmt(rate_b)} -> {_fmt(rate_a)} (tolerance {tolerances['success_rate']:g})"
        )
    lines.append("-" * len(header))
    lines.append(
        f"{'success rate':<28}{_fmt(rate_b) + ' -> ' + _fmt(rate_a):>24}  {'REGRESSED' if rate_bad else 'ok'}"
    )
    lines.append(f"{len(regressions)} regression(s)" + ("" if not regressions else ":"))
    lines += [f"  {r}" for r in regressions]
    return Comparison(regressions, "\n".join(lines))


def compare(baseline_dir: str | Path, current_dir: str | Path) -> Comparison:
    """Compares the suites in two output folders (ConfigError: a folder without a summary, other suites)."""
    return compare_summaries(load_summary(baseline_dir), load_summary(current_dir))

"""Each seed paper's Table I for its learned navigator, on held-out worlds (``TEST_SEEDS``, never trained on).

* Kouris & Bouganis: RMSE of the normalised distance-to-collision (range / 10 m) for the single-stream network
  against the two-stream one at each fusion depth (early / mid / late) and each way of combining the
  streams (addition / concatenation). The variants are trained here, all at the same (small) budget: the
  same worlds, epochs and settings, each with the same training seeds (the spread over seeds says which
  differences are noise); only the network's ``streams``, ``fusion``, ``combine`` differ.
* DroNet: steering EVA and RMSE, collision accuracy and F-1 (target F-1 >= 0.8), of the shipped checkpoint.
* Sullivan & Lawson: accuracy per class (left / forward / right; target >= 80 % each), shipped checkpoint.

The shipped checkpoints' rows use ``mission/onboard/weights/NAME.pt`` (``sylvan train policy NAME``);
their training times come from the checkpoints' own training records.

    .venv/bin/python bench/policy_tables.py [--data out/policy-data] [--test-worlds 10]
        [--variant-epochs 3] [--variant-train-worlds 8] [--variant-validation-worlds 2]
        [--variant-seeds 0,1,2] [--skip-variants] [--skip-shipped] [--markdown PATH] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mission.onboard.learned import checkpoints  # noqa: E402
from mission.simulated.learning import cli as policy_cli  # noqa: E402
from mission.simulated.learning.policy_tasks import get_task  # noqa: E402
from mission.simulated.learning.train import TrainConfig, evaluate, train_policy  # noqa: E402

# Kouris & Bouganis' Table I rows: (label, DTC config overrides): the single stream, and the two-stream
# network at each fusion depth with each way of combining the streams.
DTC_VARIANTS = [("single stream", {"streams": 1})] + [
    (f"two-stream, {fusion} fusion, {combine}", {"streams": 2, "fusion": fusion, "combine": combine})
    for fusion in ("early", "mid", "late")
    for combine in ("add", "concat")
]


def shipped_rows(test: dict) -> dict:
    """The shipped checkpoints' metrics on the test arrays, with their recorded training."""
    rows = {}
    for name in policy_cli.POLICIES:
        path = checkpoints.default_policy_path(name)
        if not path.is_file():
            logging.warning("no shipped %s checkpoint at %s: skipped", name, path)
            continue
        model, data = checkpoints.load_policy(name, path)
        started = time.perf_counter()
        metrics = evaluate(get_task(name), model, test)
        training = data.get("training", {})
        rows[name] = {
            "metrics": metrics,
            "eval_s": time.perf_counter() - started,
            "size_mb": path.stat().st_size / 1e6,
            "train_wall_s": training.get("train_wall_s"),
            "epochs_run": training.get("epochs_run"),
            "train_samples": training.get("train_samples"),
            "config": data.get("config"),
        }
    return rows


def dtc_variant_rows(train: dict, validation: dict, test: dict, epochs: int, seeds: list[int]) -> list[dict]:
    """Trains each Table I variant at the same budget, once per seed, and evaluates it on the test arrays:
    per variant the mean and standard deviation over the seeds of each RMSE."""
    rows = []
    for label, overrides in DTC_VARIANTS:
        runs = []
        for seed in seeds:
            config = TrainConfig(
                policy="dtc_two_stream", epochs=epochs, seed=seed, patience=epochs, model=overrides
            )
            model, info = train_policy(config, train, validation, progress=False)
            runs.append({**evaluate(get_task("dtc_two_stream"), model, test), "train_s": info["wall_s"]})
            logging.info(
                "%s, seed %d: test RMSE %.4f (%.0f s)", label, seed, runs[-1]["rmse"], info["wall_s"]
            )
        row = {"variant": label, "model": overrides, "params": sum(p.numel() for p in model.parameters())}
        for key in runs[0]:
            values = np.array([run[key] for run in runs])
            row[key], row[f"{key}_std"] = float(values.mean()), float(values.std())
        row["rmse_runs"] = [run["rmse"] for run in runs]
        rows.append(row)
    return rows


def markdown(shipped: dict, variants: list[dict], test_info: dict) -> str:
    """The BENCHMARKS.md subsection's tables."""
    lines = [
        f"Held-out worlds: {test_info['worlds']} test worlds (seeds {test_info['seeds']}), "
        f"{test_info['samples']} samples.",
        "",
    ]
    if variants:
        lines += [
            "Kouris & Bouganis Table I (RMSE of range / 10 m; each variant trained at the same budget: "
            f"{test_info['variant_budget']}):",
            "",
            "| variant | params | RMSE, mean ± sd over seeds | left | centre | right | each seed | train s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in variants:
            lines.append(
                f"| {r['variant']} | {r['params']} | {r['rmse']:.4f} ± {r['rmse_std']:.4f} | "
                f"{r['rmse_left']:.4f} | {r['rmse_centre']:.4f} | {r['rmse_right']:.4f} | "
                f"{', '.join(f'{v:.4f}' for v in r['rmse_runs'])} | {r['train_s']:.0f} |"
            )
        lines.append("")
    lines += [
        "| shipped checkpoint | metric (test worlds) | target | MB | epochs | train samples | train s |"
    ]
    lines += ["|---|---|---|---|---|---|---|"]
    targets = {
        "dtc_two_stream": "RMSE below the single stream's",
        "dronet": "collision F-1 >= 0.8",
        "lrf_cnn": ">= 80 % per class",
    }
    for name, row in shipped.items():
        m = row["metrics"]
        if name == "dtc_two_stream":
            text = (
                f"RMSE {m['rmse']:.4f} (L {m['rmse_left']:.3f}, C {m['rmse_centre']:.3f}, "
                f"R {m['rmse_right']:.3f})"
            )
        elif name == "dronet":
            text = (
                f"steering EVA {m['steering_eva']:.3f}, RMSE {m['steering_rmse']:.3f}; collision accuracy "
                f"{m['collision_accuracy']:.3f}, F-1 {m['collision_f1']:.3f} "
                f"({m['collision_fraction']:.0%} positive)"
            )
        else:
            text = (
                f"accuracy {m['accuracy']:.3f}; left {m['accuracy_left']:.3f}, forward "
                f"{m['accuracy_forward']:.3f}, right {m['accuracy_right']:.3f}"
            )
        lines.append(
            f"| `{name}` | {text} | {targets[name]} | {row['size_mb']:.2f} | {row['epochs_run']} | "
            f"{row['train_samples']} | {row['train_wall_s']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=policy_cli.DEFAULT_DATA_DIR)
    parser.add_argument("--test-worlds", type=int, default=10)
    parser.add_argument("--samples-per-world", type=int, default=policy_cli.DEFAULT_SAMPLES_PER_WORLD)
    parser.add_argument("--variant-train-worlds", type=int, default=8)
    parser.add_argument("--variant-validation-worlds", type=int, default=2)
    parser.add_argument("--variant-epochs", type=int, default=3)
    parser.add_argument("--variant-seeds", default="0,1,2", help="training seeds of each variant")
    parser.add_argument("--skip-variants", action="store_true")
    parser.add_argument("--skip-shipped", action="store_true")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
    parser.add_argument("--json", type=Path, default=None, help="also write every figure here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)

    test, test_seeds = policy_cli.load_split("test", args.test_worlds, args.samples_per_world, args.data)
    test_info = {
        "worlds": len(test_seeds),
        "seeds": f"{test_seeds[0]}-{test_seeds[-1]}",
        "samples": int(len(test["image"])),
        "variant_budget": (
            f"{args.variant_train_worlds} training worlds x {args.samples_per_world} samples, "
            f"{args.variant_epochs} epochs, seeds {args.variant_seeds}"
        ),
    }
    shipped = {} if args.skip_shipped else shipped_rows(test)
    variants = []
    if not args.skip_variants:
        train, _ = policy_cli.load_split(
            "train", args.variant_train_worlds, args.samples_per_world, args.data
        )
        validation, _ = policy_cli.load_split(
            "validation", args.variant_validation_worlds, args.samples_per_world, args.data
        )
        seeds = [int(s) for s in args.variant_seeds.split(",")]
        variants = dtc_variant_rows(train, validation, test, args.variant_epochs, seeds)
    text = markdown(shipped, variants, test_info)
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    if args.json:
        args.json.write_text(
            json.dumps({"test": test_info, "shipped": shipped, "variants": variants}, indent=1)
        )
    for name, row in shipped.items():
        figures = " ".join(
            f"{k}={v:.4f}" for k, v in row["metrics"].items() if isinstance(v, float) and not np.isnan(v)
        )
        print(f"policy={name} {figures}")
    for r in variants:
        print(f"dtc_variant={r['variant'].replace(' ', '_').replace(',', '')} rmse={r['rmse']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

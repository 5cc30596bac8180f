"""``sylvan train``: train the species detector from scratch (render the dataset first, or pass one).

Also ``python -m detection.training.cli train --data D [--render-seeds 0-49 [--workers N | --ray
auto|ADDRESS]] [--steps N]``: the worlds render in N local processes or as Ray tasks, into the same files.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from detection.training.dataset import RenderConfig, build_dataset, split_for_seed
from detection.training.train_detector import TrainConfig, run
from mapping import tasks
from mapping.cli_args import parse_seed_range
from mapping.errors import SylvanError

logger = logging.getLogger(__name__)


def add_subcommand(subparsers, data_required: bool = True) -> argparse.ArgumentParser:
    """Registers ``sylvan train`` (render a dataset first with ``--render-seeds``, or pass ``--data``) and
    returns its parser. ``data_required=False`` leaves ``--data`` to :func:`_main`'s check, for a caller
    that adds sub-commands of its own under ``train`` (``mission.train_cli``: ``train policy``)."""
    parser = subparsers.add_parser("train", help="train the species detector from scratch")
    parser.add_argument(
        "--data",
        type=Path,
        required=data_required,
        default=None,
        help="YOLO dataset folder (detection.training.dataset layout); required for the detector",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/detector"))
    parser.add_argument("--steps", type=int, default=TrainConfig().steps)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument(
        "--render-seeds",
        type=parse_seed_range,
        default=None,
        help="render this seed range into --data first (e.g. 0-49; test seeds are refused)",
    )
    parser.add_argument("--views-per-world", type=int, default=100)
    tasks.add_arguments(parser, "--render-seeds' worlds")
    parser.set_defaults(func=_main)
    return parser


def _main(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ValueError("sylvan train: the detector needs --data DIR (or: sylvan train policy NAME)")
    if args.render_seeds:
        runner = tasks.runner_from_args(args)
        try:
            runner.check()  # a Ray address that does not answer: a clear message in seconds, nothing written
        except SylvanError as error:
            logger.error("%s", error)
            return 2
        seeds = args.render_seeds
        test = [s for s in seeds if split_for_seed(s) == "test"]
        if test:
            raise SystemExit(f"seeds {test[:5]}... are test worlds: never render them for training")
        build_dataset(
            args.data,
            seeds,
            RenderConfig(views_per_world=args.views_per_world),
            runner=runner,
        )
    summary = run(args.data, args.out, TrainConfig(steps=args.steps, seed=args.seed), resume=args.resume)
    print(summary["checkpoint"])
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    _parser = argparse.ArgumentParser(prog="python -m detection.training.cli")
    add_subcommand(_parser.add_subparsers(dest="command", required=True))
    _args = _parser.parse_args()
    raise SystemExit(_args.func(_args))

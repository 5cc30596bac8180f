"""``sylvan train policy NAME``: render the labelled worlds a policy needs (cached), train it, write the
checkpoint the navigator flies (by default the shipped ``mission/onboard/weights/NAME.pt``). Policies
trained otherwise (the DQN, in the forest environment) join the same command through ``others``
(:func:`add_policy_parser`; :mod:`mission.train_cli` wires them).

Rendered shards are cached under ``--data`` by split (``train/``, ``validation/``, ``test/``; a shard's
name says its world, sample count and seed), so a second run, another policy or ``--resume`` renders
nothing again. The per-epoch
training state goes to ``--data/runs/NAME-seedN/last.pt``; ``--resume`` continues from it.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from tqdm import tqdm

from mapping.errors import ConfigError, SimulationError

logger = logging.getLogger(__name__)

DATA_SEED = 0  # the dataset's rendering seed: one cache serves every training seed
DEFAULT_DATA_DIR = Path("out/policy-data")
POLICIES = ("dtc_two_stream", "dronet", "lrf_cnn")

# The shipped size (issue 19: <= 30 min per policy on the CPU): worlds, samples per world, epochs.
DEFAULT_TRAIN_WORLDS = 28
DEFAULT_VALIDATION_WORLDS = 6
DEFAULT_SAMPLES_PER_WORLD = 150
DEFAULT_EPOCHS = {"dtc_two_stream": 6, "dronet": 6, "lrf_cnn": 6}


def load_split(split: str, worlds: int, samples_per_world: int, data_dir: Path, *, progress: bool = True):
    """Renders (or reuses) ``worlds`` world seeds of ``split`` ('train', 'validation', 'test') -> (arrays,
    the world seeds used).

    The seeds are taken in order; a world where the dataset cannot draw its poses (``render_dataset``'s
    ``SimulationError``) is skipped with a warning (and a ``.failed`` note beside the shards, so that it is
    not tried again) and the next seed of the split takes its place: the same arguments always give the
    same worlds.
    """
    from mission.simulated.learning import dataset

    pool = {"train": dataset.TRAIN_SEEDS, "validation": dataset.VALIDATION_SEEDS, "test": dataset.TEST_SEEDS}[
        split
    ]
    if worlds > len(pool):
        raise ConfigError(f"{split} has {len(pool)} worlds, {worlds} asked for")
    out_dir = Path(data_dir) / split
    seeds, paths = [], []
    for world_seed in tqdm(pool, desc=f"{split} worlds", total=worlds, disable=not progress):
        if len(seeds) == worlds:
            break
        failed = dataset.shard_path(out_dir, world_seed, samples_per_world, DATA_SEED).with_suffix(".failed")
        if failed.is_file():  # a world that failed once fails again (rendering is deterministic)
            logger.info("%s world %d skipped: %s", split, world_seed, failed.read_text().strip())
            continue
        try:
            paths += dataset.render_dataset(
                [world_seed], samples_per_world, out_dir, seed=DATA_SEED, progress=False
            )
        except SimulationError as error:
            logger.warning("%s world %d skipped: %s", split, world_seed, error)
            failed.write_text(f"{error}\n")
            continue
        seeds.append(int(world_seed))
    if len(seeds) < worlds:
        raise ConfigError(f"only {len(seeds)} of the {worlds} {split} worlds asked for could be rendered")
    return dataset.load_shards(paths), seeds


def run_train_policy(
    name: str,
    *,
    out: Path | None = None,
    data_dir: Path = DEFAULT_DATA_DIR,
    resume: bool = False,
    seed: int = 0,
    epochs: int | None = None,
    samples_per_world: int = DEFAULT_SAMPLES_PER_WORLD,
    train_worlds: int = DEFAULT_TRAIN_WORLDS,
    validation_worlds: int = DEFAULT_VALIDATION_WORLDS,
    threads: int = 1,
    model: dict | None = None,
    progress: bool = True,
) -> dict:
    """Renders what is missing, trains ``name``, writes its checkpoint -> a summary (checkpoint path,
    epochs, best validation metrics, wall times).

    Raises:
        ConfigError: unknown policy or bad sizes.
    """
    from mission.onboard.learned import checkpoints
    from mission.simulated.learning import dataset
    from mission.simulated.learning.train import TrainConfig, train_policy

    if name not in POLICIES:
        raise ConfigError(f"no trainable policy {name!r}; known: {', '.join(POLICIES)}")
    started = time.perf_counter()
    train, train_seeds = load_split("train", train_worlds, samples_per_world, data_dir, progress=progress)
    validation, val_seeds = load_split(
        "validation", validation_worlds, samples_per_world, data_dir, progress=progress
    )
    render_s = time.perf_counter() - started
    config = TrainConfig(
        policy=name,
        epochs=epochs or DEFAULT_EPOCHS[name],
        seed=seed,
        threads=threads,
        model=model or {},
    )
    run_dir = Path(data_dir) / "runs" / f"{name}-seed{seed}"
    net, info = train_policy(config, train, validation, run_dir, resume=resume, progress=progress)
    out = Path(out) if out is not None else checkpoints.default_policy_path(name)
    training = {
        "train_seeds": [int(train_seeds[0]), int(train_seeds[-1])],
        "validation_seeds": [int(val_seeds[0]), int(val_seeds[-1])],
        "samples_per_world": samples_per_world,
        "data_seed": DATA_SEED,
        "dataset_recipe": dataset.RECIPE_VERSION,
        "config": config.model_dump(mode="json"),
        **{
            key: info[key]
            for key in (
                "epochs_run",
                "best_epoch",
                "stopped_early",
                "train_samples",
                "validation_samples",
                "validation",
                "seed",
            )
        },
        "train_wall_s": round(info["wall_s"], 1),
        "history": [{k: h[k] for k in ("epoch", "lr", "train_loss", "validation")} for h in info["history"]],
    }
    checkpoints.save_policy(out, name, net, training=training)
    summary = {
        "checkpoint": str(out),
        "size_mb": out.stat().st_size / 1e6,
        "render_s": render_s,
        "train_s": info["wall_s"],
        **{key: training[key] for key in ("epochs_run", "best_epoch", "validation")},
    }
    logger.info(
        "%s: %d epochs (best %d), validation %s, trained in %.0f s (+ %.0f s data); wrote %s (%.2f MB)",
        name,
        info["epochs_run"],
        info["best_epoch"] + 1,
        info["validation"],
        info["wall_s"],
        render_s,
        out,
        summary["size_mb"],
    )
    return summary


def add_policy_parser(subparsers, others: dict | None = None) -> argparse.ArgumentParser:
    """Registers ``policy NAME ...`` under ``sylvan train``. ``others``: more trainable names, each with the
    function that trains it from the parsed arguments (``--out``, ``--data``, ``--resume``, ``--seed``,
    ``--threads``, ``--steps``) and returns the exit status."""
    others = dict(others or {})
    parser = subparsers.add_parser(
        "policy", help="train a learned navigator's network (renders its labelled worlds first, cached)"
    )
    parser.add_argument("name", choices=(*POLICIES, *others), help="the navigator whose network to train")
    parser.add_argument(
        "--out", type=Path, default=None, help="checkpoint to write (default the shipped weights/NAME.pt)"
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA_DIR, help="rendered-data cache folder")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run of this seed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=None, help="default: the shipped size's")
    parser.add_argument("--steps", type=int, default=None, help="a reinforcement-learned policy's steps")
    parser.add_argument("--samples-per-world", type=int, default=DEFAULT_SAMPLES_PER_WORLD)
    parser.add_argument("--train-worlds", type=int, default=DEFAULT_TRAIN_WORLDS)
    parser.add_argument("--validation-worlds", type=int, default=DEFAULT_VALIDATION_WORLDS)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    parser.set_defaults(func=_main, other_trainers=others)
    return parser


def _main(args: argparse.Namespace) -> int:
    trainer = args.other_trainers.get(args.name)
    if trainer is not None:
        return trainer(args)
    summary = run_train_policy(
        args.name,
        out=args.out,
        data_dir=args.data,
        resume=args.resume,
        seed=args.seed,
        epochs=args.epochs,
        samples_per_world=args.samples_per_world,
        train_worlds=args.train_worlds,
        validation_worlds=args.validation_worlds,
        threads=args.threads,
    )
    print(summary["checkpoint"])
    return 0

"""``sylvan train policy NAME``: render the labelled worlds a policy needs (cached), train it, write the
checkpoint the navigator flies (by default the shipped ``mission/onboard/weights/NAME.pt``). Policies
trained otherwise (the DQN, in the forest environment) join the same command through ``others``
(:func:`add_policy_parser`; :mod:`mission.train_cli` wires them).

Rendered shards are cached under ``--data`` by split (``train/``, ``validation/``, ``test/``; a shard's
name says its world, sample count and seed), so a second run, another policy or ``--resume`` renders
nothing again; ``--workers N`` renders the missing worlds in N local processes, ``--ray auto|ADDRESS`` as
Ray tasks (:mod:`mapping.tasks`), into the same files. The per-epoch training state goes to
``--data/runs/NAME-seedN/last.pt``; ``--resume`` continues from it. ``--seeds A-B`` is a sweep, one run per
seed on the same executor (:mod:`mission.simulated.learning.sweep`).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from mapping import tasks
from mapping.cli_args import parse_seed_range
from mapping.errors import ConfigError, SimulationError, SylvanError
from mapping.tasks import TaskRunner

logger = logging.getLogger(__name__)

DATA_SEED = 0  # the dataset's rendering seed: one cache serves every training seed
DEFAULT_DATA_DIR = Path("out/policy-data")
POLICIES = ("dtc_two_stream", "dronet", "lrf_cnn")

# The shipped size (issue 19: <= 30 min per policy on the CPU): worlds, samples per world, epochs.
DEFAULT_TRAIN_WORLDS = 28
DEFAULT_VALIDATION_WORLDS = 6
DEFAULT_SAMPLES_PER_WORLD = 150
DEFAULT_EPOCHS = {"dtc_two_stream": 6, "dronet": 6, "lrf_cnn": 6}


def render_split(
    split: str,
    worlds: int,
    samples_per_world: int,
    data_dir: Path,
    *,
    progress: bool = True,
    runner: TaskRunner | None = None,
) -> tuple[list[Path], list[int]]:
    """Renders (or reuses) ``worlds`` world seeds of ``split`` ('train', 'validation', 'test') -> (their
    shards' paths, the world seeds used).

    The seeds are taken in order; a world where the dataset cannot draw its poses (``render_dataset``'s
    ``SimulationError``) is skipped with a warning (and a ``.failed`` note beside the shards, so that it is
    not tried again) and the next seed of the split takes its place: the same arguments always give the
    same worlds, whichever ``runner`` renders them (:class:`~mapping.tasks.TaskRunner`; None: one after
    another here).

    Raises:
        ConfigError: more worlds asked for than the split has, or than could be rendered.
    """
    from mission.simulated.learning import dataset

    pool = {"train": dataset.TRAIN_SEEDS, "validation": dataset.VALIDATION_SEEDS, "test": dataset.TEST_SEEDS}[
        split
    ]
    if worlds > len(pool):
        raise ConfigError(f"{split} has {len(pool)} worlds, {worlds} asked for")
    out_dir = Path(data_dir) / split
    candidates = iter(pool)
    chosen: dict[int, Path] = {}
    while len(chosen) < worlds:
        batch = []  # as many untried seeds as worlds are missing: the serial run's choice, rendered at once
        for world_seed in candidates:
            failed = _failed_note(out_dir, world_seed, samples_per_world)
            if failed.is_file():  # a world that failed once fails again (rendering is deterministic)
                logger.info("%s world %d skipped: %s", split, world_seed, failed.read_text().strip())
                continue
            batch.append(int(world_seed))
            if len(batch) == worlds - len(chosen):
                break
        if not batch:
            break
        rendered = dataset.render_worlds(
            batch, samples_per_world, out_dir, seed=DATA_SEED, progress=progress, runner=runner
        )
        for world_seed, result in rendered.items():
            if isinstance(result, SimulationError):
                logger.warning("%s world %d skipped: %s", split, world_seed, result)
                _failed_note(out_dir, world_seed, samples_per_world).write_text(f"{result}\n")
            else:
                chosen[world_seed] = result
    if len(chosen) < worlds:
        raise ConfigError(f"only {len(chosen)} of the {worlds} {split} worlds asked for could be rendered")
    return list(chosen.values()), list(chosen)


def _failed_note(out_dir: Path, world_seed: int, samples_per_world: int) -> Path:
    from mission.simulated.learning import dataset

    return dataset.shard_path(out_dir, world_seed, samples_per_world, DATA_SEED).with_suffix(".failed")


def load_split(
    split: str,
    worlds: int,
    samples_per_world: int,
    data_dir: Path,
    *,
    progress: bool = True,
    runner: TaskRunner | None = None,
):
    """:func:`render_split`, then its shards loaded -> (arrays, the world seeds used)."""
    from mission.simulated.learning import dataset

    paths, seeds = render_split(split, worlds, samples_per_world, data_dir, progress=progress, runner=runner)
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
    runner: TaskRunner | None = None,
) -> dict:
    """Renders what is missing, trains ``name``, writes its checkpoint -> a summary (checkpoint path,
    epochs, best validation metrics, wall times). ``runner`` renders the worlds (None: one after another
    here; see :func:`render_split`).

    Raises:
        ConfigError: unknown policy or bad sizes.
    """
    from mission.onboard.learned import checkpoints
    from mission.simulated.learning import dataset
    from mission.simulated.learning.train import TrainConfig, train_policy

    if name not in POLICIES:
        raise ConfigError(f"no trainable policy {name!r}; known: {', '.join(POLICIES)}")
    started = time.perf_counter()
    with (runner or TaskRunner()).session():
        train, train_seeds = load_split(
            "train", train_worlds, samples_per_world, data_dir, progress=progress, runner=runner
        )
        validation, val_seeds = load_split(
            "validation", validation_worlds, samples_per_world, data_dir, progress=progress, runner=runner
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
    picklable function that trains it from the parsed arguments (``--out``, ``--data``, ``--resume``,
    ``--seed``, ``--threads``, ``--steps``, ``progress``) and returns its summary (``checkpoint`` among
    its keys)."""
    others = dict(others or {})
    parser = subparsers.add_parser(
        "policy", help="train a learned navigator's network (renders its labelled worlds first, cached)"
    )
    parser.add_argument("name", choices=(*POLICIES, *others), help="the navigator whose network to train")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="checkpoint to write (default the shipped weights/NAME.pt); with --seeds the sweep's folder "
        "(default DATA/sweeps/NAME)",
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA_DIR, help="rendered-data cache folder")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run of this seed")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=0)
    seeds.add_argument(
        "--seeds",
        type=parse_seed_range,
        default=None,
        help="a sweep: one run per seed (A-B or A,B,C), OUT/NAME-seedS.pt each and OUT/sweep.json",
    )
    parser.add_argument("--epochs", type=int, default=None, help="default: the shipped size's")
    parser.add_argument("--steps", type=int, default=None, help="a reinforcement-learned policy's steps")
    parser.add_argument("--samples-per-world", type=int, default=DEFAULT_SAMPLES_PER_WORLD)
    parser.add_argument("--train-worlds", type=int, default=DEFAULT_TRAIN_WORLDS)
    parser.add_argument("--validation-worlds", type=int, default=DEFAULT_VALIDATION_WORLDS)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    tasks.add_arguments(parser, "rendered worlds and --seeds' runs")
    parser.set_defaults(func=_main, other_trainers=others, progress=True)
    return parser


def train_from_args(args: argparse.Namespace) -> dict:
    """Trains one of :data:`POLICIES` from the policy command's parsed arguments -> the summary of
    :func:`run_train_policy` (its worlds rendered by ``--workers``/``--ray``)."""
    return run_train_policy(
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
        progress=args.progress,
        runner=tasks.runner_from_args(args),
    )


def render_from_args(args: argparse.Namespace, runner: TaskRunner) -> None:
    """Renders (or finds) the train and validation worlds a run of ``args`` reads, on ``runner``."""
    for split, worlds in (("train", args.train_worlds), ("validation", args.validation_worlds)):
        render_split(split, worlds, args.samples_per_world, args.data, progress=args.progress, runner=runner)


def _main(args: argparse.Namespace) -> int:
    try:
        tasks.runner_from_args(args).check()  # a Ray address that does not answer: a message in seconds
    except SylvanError as error:
        logger.error("%s", error)
        return 2
    trainer = args.other_trainers.get(args.name, train_from_args)
    if args.seeds is not None:
        from mission.simulated.learning.sweep import run_sweep

        prepare = render_from_args if args.name in POLICIES else None
        for run in run_sweep(trainer, args, prepare)["runs"]:
            print(run["checkpoint"])
        return 0
    print(trainer(args)["checkpoint"])
    return 0

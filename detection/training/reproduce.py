"""Rebuilds the shipped weights and catalogue from nothing: ``python -m detection.training.reproduce``.

Renders the dataset (training worlds 0-49 without the validation seeds, 100 views each; validation worlds,
40 views each), trains the detector with the default :class:`~detection.training.train_detector.TrainConfig`
(seed 0), copies ``detector.pt`` into the weights folder, mines crops with it and trains the crop network
there (``crop_net.pt``, :mod:`detection.training.train_crops`), and rebuilds ``catalogue.sqlite`` there
(:func:`detection.training.bench.build_reference_catalogue`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from detection.runtime.checkpoints import WEIGHTS_DIR, load_checkpoint, save_checkpoint
from detection.runtime.detector import SpeciesDetector
from detection.training.bench import build_reference_catalogue
from detection.training.dataset import RenderConfig, build_dataset, split_for_seed
from detection.training.train_crops import train_shipped
from detection.training.train_detector import TrainConfig, run
from detection.training.training_set import TrainingSet
from mapping import tasks


def reproduce(
    work_dir: Path,
    weights_dir: Path | None = None,
    stop_after: int | None = None,
    runner: tasks.TaskRunner | None = None,
) -> Path:
    """Rebuilds ``detector.pt``, ``crop_net.pt`` and ``catalogue.sqlite`` (see the module docstring).

    Args:
        work_dir: the dataset, the training runs and the mined crops go here; a run found there resumes.
        weights_dir: where the three files are written (default: ``detection/weights/``).
        stop_after: stop the detector's training at this step (a checkpoint to resume from).
        runner: where the dataset's worlds render (None: one after another here); the same files either way.

    Returns:
        The path of the detector checkpoint written.
    """
    work_dir = Path(work_dir)
    weights_dir = Path(weights_dir) if weights_dir else WEIGHTS_DIR
    data = work_dir / "data"
    if not (data / "data.yaml").is_file():
        seeds, runner = range(50), runner or tasks.TaskRunner()
        with runner.session():
            for split, views in (("val", 40), ("train", 100)):
                chosen = [s for s in seeds if split_for_seed(s) == split]
                build_dataset(data, chosen, RenderConfig(views_per_world=views), runner=runner)
    summary = run(data, work_dir / "run", TrainConfig(), resume=True, stop_after=stop_after)
    weights_dir.mkdir(parents=True, exist_ok=True)
    target = weights_dir / "detector.pt"
    model, ckpt = load_checkpoint(summary["checkpoint"])
    extra = {k: ckpt[k] for k in ("train_config", "steps", "train_seeds") if k in ckpt}
    extra.setdefault("steps", ckpt.get("step"))
    extra.setdefault("train_seeds", TrainingSet(data, "train", model.config.class_names).seeds)
    save_checkpoint(target, model, **extra)
    crop_weights = train_shipped(data, work_dir / "crops", target, weights_dir / "crop_net.pt")
    build_reference_catalogue(weights_dir / "catalogue.sqlite", SpeciesDetector.load(target, crop_weights))
    return target


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    parser = argparse.ArgumentParser(
        prog="python -m detection.training.reproduce",
        description="rebuild detection/weights/ (dataset, training, catalogue)",
    )
    parser.add_argument("--work", type=Path, default=Path("runs/reproduce"))
    parser.add_argument(
        "--stop-after", type=int, default=None, help="stop training at this step (see weights/README)"
    )
    parser.add_argument(
        "--weights", type=Path, default=None, help="write the three files here (default: detection/weights/)"
    )
    tasks.add_arguments(parser, "the dataset's worlds")
    args = parser.parse_args()
    print(reproduce(args.work, args.weights, stop_after=args.stop_after, runner=tasks.runner_from_args(args)))


if __name__ == "__main__":
    main()

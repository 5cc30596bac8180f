"""Where the detection AP goes, on validation worlds: the shipped inference settings beside the one-pass ones.

For each setting the catalogue is rebuilt for it (:func:`detection.training.bench.build_reference_catalogue`:
the embeddings depend on the crop-network passes), then the same rendered views are scored
(:func:`detection.training.evaluation.score_views`): mAP@0.5 per species, recall at 5-20 m, the AUROC of every
open-set score, the recall per box size, the species-oracle mAP and the species swaps, and the CPU time per
frame on one thread. Validation worlds only (``split_for_seed == "val"``, never trained on; 4-24 calibrate the
catalogue, so the default is 29-49 and 54-74): the settings were chosen on them, the test worlds (>= 10000)
are for ``bench detection``.

Usage: ``.venv/bin/python bench/detection_breakdown.py [--seeds 29,34,...] [--views 40]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from detection.runtime.catalogue import Catalogue
from detection.runtime.checkpoints import default_weights_path
from detection.runtime.detector import ONE_PASS_SETTINGS, SpeciesDetector
from detection.runtime.novelty import NoveltyChecker
from detection.training.bench import (
    build_reference_catalogue,
    refuse_trained_seeds,
    render_views,
)
from detection.training.dataset import split_for_seed
from detection.training.evaluation import format_breakdown, score_views
from mapping.cli_args import parse_seed_range

SETTINGS = {"one-pass": ONE_PASS_SETTINGS, "shipped": {}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="29,34,39,44,49,54,59,64,69,74")
    parser.add_argument("--views", type=int, default=40)
    args = parser.parse_args()
    seeds = parse_seed_range(args.seeds)
    if any(split_for_seed(s) != "val" for s in seeds):
        raise SystemExit(f"validation seeds only (seed % 5 == 4, under 10000): {seeds}")
    refuse_trained_seeds(seeds, default_weights_path())
    torch.set_num_threads(1)
    views = list(render_views(seeds, args.views))
    for name, options in SETTINGS.items():
        detector = SpeciesDetector.load(**options)
        with tempfile.TemporaryDirectory() as tmp:
            path = build_reference_catalogue(Path(tmp) / "catalogue.sqlite", detector)
            with Catalogue.open(path, create=False) as catalogue:
                checker = NoveltyChecker.from_catalogue(catalogue, detector.version)
        t = time.process_time()
        f = score_views(detector, checker, views)
        cpu_ms = (time.process_time() - t) / len(views) * 1e3
        print(f"== {name} {options or ''}: {detector.version}")
        print(
            f"map50={f['map50']:.3f} "
            + " ".join(f"{s}={a:.3f}" for s, a in sorted(f["ap50_per_species"].items()))
        )
        print(
            f"recall_5_20m={f['recall_5_20m']:.3f} auroc "
            + " ".join(f"{m}={a:.3f}" for m, a in f["auroc"].items())
            + f" (known={f['num_known_detections']} novel={f['num_novel_detections']})"
        )
        for line in format_breakdown(f):
            print(line)
        print(f"cpu_ms_per_frame={cpu_ms:.1f} (detector, crop network and catalogue check, one thread)")


if __name__ == "__main__":
    main()

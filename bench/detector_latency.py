"""Detector latency on one CPU thread: median ms per 320x320 frame (letterbox + network + NMS + the crop
network's passes over the candidates) on a view of test world 10000, the crop network per box, and params
(detector + crop network).

Usage: ``.venv/bin/python bench/detector_latency.py [--repeats 50] [--frames 40] [--weights PATH]``. Prints
the figures; the last line is ``latency_ms=<median> p90_ms=<p90> params=<n>``. Timings on a shared machine
are noisy: the median of ``--repeats`` runs is reported, with the network alone beside it for comparison,
and, over ``--frames`` views of validation worlds (a frame's cost depends on how many boxes the crop network
checks), the shipped settings beside the one-pass ones of ``bench/detection_breakdown.py``, timed in turn.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from detection.runtime.detector import ONE_PASS_SETTINGS, SpeciesDetector
from detection.runtime.network import count_parameters
from detection.runtime.preprocess import to_tensor
from detection.training.bench import render_views

VALIDATION_SEEDS = [54, 59, 64, 69, 74]  # never trained on, nor used by the catalogue


def side_by_side(weights: Path | None, frames: int) -> None:
    """Median and p90 ms per frame over validation views: the shipped settings, then the one-pass ones."""
    detectors = {
        "shipped": SpeciesDetector.load(weights),
        "one-pass": SpeciesDetector.load(weights, **ONE_PASS_SETTINGS),
    }
    per_world = max(1, -(-frames // len(VALIDATION_SEEDS)))
    images = [v.image_rgb for _, v in render_views(VALIDATION_SEEDS, per_world, split="val")][:frames]
    times = {name: [] for name in detectors}
    with torch.inference_mode():
        for image in images:
            for name, detector in detectors.items():
                t = time.perf_counter()
                detector.detect_one(image)
                times[name].append(time.perf_counter() - t)
    for name, values in times.items():
        ms = np.array(values) * 1e3
        median, p90 = np.median(ms), np.quantile(ms, 0.9)
        print(f"{len(images)} validation frames, {name}: median {median:.1f} ms, p90 {p90:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument(
        "--frames", type=int, default=40, help="validation frames timed side by side (0: none)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    detector = SpeciesDetector.load(args.weights)
    # A view of a test world (letterboxed size), as in flight; and a frame of noise, where the crop network
    # checks its most boxes (``max_checked``).
    _, view = next(render_views([10_000], 1))
    frame = cv2.resize(view.image_rgb, (320, 320))
    noise = np.random.default_rng(0).integers(0, 255, (320, 320, 3), dtype=np.uint8)
    x = to_tensor([frame])
    full, net, worst = [], [], []
    with torch.inference_mode():
        for _ in range(5):
            detector.detect_one(frame)
        for _ in range(args.repeats):
            t = time.perf_counter()
            detector.detect_one(frame)
            full.append(time.perf_counter() - t)
            t = time.perf_counter()
            detector.net(x)  # the copy detect_one runs (ONNX Runtime), not the torch model as trained
            net.append(time.perf_counter() - t)
            t = time.perf_counter()
            detector.detect_one(noise)
            worst.append(time.perf_counter() - t)
    full_ms, net_ms = np.array(full) * 1e3, np.array(net) * 1e3
    print(f"model {detector.version}, 1 thread, {args.repeats} runs")
    print(f"detector network only (ONNX Runtime): median {np.median(net_ms):.1f} ms")
    print(f"frame of noise: median {np.median(worst) * 1e3:.1f} ms")
    print(f"test view: {len(detector.detect_one(frame))} detections")
    params = count_parameters(detector.model)
    if detector.embedder is not None:
        params += count_parameters(detector.embedder.model)
        for n in (1, 8):
            boxes = np.array([[20.0 + 30 * k, 40.0, 44.0 + 30 * k, 70.0] for k in range(n)])
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                detector.embedder.embed(frame, boxes)
                times.append(time.perf_counter() - t)
            print(f"crop network, {n} box(es): median {np.median(times) * 1e3:.2f} ms")
    if args.frames > 0:
        side_by_side(args.weights, args.frames)
    print(f"latency_ms={np.median(full_ms):.1f} p90_ms={np.quantile(full_ms, 0.9):.1f} params={params}")


if __name__ == "__main__":
    main()

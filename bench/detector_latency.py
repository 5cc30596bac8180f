"""Detector latency on one CPU thread: median ms per 320x320 frame (letterbox + network + NMS), and params.

Usage: ``.venv/bin/python bench/detector_latency.py [--repeats 50] [--weights PATH]``. Prints the figures;
the last line is ``latency_ms=<median> p90_ms=<p90> params=<n>``. Timings on a shared machine are noisy:
the median of ``--repeats`` runs is reported, with the network alone beside it for comparison.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from detection.model import SpeciesDetector, count_parameters, to_tensor


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--weights", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    detector = SpeciesDetector.load(args.weights)
    frame = np.random.default_rng(0).integers(0, 255, (320, 320, 3), dtype=np.uint8)
    x = to_tensor([frame])
    full, net = [], []
    with torch.inference_mode():
        for _ in range(5):
            detector.detect_one(frame)
        for _ in range(args.repeats):
            t = time.perf_counter()
            detector.detect_one(frame)
            full.append(time.perf_counter() - t)
            t = time.perf_counter()
            detector.model(x)
            net.append(time.perf_counter() - t)
    full_ms, net_ms = np.array(full) * 1e3, np.array(net) * 1e3
    print(f"model {detector.version}, 1 thread, {args.repeats} runs")
    print(f"network only: median {np.median(net_ms):.1f} ms")
    print(
        f"latency_ms={np.median(full_ms):.1f} p90_ms={np.quantile(full_ms, 0.9):.1f} "
        f"params={count_parameters(detector.model)}"
    )


if __name__ == "__main__":
    main()

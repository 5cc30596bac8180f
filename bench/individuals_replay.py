"""Record a closed-loop survey once, then replay the onboard individuals code over it as often as needed.

``--record DIR``: flies the default world (``--seed``) with the embedded station and keeps every stereo frame
the detector hook saw, its estimate, the true trajectory and the true specimens in ``DIR/flight.pkl``
(~1.8 GB for the default world). ``--replay DIR``: runs a fresh Spotter over the recorded frames (the
detector's output is cached in ``DIR/detections.pkl`` after the first replay, so later replays time only the
tracking), and prints report.json's ``individuals`` object, the thread CPU per frame of everything after the
detector, and the radio latency of the replayed records (:func:`individuals.radio_latencies_s`). A replay
gives the records the live flight gave: the Spotter is deterministic over the same frames.

    .venv/bin/python bench/individuals_replay.py --record /tmp/seed7 --seed 7
    .venv/bin/python bench/individuals_replay.py --replay /tmp/seed7
"""

from __future__ import annotations

import argparse
import json
import logging
import pickle
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from detection.runtime.sighting import Sighting, apply_update
from mapping.frames import LocalTangentPlane
from mapping.messages import StereoFrame
from mission.onboard.sightings_pipeline import load_spotter
from mission.simulated.fly import flight_mission, flight_scenario, fly_mission
from mission.simulated.individuals_report import summarise_individuals
from sim.camera import rig_from_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from individuals import radio_latencies_s  # noqa: E402  (a bench script beside this one)


def record(directory: Path, seed: int | None) -> None:
    """Flies the world once and keeps what a replay needs in ``directory/flight.pkl``."""
    directory.mkdir(parents=True, exist_ok=True)
    frames = []

    def keep(frame: StereoFrame, state) -> None:
        frames.append((frame.t_ns, frame.image_left.copy(), frame.image_right.copy(), state))

    scenario = flight_scenario(None, seed, 320)
    flight = fly_mission(
        directory / "report", scenario, flight_mission(None, scenario), frame_hook=keep, progress=False
    )
    specimens = flight.summary.sightings["specimens"]  # the truth: species, base position, height
    with open(directory / "flight.pkl", "wb") as handle:
        pickle.dump(
            {"seed": seed, "frames": frames, "truth": flight.log.truth, "specimens": specimens}, handle
        )
    print(json.dumps({"recorded_frames": len(frames), "individuals": flight.summary.individuals}))


def replay(directory: Path) -> dict:
    """Replays the Spotter over a recording; returns (and prints) the figures."""
    with open(directory / "flight.pkl", "rb") as handle:
        recorded = pickle.load(handle)
    scenario = flight_scenario(None, recorded["seed"], 320)
    rig = rig_from_config(scenario.camera)
    h = scenario.world.home
    home = LocalTangentPlane(h.lat_deg, h.lon_deg, h.alt_m)
    spotter, entries = load_spotter(rig, home)
    cache_path = directory / "detections.pkl"
    cache = pickle.loads(cache_path.read_bytes()) if cache_path.exists() else {}
    detect = spotter.detector.detect_one
    latest, queued, cpu_ms = {}, [], []

    def take(t_ns: int, records: list) -> None:
        for record in records:
            queued.append((t_ns, record))
            if isinstance(record, Sighting):
                latest[record.sighting_id] = record.metadata
            else:
                latest[record.sighting_id] = apply_update(latest[record.sighting_id], record)

    for t_ns, left, right, state in recorded["frames"]:
        if t_ns not in cache:
            cache[t_ns] = detect(left)
        spotter.detector.detect_one = lambda image, t_ns=t_ns: cache[t_ns]
        start = time.thread_time()
        records = spotter.process(StereoFrame(t_ns, left, right), state)
        cpu_ms.append((time.thread_time() - start) * 1e3)
        take(t_ns, records)
    take(recorded["frames"][-1][0], spotter.flush())
    cache_path.write_bytes(pickle.dumps(cache))
    specimens = [
        SimpleNamespace(
            species_id=s["species_id"], position_world_m=np.array(s["position_world_m"]),
            height_m=s["height_m"],
        )
        for s in recorded["specimens"]
    ]  # fmt: skip
    figures = summarise_individuals(
        list(latest.values()), specimens, home, {e.species_id for e in entries}, recorded["truth"], rig
    )
    latencies = []
    for seed in (0, 1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            latencies += radio_latencies_s(queued, Path(tmp), seed=seed)
    figures.update(
        cpu_ms_median=float(np.median(cpu_ms)), cpu_ms_p90=float(np.percentile(cpu_ms, 90)),
        cpu_ms_mean=float(np.mean(cpu_ms)), records=len(queued),
        radio_latency_median_s=float(np.median(latencies)), radio_latency_max_s=float(np.max(latencies)),
        radio_within_2s_fraction=float(np.mean(np.array(latencies) <= 2.0)),
    )  # fmt: skip
    print(json.dumps(figures))
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--record", type=Path, metavar="DIR")
    group.add_argument("--replay", type=Path, metavar="DIR")
    parser.add_argument("--seed", type=int, default=None, help="world seed to record (default: the world's)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.record:
        record(args.record, args.seed)
    else:
        replay(args.replay)


if __name__ == "__main__":
    main()

"""Individuals figures (issue 16): what reaches the review queue per true specimen, how well it is placed,
what the tracking costs onboard, and how fast a new individual crosses a lossy telemetry radio.

For each world seed, one closed-loop survey of the default world with the embedded station
(:func:`mission.simulated.fly.fly_mission`, the estimate flies the drone) gives report.json's
``individuals`` object. The records the drone queued, at the mission times it queued them, are then sent
again over a simulated 57.6 kbit/s radio with 10 % loss (:mod:`mission.link.lossy_channel`, the real sender,
receiver and station store on a simulated clock): the latency of an individual is from the moment its first
record was queued (its track confirmed) to the moment the station holds that record's metadata and
thumbnail.

    .venv/bin/python bench/individuals.py [--seeds 0,1,2] [--out /tmp/individuals] [--loss 0.1]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from detection.runtime.sighting import Sighting
from mapping.cli_args import parse_seed_range
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_link
from mission.link.outbox import Outbox
from mission.link.packet import STATUS_OK
from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender, SenderConfig
from mission.simulated.fly import flight_mission, flight_scenario, fly_mission
from mission.station.store import StationStore

logger = logging.getLogger(__name__)


def radio_latencies_s(
    records: list, work_dir: Path, rate_bps: float = 57_600.0, loss: float = 0.1, seed: int = 0,
    config: SenderConfig | None = None,
) -> list[float]:
    """Seconds from queueing each first record to the station holding its metadata and thumbnail.

    Args:
        records: (mission t_ns, record) in queue order, as :attr:`Flight.records` holds them.
        work_dir: where the outbox and station files go.
        rate_bps, loss: the radio (both directions; 10 bits on air per byte, 8N1).
        config: the drone sender's settings (default: ``SenderConfig.radio(rate_bps)``).
    """
    key = os.urandom(32)
    profile = ChannelProfile(
        bandwidth_bps=rate_bps, latency_s=0.05, jitter_s=0.02, loss=loss, bits_per_byte=10
    )
    up = SimChannel(profile, np.random.default_rng([seed, 1]))
    down = SimChannel(profile, np.random.default_rng([seed, 2]))
    latencies = []
    with Outbox(work_dir / "outbox.db") as outbox, StationStore(work_dir / "station.db") as store:
        sender = DroneSender(outbox, key, config or SenderConfig.radio(rate_bps))
        receiver = StationReceiver(store, key, mtu_bytes=255)
        waiting: dict[str, float] = {}
        checked = [0.0]

        def arrived(now: float) -> bool:
            if now - checked[0] >= 0.05:  # the store is read at most every 50 ms of link time
                checked[0] = now
                for sighting_id, queued_s in list(waiting.items()):
                    parts = (store.part_status(sighting_id, 0), store.part_status(sighting_id, 1))
                    if parts == (STATUS_OK, STATUS_OK):
                        latencies.append(now - queued_s)
                        del waiting[sighting_id]
            return False

        now = 0.0
        for t_ns, record in records:
            t_s = t_ns * 1e-9
            if t_s > now:
                now += run_link(
                    sender, receiver, up, down, until_s=t_s, start_s=now, stop_when=arrived
                ).sim_time_s
            outbox.put(record)
            if isinstance(record, Sighting):
                waiting[record.sighting_id] = max(now, t_s)
        end = run_link(
            sender, receiver, up, down, until_s=now + 600.0, start_s=now,
            stop_when=lambda t: arrived(t) or not waiting,
        )  # fmt: skip
        logger.info("radio: %.0f s after the last record, %d never arrived", end.sim_time_s, len(waiting))
        latencies += [float("inf")] * len(waiting)
    return latencies


def run(seeds: list[int | None], out: Path, loss: float = 0.1) -> list[dict]:
    """Flies each seed's world and measures it; returns one row of figures per flight."""
    rows = []
    for seed in seeds:
        scenario = flight_scenario(None, seed, 320)
        flight = fly_mission(out / f"seed{seed}", scenario, flight_mission(None, scenario), progress=False)
        ind = dict(flight.summary.individuals or {})
        detector = (flight.summary.sightings or {}).get("detector", {})
        with tempfile.TemporaryDirectory() as tmp:
            latencies = radio_latencies_s(flight.records, Path(tmp), loss=loss, seed=seed or 0)
        row = {
            "seed": scenario.seed,
            **ind,
            "per_specimen": ind["count"] / max(1, ind["specimens_in_world"]),
            "false_fraction": ind["false_count"] / max(1, ind["count"]),
            "track_ms_median": detector.get("track_ms_median"),
            "track_ms_p90": detector.get("track_ms_p90"),
            "radio_latency_median_s": float(np.median(latencies)) if latencies else None,
            "radio_latency_max_s": float(np.max(latencies)) if latencies else None,
            "radio_within_2s_fraction": float(np.mean(np.array(latencies) <= 2.0)) if latencies else None,
            "records": len(flight.records),
        }
        rows.append(row)
        print(json.dumps(row))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seeds", type=parse_seed_range, default=None, help="world seeds (default: the world's)"
    )
    parser.add_argument("--out", type=Path, default=Path("out/bench-individuals"))
    parser.add_argument("--loss", type=float, default=0.1, help="radio packet loss, both directions")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    run(args.seeds if args.seeds is not None else [None], args.out, args.loss)


if __name__ == "__main__":
    main()

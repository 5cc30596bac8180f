"""Sightings link figures (issue 8).

1. Station ingest rate: (a) the receiver alone fed pre-encoded packets (decode + validate + SQLite commit),
   (b) end to end over UDP on loopback with the drone in its own process (`sylvan link-send`).
2. Time for one sighting (metadata, then thumbnail, then the burst) to arrive over a simulated 57.6 kbit/s
   telemetry radio (UART 8N1: 10 bits/byte), as 255-byte packets and as MAVLink 2 TUNNEL frames, with 0 %
   and 10 % loss, on the simulator's clock.

    .venv/bin/python bench/link_throughput.py [--sightings 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from detection.runtime.sighting import Sighting
from mission.link import packet as pk
from mission.link.sender import DroneSender, SenderConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the test helpers
from mission.link.lossy_channel import ChannelProfile, SimChannel, run_link
from mission.link.outbox import Outbox
from mission.link.receiver import StationReceiver
from mission.station.service import Station
from mission.station.store import StationStore
from tests.mission.link.fixtures import make_sighting  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))


def receiver_ingest(n: int, workdir: Path) -> float:
    """Sightings/s the station receiver stores from pre-encoded packets (group commit every 256 chunks)."""
    session = b"stationS"
    codec = pk.PacketCodec(KEY)
    sightings = [make_sighting(np.random.default_rng(i), i) for i in range(n)]
    packets = [
        codec.encode(pk.DATA, session, pk.encode_data(pk.DataChunk(s.sighting_id, j, len(p), 0, p)))
        for s in sightings
        for j, p in enumerate(s.parts())
    ]
    store = StationStore(workdir / f"ingest-{time.monotonic_ns()}.db")
    receiver = StationReceiver(store, KEY, session=session)
    start = time.perf_counter()
    for k, data in enumerate(packets, start=1):
        receiver.receive(data, ("drone", 1), 0.0)
        if k % 256 == 0:
            receiver.poll(0.0)
    receiver.poll(0.0)
    elapsed = time.perf_counter() - start
    assert store.counts()["pending"] == n
    store.close()
    return n / elapsed


def loopback_ingest(n: int, workdir: Path) -> tuple[float, float]:
    """(sightings/s over the whole drone process run, sightings/s between first and last arrival)."""
    tag = time.monotonic_ns()
    outbox_path = workdir / f"outbox-{tag}.db"
    rng = np.random.default_rng(1)
    with Outbox(outbox_path) as outbox:
        for i in range(n):
            outbox.put(make_sighting(rng, i))
    station = Station(workdir / f"station-{tag}.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    key_file = workdir / f"key-{tag}"
    key_file.write_text(station.link_key.hex())
    try:
        cmd = [sys.executable, "-m", "mission.link.cli", "link-send", "--outbox", str(outbox_path),
               "--key-file", str(key_file), "--to", f"udp:127.0.0.1:{station.link_address[1]}",
               "--timeout", "300"]  # fmt: skip
        start = time.perf_counter()
        subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT)), check=True, capture_output=True)
        total = time.perf_counter() - start
        with station.store.lock:
            first, last = station.store.conn.execute(
                "SELECT min(received_utc), max(received_utc) FROM images"
            ).fetchone()
        from datetime import datetime

        span = (datetime.fromisoformat(last[:-1]) - datetime.fromisoformat(first[:-1])).total_seconds()
        assert station.store.counts()["pending"] == n
    finally:
        station.stop()
    return n / total, n / max(span, 1e-6)


def textured_jpeg(rng: np.random.Generator, width: int, height: int, quality: int = 75) -> bytes:
    noise = rng.normal(128, 60, (height, width, 3)).astype(np.float32)
    image = cv2.GaussianBlur(noise, (0, 0), 3.0).clip(0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def radio_arrival(mtu: int, overhead: int, loss: float, seed: int, workdir: Path) -> dict[str, float]:
    """Simulated seconds until metadata, thumbnail and whole burst of one sighting are stored."""
    rng = np.random.default_rng(seed)
    sighting = Sighting.create(
        t_ns=0, lat_deg=46.5, lon_deg=7.9, alt_m=1200, uncertainty_m=3, novel=True,
        thumbnail_jpeg=textured_jpeg(rng, 96, 96),
        burst_jpeg=[textured_jpeg(rng, 320, 240) for _ in range(3)],
    )  # fmt: skip
    tag = time.monotonic_ns()
    outbox = Outbox(workdir / f"radio-outbox-{tag}.db")
    outbox.put(sighting)
    store = StationStore(workdir / f"radio-station-{tag}.db")
    config = SenderConfig.radio(57600.0, mtu_bytes=mtu)
    sender, receiver = DroneSender(outbox, KEY, config), StationReceiver(store, KEY, mtu_bytes=mtu)
    profile = ChannelProfile(bandwidth_bps=57600.0, bits_per_byte=10, latency_s=0.05, jitter_s=0.02,
                             loss=loss, overhead_bytes=overhead)  # fmt: skip
    up = SimChannel(profile, np.random.default_rng(seed + 1))
    down = SimChannel(profile, np.random.default_rng(seed + 2))
    times: dict[str, float] = {}

    def stop(now: float) -> bool:
        if "metadata_s" not in times and store.part_status(sighting.sighting_id, 0) is not None:
            times["metadata_s"] = now
        if "thumbnail_s" not in times and store.part_status(sighting.sighting_id, 1) is not None:
            times["thumbnail_s"] = now
        return sender.idle()

    result = run_link(sender, receiver, up, down, until_s=3600.0, stop_when=stop)
    times["all_images_s"] = result.sim_time_s
    times["thumbnail_bytes"] = len(sighting.thumbnail_jpeg)
    times["burst_bytes"] = sum(len(b) for b in sighting.burst_jpeg)
    outbox.close()
    store.close()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sightings", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        rates = [receiver_ingest(args.sightings, workdir) for _ in range(args.repeats)]
        runs = ", ".join(f"{r:.0f}" for r in rates)
        print(f"station receiver ingest: median {statistics.median(rates):.0f} sightings/s (runs {runs}; "
              "3 parts each, ~1.9 kB)")  # fmt: skip
        loop = [loopback_ingest(args.sightings, workdir) for _ in range(args.repeats)]
        whole, span = statistics.median(r[0] for r in loop), statistics.median(r[1] for r in loop)
        print(f"UDP loopback end to end: median {whole:.0f} sightings/s incl. drone process start-up, "
              f"{span:.0f} sightings/s first-to-last arrival")  # fmt: skip
        for name, mtu, overhead in (("255-byte radio packets", 255, 0), ("MAVLink 2 TUNNEL", 128, 17)):
            for loss in (0.0, 0.1):
                runs = [radio_arrival(mtu, overhead, loss, seed, workdir) for seed in range(args.repeats)]
                med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
                print(
                    f"57.6 kbit/s, {name}, loss {loss:.0%}: metadata {med['metadata_s']:.2f} s, "
                    f"thumbnail ({med['thumbnail_bytes']:.0f} B) {med['thumbnail_s']:.2f} s, 3-frame burst "
                    f"({med['burst_bytes']:.0f} B) {med['all_images_s']:.1f} s (simulated clock, median)"
                )


if __name__ == "__main__":
    main()

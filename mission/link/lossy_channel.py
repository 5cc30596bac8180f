"""A lossy-link simulator on a simulated clock, for tests and benchmarks.

Each direction is a :class:`SimChannel`: packets queue for the radio (``bandwidth_bps`` serialisation, a
bounded queue with tail drop), then arrive after ``latency_s`` plus a random extra delay up to ``jitter_s``
(which reorders them), unless lost (``loss``), sent during an outage, or corrupted (``corrupt``: one byte
flipped, which the receiver must reject). :func:`run_link` drives a DroneSender and a StationReceiver
(:func:`run_fleet` several drones and one receiver) as a discrete-event simulation, so minutes of link time
take seconds.
"""

from __future__ import annotations

import heapq
import itertools
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mission.link.receiver import StationReceiver
from mission.link.sender import DroneSender

log = logging.getLogger(__name__)


@dataclass
class ChannelProfile:
    """One direction of a link.

    Attributes:
        bandwidth_bps: air rate (bit/s); None for unlimited.
        latency_s: one-way propagation + processing delay (s).
        jitter_s: extra uniform random delay in [0, jitter_s] (s); reorders packets.
        loss: probability a packet is lost.
        corrupt: probability one byte of a delivered packet is flipped.
        duplicate: probability a delivered packet arrives twice.
        outages: (start_s, end_s) intervals during which every packet is lost.
        queue_bytes: radio buffer; packets that do not fit are dropped.
        bits_per_byte: 10 for a UART radio with 8N1 framing.
        overhead_bytes: carrier bytes per packet on air (e.g. ~17 for a MAVLink 2 TUNNEL frame, whose
            128-byte payload field the packet already fills when full).
    """

    bandwidth_bps: float | None = None
    latency_s: float = 0.01
    jitter_s: float = 0.0
    loss: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    outages: list[tuple[float, float]] = field(default_factory=list)
    queue_bytes: int = 64 * 1024
    bits_per_byte: int = 8
    overhead_bytes: int = 0


class SimChannel:
    """One direction of the simulated link (seeded, replayable)."""

    def __init__(self, profile: ChannelProfile, rng: np.random.Generator) -> None:
        self.profile = profile
        self.rng = rng
        self.stats: Counter[str] = Counter()
        self._busy_until_s = 0.0
        self._queue: list[tuple[float, int, bytes]] = []
        self._counter = itertools.count()

    def _in_outage(self, t_s: float) -> bool:
        return any(start <= t_s < end for start, end in self.profile.outages)

    def send(self, data: bytes, now_s: float) -> None:
        p = self.profile
        self.stats["sent"] += 1
        self.stats["bytes_sent"] += len(data)
        start = max(now_s, self._busy_until_s)
        if p.bandwidth_bps is not None:
            backlog = (start - now_s) * p.bandwidth_bps / p.bits_per_byte
            on_air = len(data) + p.overhead_bytes
            if backlog + on_air > p.queue_bytes:
                self.stats["queue_drop"] += 1
                return
            self._busy_until_s = start + on_air * p.bits_per_byte / p.bandwidth_bps
        else:
            self._busy_until_s = start
        if self._in_outage(self._busy_until_s):
            self.stats["outage_drop"] += 1
            return
        if self.rng.random() < p.loss:
            self.stats["lost"] += 1
            return
        if self.rng.random() < p.corrupt:
            buf = bytearray(data)
            buf[int(self.rng.integers(len(buf)))] ^= int(self.rng.integers(1, 256))
            data = bytes(buf)
            self.stats["corrupted"] += 1
        copies = 2 if self.rng.random() < p.duplicate else 1
        for _ in range(copies):
            arrive = self._busy_until_s + p.latency_s + self.rng.uniform(0.0, p.jitter_s)
            heapq.heappush(self._queue, (arrive, next(self._counter), data))

    def next_arrival_s(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def pop_due(self, now_s: float) -> list[bytes]:
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            out.append(heapq.heappop(self._queue)[2])
        self.stats["delivered"] += len(out)
        return out


@dataclass
class LinkRunResult:
    """End of a simulated run: simulated time taken, whether everything was delivered, channel stats."""

    sim_time_s: float
    delivered_all: bool
    uplink: Counter
    downlink: Counter
    steps: int


def run_link(
    sender: DroneSender,
    receiver: StationReceiver,
    uplink: SimChannel,
    downlink: SimChannel,
    until_s: float,
    start_s: float = 0.0,
    stop_when: Callable[[float], bool] | None = None,
    station_tick_s: float = 0.02,
) -> LinkRunResult:
    """Run sender and receiver over the simulated channels until the outbox is empty (or ``until_s``).

    The station commits and acknowledges at most every ``station_tick_s`` (its group-commit interval).
    """
    return run_fleet([(sender, uplink, downlink)], receiver, until_s, start_s, stop_when, station_tick_s)


def run_fleet(
    drones: list[tuple[DroneSender, SimChannel, SimChannel]],
    receiver: StationReceiver,
    until_s: float,
    start_s: float = 0.0,
    stop_when: Callable[[float], bool] | None = None,
    station_tick_s: float = 0.02,
) -> LinkRunResult:
    """Run several drones (each a sender with its uplink and downlink) into one station receiver, until every
    outbox is empty, ``stop_when(now)`` or ``until_s``; the station's packets go back to the drone they are
    addressed to. The result's channel stats are the first drone's."""
    now = start_s
    next_station_s = start_s
    steps = 0
    addresses = [("drone", k) for k in range(len(drones))]
    by_address = dict(zip(addresses, drones, strict=True))
    while now <= until_s:
        steps += 1
        for address, (_, uplink, _) in by_address.items():
            for data in uplink.pop_due(now):
                receiver.receive(data, address, now)
        if now >= next_station_s:
            for data, address in receiver.poll(now):
                by_address[address][2].send(data, now)
            next_station_s = now + station_tick_s
        for sender, uplink, downlink in drones:
            for data in downlink.pop_due(now):
                sender.receive(data, now)
            for data in sender.poll(now):
                uplink.send(data, now)
        done = stop_when(now) if stop_when else all(sender.idle() for sender, _, _ in drones)
        if done:
            return LinkRunResult(now - start_s, True, drones[0][1].stats, drones[0][2].stats, steps)
        candidates = [next_station_s]
        for sender, uplink, downlink in drones:
            candidates.append(sender.next_wakeup_s(now))
            for channel in (uplink, downlink):
                arrival = channel.next_arrival_s()
                if arrival is not None:
                    candidates.append(arrival)
        # Advance to the next event (at least a microsecond, so timers that are due now cannot spin).
        now = max(now + 1e-6, min(candidates))
    return LinkRunResult(now - start_s, False, drones[0][1].stats, drones[0][2].stats, steps)

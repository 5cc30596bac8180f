"""Drone side of the link: sends outbox parts in chunks until the station acknowledges them durably.

Sans-IO: the carrier (UDP, MAVLink, the simulator) calls ``poll(now_s)`` for packets to send and
``receive(packet, now_s)`` for what arrived; ``next_wakeup_s`` says when to call ``poll`` again. Any clock
works (the simulator's, ``time.monotonic``).

Reliability: every chunk is retransmitted until acknowledged (per-chunk timers, RTT estimated as in
RFC 6298 with Karn's rule, exponential backoff). Sending is paced to ``rate_bps`` so a slow radio is not
flooded, and the number of unacknowledged chunks is capped. When nothing has been heard from the station for
a while (an outage) only one probe is sent per backoff interval. A part is marked delivered in the outbox
only on the station's PART_DONE, which the station sends after its commit: a crash on either side at any
moment means at worst a part is sent again, and the station deduplicates by sighting id.

The parts in hand go in the outbox's priority order (a new individual's metadata before the bursts read
earlier); on a link that reorders little (``fast_retransmit_after``, the radio settings), a chunk is resent as
soon as one sent several sends after it is acknowledged, without waiting for its timeout.

Given a catalogue sink (the onboard catalogue), the sender also keeps it in step with the station's: its
HELLO and periodic CATALOGUE_STATUS packets say the applied revision, and the station's CATALOGUE packets are
applied in revision order (:mod:`mission.link.catalogue_link`).
"""

from __future__ import annotations

import logging
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from mission.link import packet as pk
from mission.link.catalogue_link import CatalogueClient
from mission.link.catalogue_sync import CatalogueSink
from mission.link.outbox import Outbox, OutboxFullError

log = logging.getLogger(__name__)


class SenderConfig(BaseModel):
    """Sender tuning. Defaults suit a fast IP link; see ``radio()`` for a 57.6 kbit/s telemetry radio."""

    model_config = ConfigDict(extra="forbid")

    mtu_bytes: int = Field(default=1200, ge=96, le=65000)
    rate_bps: float | None = Field(default=None, gt=0, description="pacing rate (bit/s); None: unpaced")
    window_chunks: int = Field(default=64, ge=1, le=4096)
    lookahead_parts: int = Field(default=64, ge=1, le=10000)
    initial_rto_s: float = Field(default=1.0, gt=0)
    min_rto_s: float = Field(default=0.2, gt=0)
    max_rto_s: float = Field(default=8.0, gt=0)
    hello_interval_s: float = Field(default=1.0, gt=0)
    outage_after_s: float = Field(default=3.0, gt=0, description="silence after which only probes are sent")
    fast_retransmit_after: int | None = Field(
        default=None, ge=1, description="resend a chunk once one sent this many sends later is acknowledged"
    )
    refill_interval_s: float = Field(
        default=0.5, gt=0, description="how often an idle sender rereads the outbox"
    )
    catalogue_interval_s: float = Field(
        default=5.0, gt=0, description="catalogue status interval once in step (the idle drone's contact)"
    )
    catalogue_behind_interval_s: float = Field(
        default=1.0, gt=0, description="catalogue status interval while behind the station"
    )
    catalogue_ack_delay_s: float = Field(
        default=0.2, ge=0, description="status delay after a catalogue packet (lets a burst end)"
    )

    @classmethod
    def radio(cls, rate_bps: float = 57600.0, mtu_bytes: int = 255) -> SenderConfig:
        """Settings for a serial telemetry radio (8N1 framing: 10 bits on air per byte)."""
        # Few parts in hand and a quick reread: a new individual's first record waits behind little.
        return cls(
            mtu_bytes=mtu_bytes, rate_bps=rate_bps * 0.8, window_chunks=24, min_rto_s=0.5,
            lookahead_parts=8, refill_interval_s=0.1, fast_retransmit_after=3,
        )  # fmt: skip


@dataclass
class _Chunk:
    offset: int
    data: bytes
    sent_at: float | None = None
    retries: int = 0
    acked: bool = False
    sent_order: int = -1  # which send this was, counting every chunk sent


@dataclass
class _Part:
    total: int
    chunks: dict[int, _Chunk] = field(default_factory=dict)
    priority: tuple = ()


class DroneSender:
    """The sender state machine over one outbox.

    Args:
        outbox: the persistent queue.
        key: the fleet's link key.
        config: tuning.
        session: fixed session nonce (tests); random by default.
        catalogue: the onboard catalogue to keep in step with the station's (None: sightings only).
    """

    def __init__(
        self, outbox: Outbox, key: bytes, config: SenderConfig | None = None, session: bytes | None = None,
        catalogue: CatalogueSink | None = None,
    ) -> None:  # fmt: skip
        self.outbox = outbox
        self.config = config or SenderConfig()
        self.codec = pk.PacketCodec(key, session)
        self.stats: Counter[str] = Counter()
        self.catalogue: CatalogueClient | None = None
        if catalogue is not None:
            self.catalogue = CatalogueClient(
                catalogue, self.stats, self.config.catalogue_interval_s,
                self.config.catalogue_behind_interval_s, self.config.catalogue_ack_delay_s,
                self.config.mtu_bytes,
            )  # fmt: skip
        self.station_session: bytes | None = None
        self._replay = pk.ReplayWindow()
        self._parts: OrderedDict[tuple[str, int], _Part] = OrderedDict()
        self._chunk_size = pk.chunk_bytes(self.config.mtu_bytes)
        self._srtt: float | None = None
        self._rttvar = 0.0
        self._rto = self.config.initial_rto_s
        self._sends = 0  # chunks sent so far (their ``sent_order``)
        self._latest_acked_order = -1  # the latest-sent chunk the station has acknowledged
        self._next_send_s = 0.0
        self._next_hello_s = 0.0
        self._next_refill_s = 0.0
        self._last_heard_s: float | None = None
        self._next_probe_s = 0.0
        self._probe_backoff = 1.0

    # -- state ------------------------------------------------------------------------------------------
    @property
    def in_flight(self) -> int:
        return sum(
            1
            for p in self._parts.values()
            for c in p.chunks.values()
            if c.sent_at is not None and not c.acked
        )

    @property
    def catalogue_revision(self) -> int | None:
        """The catalogue revision applied (None without a catalogue)."""
        return None if self.catalogue is None else self.catalogue.revision

    def catalogue_in_step(self) -> bool:
        """The station said its catalogue revision and this drone has applied it (False without one)."""
        return self.catalogue is not None and self.catalogue.in_step

    def idle(self) -> bool:
        """Nothing in memory and nothing pending in the outbox."""
        return not self._parts and self.outbox.pending_count() == 0

    def _refill(self, now_s: float) -> None:
        if len(self._parts) >= self.config.lookahead_parts or now_s < self._next_refill_s:
            return
        refs = self.outbox.pending(self.config.lookahead_parts - len(self._parts), exclude=set(self._parts))
        for ref in refs:
            try:
                data = self.outbox.read_part(ref.sighting_id, ref.part_index)
            except KeyError:
                continue
            part = _Part(total=len(data), priority=ref.priority)
            for offset in range(0, len(data), self._chunk_size):
                part.chunks[offset] = _Chunk(offset, data[offset : offset + self._chunk_size])
            self._parts[(ref.sighting_id, ref.part_index)] = part
        if refs:
            # Parts go in priority order, not in the order they were read: a new individual's metadata
            # read after bursts already in hand goes before them.
            self._parts = OrderedDict(sorted(self._parts.items(), key=lambda item: item[1].priority))
        if len(self._parts) < self.config.lookahead_parts:
            self._next_refill_s = now_s + self.config.refill_interval_s

    def _overtaken(self, chunk: _Chunk) -> bool:
        """True when the station acknowledged a chunk sent ``fast_retransmit_after`` sends after this one:
        this one is lost (on a link that reorders less than that), resend it without waiting for its
        timeout (fast retransmit, as TCP's SACK-based recovery)."""
        after = self.config.fast_retransmit_after
        return after is not None and self._latest_acked_order >= chunk.sent_order + after

    def _rto_for(self, chunk: _Chunk) -> float:
        return min(self.config.max_rto_s, self._rto * (2**chunk.retries))

    def _outage(self, now_s: float) -> bool:
        if self._last_heard_s is None:
            return False
        return now_s - self._last_heard_s > max(self.config.outage_after_s, 2 * self._rto)

    # -- sending ----------------------------------------------------------------------------------------
    def poll(self, now_s: float) -> list[bytes]:
        """Packets to send now (HELLOs, retransmissions, new chunks), paced and windowed."""
        out: list[bytes] = []
        if self.station_session is None:
            if now_s >= self._next_hello_s:
                payload = b"" if self.catalogue is None else self.catalogue.status_payload()
                out.append(self.codec.encode(pk.HELLO, pk.NO_SESSION, payload))
                self._next_hello_s = now_s + self.config.hello_interval_s
                self.stats["hello_sent"] += 1
            return out
        if self.catalogue is not None and now_s >= self.catalogue.next_status_s():
            out.append(
                self.codec.encode(pk.CATALOGUE_STATUS, self.station_session, self.catalogue.status_payload())
            )
            self.catalogue.status_sent(now_s)
            self.stats["catalogue_status_sent"] += 1
            if self.config.rate_bps is not None:
                self._next_send_s = max(now_s, self._next_send_s) + len(out[-1]) * 8 / self.config.rate_bps
        self._refill(now_s)
        outage = self._outage(now_s)
        in_flight = self.in_flight
        for key, part in self._parts.items():
            for chunk in part.chunks.values():
                if chunk.acked:
                    continue
                if self.config.rate_bps is not None and now_s < self._next_send_s:
                    return out
                if chunk.sent_at is None:
                    # In an outage only one chunk is out at a time, as a probe; with nothing in flight (the
                    # silence was only an idle spell: nothing was sent to answer) a new chunk is that probe.
                    if in_flight >= self.config.window_chunks or (outage and in_flight):
                        continue
                    in_flight += 1
                elif now_s < chunk.sent_at + self._rto_for(chunk) and not self._overtaken(chunk):
                    continue
                else:
                    if outage:
                        if now_s < self._next_probe_s:
                            continue
                        self._probe_backoff = min(self._probe_backoff * 2, self.config.max_rto_s)
                        self._next_probe_s = now_s + self._probe_backoff
                    chunk.retries += 1
                    self.stats["retransmitted"] += 1
                out.append(self._encode_chunk(key, part, chunk))
                chunk.sent_at = now_s
                chunk.sent_order = self._sends
                self._sends += 1
                if self.config.rate_bps is not None:
                    start = max(now_s, self._next_send_s)
                    self._next_send_s = start + len(out[-1]) * 8 / self.config.rate_bps
        return out

    def _encode_chunk(self, key: tuple[str, int], part: _Part, chunk: _Chunk) -> bytes:
        self.stats["chunks_sent"] += 1
        payload = pk.encode_data(pk.DataChunk(key[0], key[1], part.total, chunk.offset, chunk.data))
        return self.codec.encode(pk.DATA, self.station_session or pk.NO_SESSION, payload)

    def next_wakeup_s(self, now_s: float) -> float:
        """When ``poll`` may next have something to send (a timer, pacing, HELLO, refill)."""
        if self.station_session is None:
            return self._next_hello_s
        wake = now_s + self.config.refill_interval_s
        if self.catalogue is not None:
            wake = min(wake, max(now_s, self.catalogue.next_status_s()))
        if len(self._parts) < self.config.lookahead_parts:
            wake = min(wake, max(now_s, self._next_refill_s))
        outage = self._outage(now_s)
        in_flight = self.in_flight
        for part in self._parts.values():
            for chunk in part.chunks.values():
                if chunk.acked:
                    continue
                if chunk.sent_at is None:
                    if in_flight < self.config.window_chunks and not (outage and in_flight):
                        wake = min(wake, max(now_s, self._next_send_s))
                else:
                    due = chunk.sent_at if self._overtaken(chunk) else chunk.sent_at + self._rto_for(chunk)
                    if outage:
                        due = max(due, self._next_probe_s)
                    wake = min(wake, max(due, self._next_send_s))
        return wake

    # -- receiving --------------------------------------------------------------------------------------
    def receive(self, data: bytes, now_s: float) -> None:
        """Handle one packet from the station: HELLO (session), ACK or CATALOGUE. Bad packets are counted and
        dropped."""
        try:
            packet = self.codec.decode(data)
        except pk.PacketError as error:
            self.stats[error.reason] += 1
            return
        if packet.peer_session != self.codec.session:
            self.stats["stale_session"] += 1
            return
        if packet.ptype == pk.HELLO:
            if packet.sender_session != self.station_session:
                log.info("station session %s", packet.sender_session.hex())
                self.station_session = packet.sender_session
                self._replay = pk.ReplayWindow()
                if self.catalogue is not None:
                    self.catalogue.new_station_session()
                for part in self._parts.values():
                    for chunk in part.chunks.values():
                        chunk.sent_at, chunk.retries = None, 0
            if not self._replay.accept(packet.seq):
                self.stats["replayed"] += 1
                return
            self._heard(now_s)
            return
        expected = (pk.ACK,) if self.catalogue is None else (pk.ACK, pk.CATALOGUE)
        if packet.sender_session != self.station_session or packet.ptype not in expected:
            self.stats["unexpected"] += 1
            return
        if not self._replay.accept(packet.seq):
            self.stats["replayed"] += 1
            return
        if packet.ptype == pk.CATALOGUE and self.catalogue is not None:
            try:
                taken = self.catalogue.receive(packet.payload, now_s)
            except pk.PacketError as error:
                self.stats[error.reason] += 1
                return
            if taken:
                self.stats["catalogue_received"] += 1
            self._heard(now_s)
            return
        try:
            entries = pk.decode_acks(packet.payload)
        except pk.PacketError as error:
            self.stats[error.reason] += 1
            return
        self._heard(now_s)
        delivered, rejected = [], []
        for entry in entries:
            key = (entry.sighting_id, entry.part_index)
            part = self._parts.get(key)
            if part is None:
                continue
            if entry.offset == pk.PART_DONE:
                del self._parts[key]
                (delivered if entry.status == pk.STATUS_OK else rejected).append(key)
                continue
            chunk = part.chunks.get(entry.offset)
            if chunk is None or chunk.acked:
                continue
            chunk.acked = True
            self._latest_acked_order = max(self._latest_acked_order, chunk.sent_order)
            if chunk.retries == 0 and chunk.sent_at is not None:
                self._rtt_sample(now_s - chunk.sent_at)
        try:
            self.outbox.mark_delivered(delivered)
            self.outbox.mark_delivered(rejected, state="rejected")
        except OutboxFullError as error:
            # The parts stay pending on disk: after a restart they are sent again and deduplicated.
            log.error("%s", error)
            self.stats["ack_not_recorded"] += len(delivered) + len(rejected)
        self.stats["parts_delivered"] += len(delivered)
        self.stats["parts_rejected"] += len(rejected)
        if rejected:
            log.error("station rejected parts %s", rejected)
        if delivered:
            self._next_refill_s = now_s

    def _heard(self, now_s: float) -> None:
        self._last_heard_s = now_s
        self._probe_backoff = 1.0
        self._next_probe_s = 0.0

    def _rtt_sample(self, rtt_s: float) -> None:
        if self._srtt is None:
            self._srtt, self._rttvar = rtt_s, rtt_s / 2
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(self._srtt - rtt_s)
            self._srtt = 0.875 * self._srtt + 0.125 * rtt_s
        self._rto = min(self.config.max_rto_s, max(self.config.min_rto_s, self._srtt + 4 * self._rttvar))

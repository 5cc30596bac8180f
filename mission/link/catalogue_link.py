"""The catalogue downlink's protocol: the station's :class:`CatalogueServer` and the drone's
:class:`CatalogueClient`, which the receiver and the sender drive (sans-IO, any clock).

The drone says its applied revision and detector (``CATALOGUE_STATUS``, and in its HELLO): ``ack_delay_s``
after the last catalogue packet of a burst (a message whole or still missing fragments), and otherwise every
``behind_interval_s`` while it is behind (or does not know the station's revision yet) and every
``interval_s`` once in step, which is also its contact when it has no sightings to send. The station answers
a status with the changes after that revision, at most ``burst_packets`` packets at a time, or with an empty
"in step" message; a drone in step gets a new change pushed at once. Nothing is acknowledged per packet: the
drone's revision is the acknowledgement. A message that arrives after a lost one is held by the drone and
named in its status, so the station sends only what is missing: at once when the status shows the drone saw
the burst's last message, else ``retry_s`` after the burst (unprompted, a few times after each status heard,
then at the drone's next contact). A lost packet only costs a resend, so the exchange converges over any
loss below one.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, OrderedDict
from dataclasses import dataclass

from mission.link import catalogue_sync as cs
from mission.link.packet import OVERHEAD_BYTES

log = logging.getLogger(__name__)

ANSWER_MIN_INTERVAL_S = 0.25
MAX_UNPROMPTED_RESENDS = 3  # per status heard: a drone gone out of range is not sent to for long
MAX_PARTIAL_MESSAGES = 4
MAX_HELD_MESSAGES = 64


@dataclass
class CataloguePeer:
    """What the station knows of one drone's catalogue (its latest status) and what it last sent it."""

    status: cs.CatalogueStatus
    answer: bool = True
    touched: bool = True
    sent_through: int = -1
    sent_s: float = -math.inf
    burst_last_id: int = -1
    answered_s: float = -math.inf
    unprompted: int = 0


class CatalogueServer:
    """The station's end: which changes each drone still needs, packed into CATALOGUE payloads.

    Args:
        source: the station's catalogue.
        mtu_bytes: the largest packet the carrier takes (payloads are packed to fit).
        stats: where counters go (the receiver's).
        retry_s: how long an unconfirmed burst is given before it is sent again.
        burst_packets: packets per burst (whole messages; at least one message).
        batch_limit: changes asked of the source at a time.
        head_cache_s: how long the source's revision is reused before it is asked again.
    """

    def __init__(
        self, source: cs.CatalogueSource, mtu_bytes: int, stats: Counter[str] | None = None,
        retry_s: float = 1.5, burst_packets: int = 16, batch_limit: int = 64, head_cache_s: float = 0.2,
    ) -> None:  # fmt: skip
        self.source = source
        self.payload_bytes = mtu_bytes - OVERHEAD_BYTES
        if self.payload_bytes <= cs.FRAGMENT_HEAD.size + cs.MESSAGE_HEAD.size:
            raise ValueError(f"MTU {mtu_bytes} is too small for catalogue packets")
        self.stats = stats if stats is not None else Counter()
        self.retry_s = retry_s
        self.burst_packets = burst_packets
        self.batch_limit = batch_limit
        self.head_cache_s = head_cache_s
        self._head: tuple[int, float] | None = None
        self._message_id = 0
        self._old_schema_warned: set[int] = set()

    def on_status(self, peer: CataloguePeer | None, status: cs.CatalogueStatus) -> CataloguePeer:
        """Record a drone's status; it is answered at the next :meth:`poll_peer`."""
        if status.schema < cs.CATALOGUE_SCHEMA_VERSION and status.schema not in self._old_schema_warned:
            self._old_schema_warned.add(status.schema)
            log.warning(
                "a drone reads catalogue schema %d, this station sends %d: it will refuse the updates",
                status.schema, cs.CATALOGUE_SCHEMA_VERSION,
            )  # fmt: skip
        if peer is None or peer.status.model_version != status.model_version:
            return CataloguePeer(status)
        if status.revision >= peer.status.revision:  # a reordered older status changes nothing
            peer.status = status
        peer.answer = peer.touched = True
        peer.unprompted = 0
        return peer

    def push_due(self, peer: CataloguePeer, now_s: float) -> bool:
        """True when the drone lacks changes and nothing went to it for ``retry_s``: a change is then pushed
        (and a lost burst resent) before the drone's next contact, at most ``MAX_UNPROMPTED_RESENDS`` times
        after each status heard, so a loss costs ``retry_s`` rather than the drone's status interval. Marks
        the peer to be polled."""
        if peer.unprompted >= MAX_UNPROMPTED_RESENDS or now_s - peer.sent_s < self.retry_s:
            return False
        try:
            behind = peer.status.revision < self._source_head(now_s, fresh=False)
        except Exception:  # noqa: BLE001 - the store's trouble must not stop the link thread
            return False
        if behind:
            peer.unprompted += 1
            peer.touched = True
        return behind

    def _source_head(self, now_s: float, fresh: bool) -> int:
        if fresh or self._head is None or now_s - self._head[1] > self.head_cache_s:
            self._head = (int(self.source.catalogue_revision()), now_s)
        return self._head[0]

    def poll_peer(self, peer: CataloguePeer, now_s: float) -> list[bytes]:
        """CATALOGUE payloads for a drone heard since the last poll (changes, a resend, or "in step")."""
        answer, peer.answer, peer.touched = peer.answer, False, False
        revision, model_version = peer.status.revision, peer.status.model_version
        try:
            head = self._source_head(now_s, fresh=answer)
            if revision >= head:
                if not answer or now_s - peer.answered_s < ANSWER_MIN_INTERVAL_S:
                    return []
                peer.answered_s = now_s
                return self._fragments(cs.encode_message(head, head, head, model_version, []))
            burst_seen = peer.status.last_message == peer.burst_last_id
            if revision < peer.sent_through and not burst_seen and now_s - peer.sent_s < self.retry_s:
                return []  # the last burst may still be arriving
            changes = self.source.catalogue_changes(revision, model_version, self.batch_limit)
        except Exception:  # noqa: BLE001 - the store's trouble must not stop the link thread; retried later
            log.exception("the catalogue source failed; the drones' updates wait")
            self.stats["catalogue_source_failed"] += 1
            return []
        complete = len(changes) < self.batch_limit
        out: list[bytes] = []
        held = set(peer.status.held)
        for base, through, message in self._messages(revision, head, model_version, changes, complete):
            peer.sent_through = through
            if base in held and base > revision:
                continue  # the drone has it, waiting for the one before
            out += self._fragments(message)
            peer.burst_last_id = self._message_id
            if len(out) >= self.burst_packets:
                break
        peer.sent_s = now_s
        self.stats["catalogue_packets_sent"] += len(out)
        return out

    def _fragments(self, message: bytes) -> list[bytes]:
        self._message_id = self._message_id % 0xFFFF + 1  # 1..65535: 0 is "none" in a status
        return cs.fragment_message(message, self._message_id, self.payload_bytes - cs.FRAGMENT_HEAD.size)

    def _messages(
        self, base: int, head: int, model_version: str, changes: list[cs.CatalogueChange], complete: bool
    ) -> list[tuple[int, int, bytes]]:
        """Messages ``(base, through, bytes)`` for ``changes`` after ``base``, a packet each if they fit."""
        room = self.payload_bytes - cs.message_overhead(model_version)
        out: list[tuple[int, int, bytes]] = []
        current: list[bytes] = []
        start = last = base
        for change in sorted(changes, key=lambda c: c.revision):
            if change.revision <= last:
                continue
            try:
                encoded = cs.encode_change(change, model_version)
                if len(encoded) > room:  # float16 halves the prototype (a 32-float one fits a radio packet)
                    encoded = cs.encode_change(change, model_version, float16=True)
            except cs.CatalogueSyncError as error:
                log.error("catalogue change %d not sent: %s", change.revision, error)
                self.stats["catalogue_unsendable"] += 1
                last = change.revision  # covered by the next message's range, so no drone waits for it
                continue
            if current and (sum(map(len, current)) + len(encoded) > room or len(current) == 255):
                out.append((start, last, cs.encode_message(start, last, head, model_version, current)))
                start, current = last, []
            current.append(encoded)
            last = change.revision
        through = max(head, last) if complete else last
        if current or through > start or not out:
            message = cs.encode_message(start, through, max(head, through), model_version, current)
            out.append((start, through, message))
        return out


class CatalogueClient:
    """The drone's end: applies the station's messages to a catalogue sink (the onboard catalogue).

    Messages that arrive after one that was lost are held (at most ``MAX_HELD_MESSAGES``) and applied once the
    gap is filled; the status names them so the station sends only what is missing.

    Args:
        sink: the onboard catalogue.
        stats: where counters go (the sender's).
        interval_s: status interval once in step (the drone's contact when it has nothing else to send).
        behind_interval_s: status interval while behind or not yet told the station's revision.
        ack_delay_s: a status this long after the last catalogue packet (a burst's end); no periodic status
            goes out while a burst arrives.
        mtu_bytes: the largest packet the carrier takes (the status is trimmed to fit).
    """

    def __init__(
        self, sink: cs.CatalogueSink, stats: Counter[str] | None = None, interval_s: float = 5.0,
        behind_interval_s: float = 1.0, ack_delay_s: float = 0.2, mtu_bytes: int = 1200,
    ) -> None:  # fmt: skip
        self.sink = sink
        self.stats = stats if stats is not None else Counter()
        self.interval_s, self.behind_interval_s, self.ack_delay_s = interval_s, behind_interval_s, ack_delay_s
        self.station_revision: int | None = None
        self.refused: str | None = None
        self._status_bytes = mtu_bytes - OVERHEAD_BYTES
        self._revision = int(sink.catalogue_revision)
        self._partial: OrderedDict[int, tuple[int, dict[int, bytes]]] = OrderedDict()
        self._held: dict[int, cs.CatalogueMessage] = {}
        self._last_message = 0
        self._next_status_s = 0.0
        self._ack_s = math.inf
        self._ahead_warned = False

    @property
    def revision(self) -> int:
        """The revision applied: the sink's, or further when the station said nothing lies in between."""
        self._revision = max(self._revision, int(self.sink.catalogue_revision))
        return self._revision

    @property
    def in_step(self) -> bool:
        """The station has said its revision and this drone has applied it."""
        return self.station_revision is not None and self.revision >= self.station_revision

    def status_payload(self) -> bytes:
        """This drone's CATALOGUE_STATUS (and HELLO) payload."""
        revision = self.revision
        held = tuple(sorted(b for b in self._held if b > revision))[: cs.MAX_HELD]
        while True:
            status = cs.CatalogueStatus(
                cs.CATALOGUE_SCHEMA_VERSION, revision, self.sink.model_version, self._last_message, held
            )
            payload = cs.encode_status(status)
            if len(payload) <= self._status_bytes or not held:
                return payload
            held = held[:-1]

    def next_status_s(self) -> float:
        """When the next status is due: after a burst, or at the periodic time when no burst is arriving."""
        return self._ack_s if self._ack_s < math.inf else self._next_status_s

    def status_sent(self, now_s: float) -> None:
        """A status left: schedule the next."""
        self._next_status_s = now_s + (self.interval_s if self.in_step else self.behind_interval_s)
        self._ack_s = math.inf

    def new_station_session(self) -> None:
        """The station restarted (or was first heard): its message ids start again; tell it our revision."""
        self._partial.clear()
        self._held.clear()
        self._last_message = 0
        self._next_status_s = 0.0

    def receive(self, payload: bytes, now_s: float) -> bool:
        """One authenticated CATALOGUE payload.

        Returns:
            False when it is refused (from a newer schema: counted ``catalogue_refused``, the reason logged
            once and kept in :attr:`refused`), True when taken (applied, held, or a duplicate).

        Raises:
            PacketError: ('malformed') it does not parse.
        """
        try:
            fragment = cs.decode_fragment(payload)
        except cs.CatalogueSyncError as error:
            self.stats["catalogue_refused"] += 1
            if str(error) != self.refused:
                log.warning("%s", error)
                self.refused = str(error)
            return False
        data = self._join(fragment)
        if data is not None:
            self._receive_message(cs.decode_message(data), now_s)
        else:
            # A message with fragments still missing: say so after the burst (the station resends what the
            # status shows lost) rather than at the next routine contact.
            self._ack_s = now_s + self.ack_delay_s
        self._last_message = fragment.message_id
        return True

    def _join(self, fragment: cs.CatalogueFragment) -> bytes | None:
        if fragment.count == 1:
            return fragment.data
        count, pieces = self._partial.get(fragment.message_id, (fragment.count, {}))
        if count != fragment.count:
            count, pieces = fragment.count, {}
        pieces[fragment.index] = fragment.data
        self._partial[fragment.message_id] = (count, pieces)
        self._partial.move_to_end(fragment.message_id)
        while len(self._partial) > MAX_PARTIAL_MESSAGES:
            self._partial.popitem(last=False)
        if len(pieces) < count:
            return None
        del self._partial[fragment.message_id]
        return b"".join(pieces[i] for i in range(count))

    def _receive_message(self, message: cs.CatalogueMessage, now_s: float) -> None:
        revision = self.revision
        self.station_revision = max(self.station_revision or 0, message.head)
        if message.base == message.through:  # "in step at base": nothing to apply
            if revision > message.head and not self._ahead_warned:
                self._ahead_warned = True
                log.warning(
                    "the station's catalogue is at revision %d, behind this drone's %d: "
                    "a different or restored station store?", message.head, revision,
                )  # fmt: skip
            return
        self._ack_s = now_s + self.ack_delay_s  # debounced: the status follows the burst's last packet
        if message.model_version != self.sink.model_version:
            self.stats["catalogue_other_model"] += 1
            log.warning(
                "catalogue update for detector %s, this drone runs %s: not applied",
                message.model_version, self.sink.model_version,
            )  # fmt: skip
            return
        if revision >= message.through:
            self.stats["catalogue_duplicate"] += 1
            return
        if revision < message.base:
            self.stats["catalogue_gap"] += 1  # one before it was lost: it comes again
            held = self._held.get(message.base)
            if (held is None or held.through < message.through) and len(self._held) < MAX_HELD_MESSAGES:
                self._held[message.base] = message
            return
        while self._apply(message):
            revision = self.revision
            for base in [b for b, m in self._held.items() if m.through <= revision]:
                del self._held[base]
            ready = [m for m in self._held.values() if m.base <= revision < m.through]
            if not ready:
                break
            message = max(ready, key=lambda m: m.through)
            del self._held[message.base]
        if self.in_step:
            log.info("catalogue in step with the station at revision %d", self.revision)

    def _apply(self, message: cs.CatalogueMessage) -> bool:
        revision = self.revision
        changes = [c for c in message.changes if c.revision > revision]
        try:
            self.sink.apply_catalogue_changes(changes)
        except Exception:  # noqa: BLE001 - a sink's bug must not stop the link; the update comes again
            log.exception("the onboard catalogue failed to apply revisions %d..%d", revision, message.through)
            self.stats["catalogue_apply_failed"] += 1
            return False
        self._revision = max(self._revision, message.through)
        self.stats["catalogue_changes_applied"] += len(changes)
        return True

"""Station side of the link: authenticates packets, stores chunks, acknowledges after commit.

Sans-IO like the sender: ``receive(packet, addr, now_s)`` for each datagram and ``poll(now_s)`` to commit the
staged chunks (one transaction per poll: group commit) and get the ACK packets to send, as
``(bytes, addr)`` pairs. Dropped packets are counted in ``stats`` by reason: ``malformed``, ``bad_auth``,
``replayed``, ``stale_session`` (names an old station session: sent before a restart, or replayed),
``unexpected``, ``store_full``.

Given a catalogue source (the station's catalogue), the receiver also answers each drone's catalogue status
(in its HELLO, or a CATALOGUE_STATUS packet) with the changes it lacks, in CATALOGUE packets packed to the MTU
(:mod:`mission.link.catalogue_link`); new changes reach a drone that is in step at its next contact.
"""

from __future__ import annotations

import logging
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any

from mission.link import catalogue_sync as cs
from mission.link import packet as pk
from mission.link.catalogue_link import CataloguePeer, CatalogueServer
from mission.link.inbox import Inbox
from mission.link.schema import LinkStoreFullError

log = logging.getLogger(__name__)

MAX_PEERS = 1024
HELLO_MIN_INTERVAL_S = 0.25


@dataclass
class _Peer:
    addr: Any
    replay: pk.ReplayWindow = field(default_factory=pk.ReplayWindow)
    acks: list[pk.AckEntry] = field(default_factory=list)
    last_hello_s: float = -1e9
    catalogue: CataloguePeer | None = None


class StationReceiver:
    """Receives sightings from any number of drones (each known by its session) into an inbox.

    Args:
        store: where the parts go (the station's store).
        key: the fleet's link key.
        mtu_bytes: largest packet this carrier takes (ACKs are packed to fit).
        session: fixed session nonce (tests); random by default (new at every start).
        catalogue: the station's catalogue to keep the drones in step with (None: sightings only); its
            tuning is on :attr:`catalogue` (a :class:`~mission.link.catalogue_link.CatalogueServer`).
    """

    def __init__(
        self, store: Inbox, key: bytes, mtu_bytes: int = 1200, session: bytes | None = None,
        catalogue: cs.CatalogueSource | None = None,
    ) -> None:  # fmt: skip
        self.store = store
        self.codec = pk.PacketCodec(key, session)
        self.mtu_bytes = mtu_bytes
        self.stats: Counter[str] = Counter()
        self.catalogue = None if catalogue is None else CatalogueServer(catalogue, mtu_bytes, self.stats)
        self._peers: OrderedDict[bytes, _Peer] = OrderedDict()
        self._staged: list[tuple[bytes, pk.DataChunk]] = []
        self._hellos: list[tuple[bytes, Any]] = []

    def _peer(self, session: bytes, addr: Any) -> _Peer:
        peer = self._peers.get(session)
        if peer is None:
            peer = self._peers[session] = _Peer(addr)
            if len(self._peers) > MAX_PEERS:
                self._peers.popitem(last=False)
        else:
            self._peers.move_to_end(session)
            peer.addr = addr
        return peer

    def receive(self, data: bytes, addr: Any, now_s: float) -> None:
        """Handle one datagram. Never raises for bad input: drops and counts it."""
        try:
            packet = self.codec.decode(data)
        except pk.PacketError as error:
            self.stats[error.reason] += 1
            return
        if packet.ptype == pk.HELLO:
            peer = self._peer(packet.sender_session, addr)
            if not peer.replay.accept(packet.seq):
                self.stats["replayed"] += 1
                return
            self._send_hello(packet.sender_session, peer, now_s, force=True)
            if packet.payload:
                self._catalogue_status(peer, packet.payload)
            return
        if packet.ptype not in (pk.DATA, pk.CATALOGUE_STATUS):
            self.stats["unexpected"] += 1
            return
        if packet.peer_session != self.codec.session:
            self.stats["stale_session"] += 1
            # Typically the station restarted: tell the drone the new session (rate-limited per session;
            # the packet was authenticated, so only key holders get an answer).
            self._send_hello(packet.sender_session, self._peer(packet.sender_session, addr), now_s)
            return
        peer = self._peer(packet.sender_session, addr)
        if not peer.replay.accept(packet.seq):
            self.stats["replayed"] += 1
            return
        if packet.ptype == pk.CATALOGUE_STATUS:
            self._catalogue_status(peer, packet.payload)
            return
        if peer.catalogue is not None:
            peer.catalogue.touched = True  # a contact: new changes go out with the answer to it
        try:
            chunk = pk.decode_data(packet.payload, self.store.max_part_bytes)
        except pk.PacketError as error:
            self.stats[error.reason] += 1
            return
        self.stats["chunks_received"] += 1
        status = self.store.part_status(chunk.sighting_id, chunk.part_index)
        if status is not None:
            self.stats["duplicate_parts"] += 1
            peer.acks.append(pk.AckEntry(chunk.sighting_id, chunk.part_index, pk.PART_DONE, status))
            return
        self._staged.append((packet.sender_session, chunk))

    def _catalogue_status(self, peer: _Peer, payload: bytes) -> None:
        try:
            status = cs.decode_status(payload)
        except pk.PacketError as error:
            self.stats[error.reason] += 1
            return
        self.stats["catalogue_status"] += 1
        if self.catalogue is not None:
            peer.catalogue = self.catalogue.on_status(peer.catalogue, status)

    def _send_hello(self, session: bytes, peer: _Peer, now_s: float, force: bool = False) -> None:
        if not force and now_s - peer.last_hello_s < HELLO_MIN_INTERVAL_S:
            return
        peer.last_hello_s = now_s
        self._hellos.append((self.codec.encode(pk.HELLO, session, b""), peer.addr))

    def poll(self, now_s: float) -> list[tuple[bytes, Any]]:
        """Commit staged chunks (one transaction) and return the packets to send."""
        out, self._hellos = self._hellos, []
        if self._staged:
            staged, self._staged = self._staged, []
            try:
                results = self.store.add_chunks([chunk for _, chunk in staged])
            except LinkStoreFullError as error:
                # Not acknowledged: the drones keep the data and send it again later.
                self.stats["store_full"] += len(staged)
                log.error("%s; %d chunks not acknowledged", error, len(staged))
                results = []
            for (session, _), result in zip(staged, results, strict=False):
                peer = self._peers.get(session)
                if peer is None:
                    continue
                chunk = result.chunk
                if result.done:
                    peer.acks.append(
                        pk.AckEntry(chunk.sighting_id, chunk.part_index, pk.PART_DONE, result.status)
                    )
                    self.stats["parts_done"] += 1
                else:
                    peer.acks.append(pk.AckEntry(chunk.sighting_id, chunk.part_index, chunk.offset))
        per_packet = pk.acks_per_packet(self.mtu_bytes)
        for session, peer in self._peers.items():
            if (
                self.catalogue is not None
                and peer.catalogue is not None
                and (peer.catalogue.touched or self.catalogue.push_due(peer.catalogue, now_s))
            ):
                for payload in self.catalogue.poll_peer(peer.catalogue, now_s):
                    out.append((self.codec.encode(pk.CATALOGUE, session, payload), peer.addr))
            if not peer.acks:
                continue
            # One DONE per part is enough even if several of its chunks came in this batch.
            entries = list(dict.fromkeys(peer.acks))
            peer.acks = []
            for start in range(0, len(entries), per_packet):
                payload = pk.encode_acks(entries[start : start + per_packet])
                out.append((self.codec.encode(pk.ACK, session, payload), peer.addr))
        return out

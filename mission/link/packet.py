"""Wire format of the sightings link.

Every packet::

    byte 0      version (high nibble) | type (low nibble)
    bytes 1-8   sender session nonce (random per process start)
    bytes 9-16  peer session nonce (the receiver's session as last heard; zeros if unknown)
    bytes 17-20 sequence number (big endian, per sender session, never reused)
    ...         payload, encrypted
    last 16     Poly1305 tag over header + payload

The payload is encrypted and the whole packet authenticated with ChaCha20-Poly1305 under a key derived
(HMAC-SHA256) from the fleet's shared key and the sender session, so no one without the key may inject or
read sightings: the AEAD tag plays the role of the per-packet HMAC and also hides the
contents. Replay protection needs no clock and no persistent state: a receiver accepts data only when the
packet names the receiver's *current* session (so packets captured before either side restarted are
stale), and within a session a sliding window rejects repeated sequence numbers.

Overhead: 37 bytes per packet (21 header + 16 tag).

Types: HELLO (the handshake, both ways; a drone's HELLO may carry its catalogue status), DATA (a chunk of an
outbox part, drone to station), ACK (station to drone), CATALOGUE (catalogue changes, station to drone) and
CATALOGUE_STATUS (the drone's applied catalogue revision and detector, drone to station); the catalogue
payloads are laid out in :mod:`mission.link.catalogue_sync`. CATALOGUE and CATALOGUE_STATUS go through the
same session checks and replay windows as DATA and ACK.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import uuid
from collections import OrderedDict
from dataclasses import dataclass

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from mapping.errors import LinkError

VERSION = 1
HELLO, DATA, ACK, CATALOGUE, CATALOGUE_STATUS = 1, 2, 3, 4, 5
PACKET_TYPES = (HELLO, DATA, ACK, CATALOGUE, CATALOGUE_STATUS)
HEADER = struct.Struct("!B8s8sI")
TAG_BYTES = 16
OVERHEAD_BYTES = HEADER.size + TAG_BYTES
NO_SESSION = bytes(8)
MIN_KEY_BYTES = 16

DATA_HEADER = struct.Struct("!16sBII")  # sighting uuid, part index, part total bytes, chunk offset
ACK_ENTRY = struct.Struct("!16sBIB")  # sighting uuid, part index, chunk offset or PART_DONE, status
PART_DONE = 0xFFFFFFFF
STATUS_OK, STATUS_REJECTED = 0, 1
MAX_PART_INDEX = 31


class PacketError(LinkError, ValueError):
    """A packet was dropped. ``reason`` is the counter it goes to: 'malformed' or 'bad_auth'."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Packet:
    """A decoded, authenticated packet."""

    ptype: int
    sender_session: bytes
    peer_session: bytes
    seq: int
    payload: bytes


@dataclass(frozen=True)
class DataChunk:
    """A piece of a part: ``data`` goes at byte ``offset`` of the part of ``total`` bytes."""

    sighting_id: str
    part_index: int
    total: int
    offset: int
    data: bytes


@dataclass(frozen=True)
class AckEntry:
    """Acknowledges one chunk (``offset``) or a whole part (``offset == PART_DONE``) with a status."""

    sighting_id: str
    part_index: int
    offset: int
    status: int = STATUS_OK


def load_key(value: str | bytes) -> bytes:
    """A link key from hex text (what key files hold) or raw bytes; at least 16 bytes."""
    if isinstance(value, str):
        try:
            key = bytes.fromhex(value.strip())
        except ValueError as error:
            raise ValueError("link key must be hex text") from error
    else:
        key = bytes(value)
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"link key has {len(key)} bytes, at least {MIN_KEY_BYTES} are required")
    return key


def new_key() -> bytes:
    """A fresh random 32-byte link key."""
    return os.urandom(32)


class PacketCodec:
    """Encrypts/decrypts packets for one endpoint (one session).

    Args:
        key: the fleet's shared secret (>= 16 bytes).
        session: this endpoint's session nonce (8 bytes); random if omitted.
    """

    def __init__(self, key: bytes, session: bytes | None = None) -> None:
        self._key = load_key(key)
        self.session = session if session is not None else os.urandom(8)
        if len(self.session) != 8 or self.session == NO_SESSION:
            raise ValueError("session must be 8 non-zero bytes")
        self._seq = 0
        self._aeads: OrderedDict[bytes, ChaCha20Poly1305] = OrderedDict()

    def _aead(self, session: bytes) -> ChaCha20Poly1305:
        aead = self._aeads.get(session)
        if aead is None:
            derived = hmac.new(self._key, b"sylvan-link-v1" + session, hashlib.sha256).digest()
            aead = ChaCha20Poly1305(derived)
            self._aeads[session] = aead
            if len(self._aeads) > 256:
                self._aeads.popitem(last=False)
        return aead

    def encode(self, ptype: int, peer_session: bytes, payload: bytes) -> bytes:
        """One packet from this endpoint. Raises OverflowError after 2^32 packets (start a new session)."""
        if self._seq >= 0xFFFFFFFF:
            raise OverflowError("sequence numbers exhausted: restart the link with a new session")
        self._seq += 1
        header = HEADER.pack((VERSION << 4) | ptype, self.session, peer_session, self._seq)
        nonce = bytes(8) + header[17:21]
        return header + self._aead(self.session).encrypt(nonce, payload, header)

    def decode(self, data: bytes) -> Packet:
        """Verify and decrypt. Raises PacketError('malformed' | 'bad_auth')."""
        if not isinstance(data, bytes | bytearray | memoryview) or len(data) < OVERHEAD_BYTES:
            raise PacketError("malformed", "packet shorter than header + tag")
        data = bytes(data)
        header = data[: HEADER.size]
        first, sender, peer, seq = HEADER.unpack(header)
        if first >> 4 != VERSION or (first & 0x0F) not in PACKET_TYPES:
            raise PacketError("malformed", f"unknown version/type byte {first:#04x}")
        if sender == NO_SESSION or seq == 0:
            raise PacketError("malformed", "zero session or sequence number")
        try:
            payload = self._aead(sender).decrypt(bytes(8) + header[17:21], data[HEADER.size :], header)
        except InvalidTag as error:
            raise PacketError("bad_auth", "authentication tag mismatch (wrong key or tampered)") from error
        return Packet(first & 0x0F, sender, peer, seq, payload)


class ReplayWindow:
    """Sliding window over sequence numbers of one sender session (as in IPsec, RFC 4303)."""

    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self.highest = 0
        self._bits = 0

    def accept(self, seq: int) -> bool:
        """True the first time ``seq`` is seen (and it is not too old); records it."""
        if seq > self.highest:
            shift = seq - self.highest
            self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self.highest = seq
            return True
        offset = self.highest - seq
        if offset >= self.size or (self._bits >> offset) & 1:
            return False
        self._bits |= 1 << offset
        return True


def encode_data(chunk: DataChunk) -> bytes:
    return (
        DATA_HEADER.pack(uuid.UUID(chunk.sighting_id).bytes, chunk.part_index, chunk.total, chunk.offset)
        + chunk.data
    )


def decode_data(payload: bytes, max_part_bytes: int) -> DataChunk:
    """Parse and bound-check a DATA payload. Raises PacketError('malformed')."""
    if len(payload) <= DATA_HEADER.size:
        raise PacketError("malformed", "DATA payload too short")
    sid, part, total, offset = DATA_HEADER.unpack_from(payload)
    data = payload[DATA_HEADER.size :]
    if part > MAX_PART_INDEX:
        raise PacketError("malformed", f"part index {part} out of range")
    if total == 0 or total > max_part_bytes:
        raise PacketError("malformed", f"part size {total} out of range (max {max_part_bytes})")
    if offset + len(data) > total:
        raise PacketError("malformed", "chunk extends past the end of its part")
    return DataChunk(str(uuid.UUID(bytes=sid)), part, total, offset, data)


def encode_acks(entries: list[AckEntry]) -> bytes:
    return b"".join(
        ACK_ENTRY.pack(uuid.UUID(e.sighting_id).bytes, e.part_index, e.offset, e.status) for e in entries
    )


def decode_acks(payload: bytes) -> list[AckEntry]:
    """Parse an ACK payload. Raises PacketError('malformed')."""
    if not payload or len(payload) % ACK_ENTRY.size:
        raise PacketError("malformed", "ACK payload length is not a whole number of entries")
    entries = []
    for start in range(0, len(payload), ACK_ENTRY.size):
        sid, part, offset, status = ACK_ENTRY.unpack_from(payload, start)
        if part > MAX_PART_INDEX or status not in (STATUS_OK, STATUS_REJECTED):
            raise PacketError("malformed", "ACK entry out of range")
        entries.append(AckEntry(str(uuid.UUID(bytes=sid)), part, offset, status))
    return entries


def acks_per_packet(mtu_bytes: int) -> int:
    """How many ACK entries fit in a packet of ``mtu_bytes``."""
    return max(1, (mtu_bytes - OVERHEAD_BYTES) // ACK_ENTRY.size)


def chunk_bytes(mtu_bytes: int) -> int:
    """Part bytes carried by one DATA packet of ``mtu_bytes``."""
    size = mtu_bytes - OVERHEAD_BYTES - DATA_HEADER.size
    if size < 8:
        raise ValueError(f"MTU {mtu_bytes} is too small for the link protocol")
    return size

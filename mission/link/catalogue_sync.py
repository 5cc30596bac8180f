"""What both ends share to keep the fleet's species catalogue in step: the station's catalogue is the truth.

The station numbers every change of its catalogue (a species added, renamed, given a reference embedding,
removed) with a catalogue *revision*, 1, 2, ... A drone holds the revision it has applied. At every contact
the drone says which revision it has and the station sends the changes after it, for the drone's detector
``model_version``; the drone applies them in revision order, so no drone flags a species the station knows
as novel again.

:class:`CatalogueSource` is what the station offers (its store implements it), :class:`CatalogueSink`
what the drone applies the changes to (the onboard novelty check). Both are protocols, so each end is tested
against the other's real implementation or a small one of a test's own.

The rest of the module is the wire format of the two catalogue packet types (the protocol that drives them
is :mod:`mission.link.catalogue_link`):

- ``CATALOGUE_STATUS`` (drone to station; also the drone's HELLO payload)::

      u8 schema the drone reads | u32 applied revision | u16 last message id received
      | u8 n | n bytes model_version (UTF-8) | u8 k | k u32: bases of messages it holds beyond a gap

- ``CATALOGUE`` (station to drone): one fragment of a *message*::

      u8 schema | u16 message id | u8 fragment index | u8 fragment count | fragment bytes

  A message, once its fragments are joined (most fit one packet: a change with a 32-float prototype and
  names of a few dozen bytes fits a 255-byte radio packet)::

      u32 base | u32 through | u32 head | u8 changes | u8 n | n bytes model_version | changes...
      change: u32 revision | u8 flags | u8 dims | u8 len + species_id | u8 len + scientific name
              | u8 len + vernacular name | [u8 len + model_version if FLAG_OTHER_MODEL]
              | dims float32 or float16 (FLAG_FLOAT16) big-endian prototype values if FLAG_PROTOTYPE

  ``base``/``through`` say that the station's change list (the latest change of each species, in revision
  order) holds nothing in ``(base, through]`` but these changes, so a drone at revision ``d`` with
  ``base <= d < through`` applies those after ``d`` and is then at ``through``; ``head`` is the station's
  revision when it sent. A message from a newer schema is refused (:class:`CatalogueSyncError`), never
  guessed at.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mapping.errors import LinkError
from mission.link.packet import PacketError

CATALOGUE_SCHEMA_VERSION = 1


class CatalogueSyncError(LinkError):
    """A catalogue change is malformed or from a newer schema; the message says which and why."""


@dataclass(frozen=True)
class CatalogueChange:
    """One change of the station's catalogue.

    Attributes:
        revision: the station catalogue revision this change made (>= 1).
        species_id: the species it is about.
        scientific_name, vernacular_name: its names (vernacular may be empty).
        model_version: the detector the prototype belongs to.
        prototype: the species' reference embedding under ``model_version``, a unit float32 vector, or None
            when the station has no embedding of it for that detector (names only).
        removed: the species left the catalogue.
    """

    revision: int
    species_id: str
    scientific_name: str
    vernacular_name: str
    model_version: str
    prototype: np.ndarray | None = None
    removed: bool = False


class CatalogueSource(Protocol):
    """The station's catalogue as the link serves it."""

    def catalogue_revision(self) -> int:
        """The latest revision (0 for an empty catalogue)."""
        ...

    def catalogue_changes(
        self, since_revision: int, model_version: str, limit: int = 64
    ) -> list[CatalogueChange]:
        """Changes with ``revision > since_revision``, oldest first, at most ``limit``; the latest change of
        each species only, with its prototype for ``model_version``."""
        ...


class CatalogueSink(Protocol):
    """The drone's end: what the changes are applied to."""

    @property
    def catalogue_revision(self) -> int:
        """The revision applied so far (0: none)."""
        ...

    @property
    def model_version(self) -> str:
        """The detector whose prototypes this drone needs."""
        ...

    def apply_catalogue_changes(self, changes: list[CatalogueChange]) -> None:
        """Apply changes (revision order); a change at or below the applied revision is ignored."""
        ...


# -- wire format --------------------------------------------------------------------------------------------
STATUS_HEAD = struct.Struct("!BIHB")  # schema, applied revision, last message id, model_version length
HELD = struct.Struct("!I")
MAX_HELD = 16
FRAGMENT_HEAD = struct.Struct("!BHBB")  # schema, message id, fragment index, fragment count
MESSAGE_HEAD = struct.Struct("!IIIBB")  # base, through, head, number of changes, model_version length
CHANGE_HEAD = struct.Struct("!IBB")  # revision, flags, prototype dims
FLAG_REMOVED, FLAG_PROTOTYPE, FLAG_FLOAT16, FLAG_OTHER_MODEL = 1, 2, 4, 8
KNOWN_FLAGS = FLAG_REMOVED | FLAG_PROTOTYPE | FLAG_FLOAT16 | FLAG_OTHER_MODEL
MAX_FRAGMENTS = 255
MAX_TEXT_BYTES = 255


class CatalogueWireError(PacketError):
    """A catalogue payload does not parse (after authentication: a bug of the sender); counted 'malformed'."""

    def __init__(self, message: str) -> None:
        super().__init__("malformed", message)


@dataclass(frozen=True)
class CatalogueStatus:
    """What a drone says of its catalogue.

    Attributes:
        schema: the catalogue schema it reads.
        revision: the revision it applied.
        model_version: its detector.
        last_message: the id of the last CATALOGUE message it received (0: none), so the station knows
            whether the status answers its latest burst.
        held: the ``base`` of each message it holds, received after one that was lost (the station need not
            send them again).
    """

    schema: int
    revision: int
    model_version: str
    last_message: int = 0
    held: tuple[int, ...] = ()


@dataclass(frozen=True)
class CatalogueMessage:
    """A batch of changes: nothing in the station's list between ``base`` and ``through`` but ``changes``."""

    base: int
    through: int
    head: int
    model_version: str
    changes: tuple[CatalogueChange, ...]


@dataclass(frozen=True)
class CatalogueFragment:
    """One CATALOGUE packet's payload: fragment ``index`` of ``count`` of message ``message_id``."""

    message_id: int
    index: int
    count: int
    data: bytes


def _text(value: str, what: str, truncate: bool = False) -> bytes:
    raw = value.encode()
    if len(raw) > MAX_TEXT_BYTES:
        if not truncate:
            raise CatalogueSyncError(f"{what} {value[:40]!r}... is over {MAX_TEXT_BYTES} bytes")
        raw = raw[:MAX_TEXT_BYTES].decode(errors="ignore").encode()  # cut at a character boundary
    return bytes([len(raw)]) + raw


class _Reader:
    """Reads a payload front to back; any shortfall or bad text is a CatalogueWireError."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise CatalogueWireError("catalogue payload ends early")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: struct.Struct) -> tuple:
        return fmt.unpack(self.take(fmt.size))

    def text(self) -> str:
        try:
            return self.take(self.take(1)[0]).decode()
        except UnicodeDecodeError as error:
            raise CatalogueWireError("catalogue text is not UTF-8") from error

    def done(self) -> bool:
        return self.pos >= len(self.data)


def encode_status(status: CatalogueStatus) -> bytes:
    """The CATALOGUE_STATUS payload (and the drone's HELLO payload)."""
    mv = status.model_version.encode()[:MAX_TEXT_BYTES]
    held = status.held[:MAX_HELD]
    return (
        STATUS_HEAD.pack(status.schema, status.revision, status.last_message & 0xFFFF, len(mv))
        + mv
        + bytes([len(held)])
        + b"".join(HELD.pack(base) for base in held)
    )


def decode_status(payload: bytes) -> CatalogueStatus:
    """Parse a CATALOGUE_STATUS payload. Raises CatalogueWireError."""
    reader = _Reader(payload)
    schema, revision, last_message, _ = reader.unpack(STATUS_HEAD)
    reader.pos -= 1  # the length byte starts the text
    model_version = reader.text()
    count = reader.take(1)[0]
    held = tuple(reader.unpack(HELD)[0] for _ in range(min(count, MAX_HELD)))
    if not reader.done() or schema == 0 or count > MAX_HELD:
        raise CatalogueWireError("catalogue status has trailing bytes, schema 0 or too many held messages")
    return CatalogueStatus(schema, revision, model_version, last_message, held)


def encode_change(change: CatalogueChange, model_version: str, float16: bool = False) -> bytes:
    """One change of a message for ``model_version``. Raises CatalogueSyncError (id too long, bad vector)."""
    flags = FLAG_REMOVED if change.removed else 0
    tail = b""
    if change.model_version != model_version:
        flags |= FLAG_OTHER_MODEL
        tail = _text(change.model_version, "model version")
    dims, vector = 0, b""
    if change.prototype is not None and not change.removed:
        proto = np.asarray(change.prototype, np.float32).ravel()
        if not 0 < proto.size <= 255 or not np.all(np.isfinite(proto)):
            raise CatalogueSyncError(f"species {change.species_id}: prototype of {proto.size} values")
        flags |= FLAG_PROTOTYPE | (FLAG_FLOAT16 if float16 else 0)
        dims, vector = proto.size, proto.astype(">f2" if float16 else ">f4").tobytes()
    return (
        CHANGE_HEAD.pack(change.revision, flags, dims)
        + _text(change.species_id, "species id")
        + _text(change.scientific_name, "scientific name", truncate=True)
        + _text(change.vernacular_name, "vernacular name", truncate=True)
        + tail
        + vector
    )


def encode_message(base: int, through: int, head: int, model_version: str, changes: list[bytes]) -> bytes:
    """A message from already encoded changes (:func:`encode_change`)."""
    if len(changes) > 255:
        raise CatalogueSyncError(f"{len(changes)} changes in one catalogue message (at most 255)")
    mv = model_version.encode()[:MAX_TEXT_BYTES]
    return MESSAGE_HEAD.pack(base, through, head, len(changes), len(mv)) + mv + b"".join(changes)


def message_overhead(model_version: str) -> int:
    """Bytes of a CATALOGUE payload before its first change (fragment and message heads)."""
    return FRAGMENT_HEAD.size + MESSAGE_HEAD.size + len(model_version.encode()[:MAX_TEXT_BYTES])


def decode_message(data: bytes) -> CatalogueMessage:
    """Parse a joined message and check its revisions. Raises CatalogueWireError."""
    reader = _Reader(data)
    base, through, head, count, _ = reader.unpack(MESSAGE_HEAD)
    reader.pos -= 1
    model_version = reader.text()
    changes, last = [], base
    for _ in range(count):
        revision, flags, dims = reader.unpack(CHANGE_HEAD)
        if flags & ~KNOWN_FLAGS or revision <= last:
            raise CatalogueWireError(
                f"catalogue change with flags {flags:#x}, revision {revision} after {last}"
            )
        species_id, scientific, vernacular = reader.text(), reader.text(), reader.text()
        change_model = reader.text() if flags & FLAG_OTHER_MODEL else model_version
        prototype = None
        if flags & FLAG_PROTOTYPE:
            dtype = np.dtype(">f2" if flags & FLAG_FLOAT16 else ">f4")
            prototype = np.frombuffer(reader.take(dims * dtype.itemsize), dtype).astype(np.float32)
            if dims == 0 or not np.all(np.isfinite(prototype)):
                raise CatalogueWireError(f"species {species_id}: empty or non-finite prototype")
        removed = bool(flags & FLAG_REMOVED)
        changes.append(
            CatalogueChange(revision, species_id, scientific, vernacular, change_model, prototype, removed)
        )
        last = revision
    if not reader.done() or not base <= through <= head or last > through:
        raise CatalogueWireError(f"catalogue message revisions out of order: {base}, {through}, {head}")
    return CatalogueMessage(base, through, head, model_version, tuple(changes))


def fragment_message(message: bytes, message_id: int, fragment_bytes: int) -> list[bytes]:
    """CATALOGUE payloads carrying ``message``, each with at most ``fragment_bytes`` of it."""
    pieces = [message[i : i + fragment_bytes] for i in range(0, len(message), fragment_bytes)]
    if len(pieces) > MAX_FRAGMENTS:
        raise CatalogueSyncError(
            f"catalogue message of {len(message)} bytes needs over {MAX_FRAGMENTS} packets"
        )
    return [
        FRAGMENT_HEAD.pack(CATALOGUE_SCHEMA_VERSION, message_id & 0xFFFF, i, len(pieces)) + piece
        for i, piece in enumerate(pieces)
    ]


def decode_fragment(payload: bytes) -> CatalogueFragment:
    """Parse a CATALOGUE payload's fragment head.

    Raises:
        CatalogueSyncError: the payload is from a newer schema (the reason says which); nothing of it is read.
        CatalogueWireError: it does not parse.
    """
    if not payload:
        raise CatalogueWireError("empty catalogue payload")
    if payload[0] == 0:
        raise CatalogueWireError("catalogue payload of schema 0")
    if payload[0] > CATALOGUE_SCHEMA_VERSION:
        raise CatalogueSyncError(
            f"catalogue update of schema {payload[0]}, this drone reads schema {CATALOGUE_SCHEMA_VERSION}: "
            "not applied (update the drone's Sylvan to take it)"
        )
    if len(payload) <= FRAGMENT_HEAD.size:
        raise CatalogueWireError("catalogue payload too short")
    _, message_id, index, count = FRAGMENT_HEAD.unpack_from(payload)
    if count == 0 or index >= count:
        raise CatalogueWireError(f"catalogue fragment {index} of {count}")
    return CatalogueFragment(message_id, index, count, payload[FRAGMENT_HEAD.size :])

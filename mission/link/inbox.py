"""The contract between the link's receiver and the station's store: what the receiver calls on an inbox.

The station's store implements :class:`Inbox`; the receiver (:mod:`mission.link.receiver`) depends on this
protocol only, so the link imports nothing of the station.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from mission.link.packet import STATUS_OK, DataChunk


@dataclass(frozen=True)
class ChunkResult:
    """What to acknowledge for one received chunk: the chunk itself, or its whole part (``done``)."""

    chunk: DataChunk
    done: bool
    status: int = STATUS_OK


class Inbox(Protocol):
    """A durable, idempotent store of received parts.

    Attributes:
        max_part_bytes: largest part (bytes) the inbox accepts; bigger DATA payloads are malformed.
    """

    max_part_bytes: int

    def part_status(self, sighting_id: str, part_index: int) -> int | None:
        """``STATUS_OK`` / ``STATUS_REJECTED`` if the part is already stored or rejected, else None.

        Never raises for an unreachable database: None (the chunk is staged, the batch reports the outage).
        """
        ...

    def add_chunks(self, chunks: list[DataChunk]) -> list[ChunkResult]:
        """Store a batch of chunks in one transaction; one result per chunk, in order.

        A result is acknowledged only after this returns, so it must be durable (committed) by then.

        Raises:
            LinkStoreFullError: nothing of the batch was stored (a full disk, or an unreachable database
                server); the receiver acknowledges none of it and the drones send it again.
        """
        ...

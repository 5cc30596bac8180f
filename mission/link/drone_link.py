"""The drone's end of the link running in the background: its outbox, the sender and the thread sending it.

:class:`DroneLink` owns the outbox (it opens and closes it) and is given its link key and the station's
address; a thread drives the sans-IO :class:`~mission.link.sender.DroneSender` over UDP until
:meth:`DroneLink.close`, so sightings the onboard pipeline queues leave while the drone flies.

Given the onboard catalogue (a :class:`~mission.link.catalogue_sync.CatalogueSink`), the same thread keeps it
in step with the station's; :meth:`DroneLink.sync_catalogue` waits, with a deadline, until it is (what a drone
does before a flight starts).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from mission.link.catalogue_sync import CatalogueSink
from mission.link.outbox import Outbox
from mission.link.sender import DroneSender, SenderConfig
from mission.link.transports import UdpTransport, run_drone_link

log = logging.getLogger(__name__)


class DroneLink:
    """Outbox, sender and UDP link thread of one drone; use as a context manager or call :meth:`close`.

    Args:
        outbox_path: the outbox's SQLite file (created if missing).
        key: the fleet's link key (the station's).
        station_address: the station's link socket ``(host, port)``.
        config: sender tuning (the default suits a fast IP link).
        catalogue: the onboard catalogue to keep in step with the station's (None: sightings only).

    Raises:
        SchemaVersionError: the outbox was written by a newer Sylvan (nothing is left open).
        ValueError: a key shorter than a link key must be.
    """

    def __init__(
        self, outbox_path: str | Path, key: bytes, station_address: Any, config: SenderConfig | None = None,
        catalogue: CatalogueSink | None = None,
    ) -> None:  # fmt: skip
        self.outbox: Outbox | None = Outbox(outbox_path)
        self.transport: UdpTransport | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        try:
            self.sender = DroneSender(self.outbox, key, config, catalogue=catalogue)
            self.transport = UdpTransport()
            self._thread = threading.Thread(
                target=run_drone_link,
                args=(self.sender, self.transport, station_address, self._stop),
                kwargs={"until_idle": False},
                name="drone-link",
                daemon=True,
            )
            self._thread.start()
        except BaseException:
            self.close()
            raise

    def is_running(self) -> bool:
        """True while the link thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def wait_delivered(self, timeout_s: float, poll_s: float = 0.05) -> float:
        """Waits until the station has acknowledged every queued part, the thread stops or ``timeout_s``
        (wall seconds) passes; returns the seconds waited."""
        if self.outbox is None:
            raise RuntimeError("the drone link is closed")
        start = time.monotonic()
        deadline = start + timeout_s
        while self.outbox.pending_count() and time.monotonic() < deadline and self.is_running():
            time.sleep(poll_s)
        return time.monotonic() - start

    def sync_catalogue(self, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Waits until the onboard catalogue is at the station's revision, or ``timeout_s`` (wall seconds).

        Returns:
            True when in step. False (logged, with the revision the drone goes on with and why when known: no
            answer, or updates refused) when the deadline passed, the thread stopped or there is no
            catalogue: the flight goes on with what the drone has, and updates keep coming while it flies.
        """
        client = self.sender.catalogue
        if client is None:
            log.warning("the drone link has no onboard catalogue to keep in step")
            return False
        deadline = time.monotonic() + timeout_s
        while not client.in_step and time.monotonic() < deadline and self.is_running():
            time.sleep(poll_s)
        if client.in_step:
            log.info("catalogue in step with the station at revision %d", client.revision)
            return True
        if client.refused is not None:
            why = client.refused
        elif client.station_revision is None:
            why = "no answer from the station"
        else:
            why = f"the station is at revision {client.station_revision}"
        log.warning(
            "catalogue not in step within %.1f s (%s): flying with revision %d",
            timeout_s,
            why,
            client.revision,
        )
        return False

    def close(self, timeout_s: float = 5.0) -> None:
        """Stops the thread (join bounded by ``timeout_s``), closes the socket and the outbox; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("the drone link thread did not stop within %.0f s", timeout_s)
            self._thread = None
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.outbox is not None:
            self.outbox.close()
            self.outbox = None

    def __enter__(self) -> DroneLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

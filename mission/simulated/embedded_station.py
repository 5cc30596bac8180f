"""The base station embedded in a simulated flight: outbox -> encrypted UDP link -> store + review page.

:class:`EmbeddedStation` runs, in threads of the flying process, both ends of the real sightings link on
loopback: the drone's :class:`~mission.link.sender.DroneSender` reading the :class:`~mission.link.outbox.Outbox`
(``outbox.db`` in the report directory) and a :class:`~mission.station.cli.Station` (link receiver into a
SQLite :class:`~mission.station.store.StationStore`, ``station.db``, and the Flask review page on
``http_address``). The link key is fresh: the station's new database creates it. A reviewer account
``reviewer`` with a random password is created; the password is written to ``station_login.txt`` (mode
0600) in the report directory, never logged.

At the end of the flight :meth:`EmbeddedStation.drain` waits, with a deadline, until the station has
acknowledged every queued part, and :meth:`EmbeddedStation.close` stops the threads (each join bounded).
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from detection.runtime.catalogue import SpeciesEntry
from mission.link.outbox import Outbox
from mission.link.sender import DroneSender
from mission.link.transports import UdpTransport, run_drone_link
from mission.station import auth
from mission.station.cli import Station

logger = logging.getLogger(__name__)

REVIEWER = "reviewer"
DB_FILES = ("outbox.db", "station.db", "station_login.txt")


@dataclass
class Delivery:
    """What the link delivered by the end of the flight.

    Attributes:
        delivered: ids of sightings whose every part the station acknowledged.
        undelivered: ids with parts still pending in the outbox.
        pending_parts: parts still pending.
        waited_s: how long the drain waited (wall seconds).
        link_stats: the sender's counters (chunks sent, retransmitted, ...).
    """

    delivered: list[str] = field(default_factory=list)
    undelivered: list[str] = field(default_factory=list)
    pending_parts: int = 0
    waited_s: float = 0.0
    link_stats: dict[str, int] = field(default_factory=dict)


def _remove_previous(directory: Path) -> None:
    for name in DB_FILES:
        for path in (directory / name, directory / f"{name}-wal", directory / f"{name}-shm"):
            if path.exists():
                logger.info("removing %s of an earlier flight", path)
                path.unlink()


class EmbeddedStation:
    """Outbox, drone link and station, all running; use as a context manager or call :meth:`close`.

    Args:
        directory: the report directory (databases and the login file go there; earlier ones are removed).
        http: review page address ``HOST:PORT`` (port 0: a free one).
        catalogue: the species the drone's catalogue knows, offered to reviewers for assignment.
    """

    def __init__(
        self, directory: str | Path, http: str = "127.0.0.1:0", catalogue: list[SpeciesEntry] = ()
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        _remove_previous(self.directory)
        self.station_db = self.directory / "station.db"
        self.station: Station | None = Station(self.station_db, http=http, link="udp:127.0.0.1:0").start()
        host, port = self.station.http_address
        self.url = f"http://{host}:{port}/"  # the review page
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.outbox: Outbox | None = None
        self.transport: UdpTransport | None = None
        try:
            self.login_file = self._add_reviewer()
            for entry in catalogue:
                self.station.store.add_species(
                    entry.species_id, entry.scientific_name, entry.common_name, source="drone catalogue"
                )
            self.outbox = Outbox(self.directory / "outbox.db")
            key = bytes.fromhex(self.station.store.setting("link_key"))
            self.sender = DroneSender(self.outbox, key)
            self.transport = UdpTransport()
            self._thread = threading.Thread(
                target=run_drone_link,
                args=(self.sender, self.transport, self.station.link_address, self._stop),
                kwargs={"until_idle": False},
                name="drone-link",
                daemon=True,
            )
            self._thread.start()
        except BaseException:
            self._shutdown(5.0)
            raise
        logger.info("embedded station: review page %s (login in %s)", self.url, self.login_file)

    def _add_reviewer(self) -> Path:
        password = secrets.token_urlsafe(12)
        auth.add_user(self.station.store, REVIEWER, password)
        path = self.directory / "station_login.txt"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as handle:
            handle.write(f"url: {self.url}\nusername: {REVIEWER}\npassword: {password}\n")
        return path

    def finish(self, ids: list[str], timeout_s: float = 30.0, poll_s: float = 0.05) -> Delivery:
        """Waits until the station has acknowledged every queued part (or ``timeout_s``, wall), then stops.

        Args:
            ids: the sightings queued in this flight (the report's list).
            timeout_s: deadline of the wait for the link to drain.
            poll_s: how often the outbox is checked.
        """
        if self.outbox is None or self._thread is None:
            raise RuntimeError("the onboard station is already closed")
        start = time.monotonic()
        deadline = start + timeout_s
        while self.outbox.pending_count() and time.monotonic() < deadline and self._thread.is_alive():
            time.sleep(poll_s)
        waited_s = time.monotonic() - start
        undelivered = {ref.sighting_id for ref in self.outbox.pending(limit=1_000_000)}
        pending_parts = self.outbox.pending_count()
        self._shutdown(5.0)
        delivery = Delivery(
            delivered=[i for i in ids if i not in undelivered],
            undelivered=[i for i in ids if i in undelivered],
            pending_parts=pending_parts,
            waited_s=waited_s,
            link_stats=dict(self.sender.stats),
        )
        if delivery.undelivered:
            logger.warning(
                "%d sightings (%d parts) not delivered after %.1f s",
                len(delivery.undelivered),
                pending_parts,
                waited_s,
            )
        return delivery

    def close(self) -> None:
        """Stops everything without waiting for the link to drain (e.g. after an error)."""
        self._shutdown(5.0)

    def _shutdown(self, timeout_s: float) -> None:
        """Stops the link thread and the station, each wait bounded by ``timeout_s``; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.error("the drone link thread did not stop within %.0f s", timeout_s)
            self._thread = None
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.station is not None:
            self.station.stop(timeout_s)
            self.station = None
        if self.outbox is not None:
            self.outbox.close()
            self.outbox = None

    def __enter__(self) -> EmbeddedStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""The base station embedded in a simulated flight: outbox -> encrypted UDP link -> store + review page.

:class:`EmbeddedStation` runs, in threads of the flying process, both ends of the real sightings link on
loopback: the drone's :class:`~mission.link.drone_link.DroneLink` (its
:class:`~mission.link.outbox.Outbox`, ``outbox.db`` in the report directory, and the sender thread) and a
:class:`~mission.station.service.Station` (link receiver into a SQLite
:class:`~mission.station.store.StationStore`, ``station.db``, and the Flask review page on
``http_address``). The composition makes a fresh link key and gives it to both ends: the station's database
keeps it (so ``sylvan station --db station.db`` serves the same drones after the flight) and the drone's
link is handed it. A reviewer account ``reviewer`` with a random password is created; the password is
written to ``station_login.txt`` (mode 0600) in the report directory, never logged.

At the end of the flight :meth:`EmbeddedStation.finish` waits, with a deadline, until the station has
acknowledged every queued part, and :meth:`EmbeddedStation.close` stops the threads (each join bounded).
"""

from __future__ import annotations

import logging
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from detection.runtime.catalogue import SpeciesEntry
from detection.runtime.catalogue_updates import OnboardCatalogue
from mission.link.drone_link import DroneLink
from mission.link.outbox import Outbox
from mission.link.packet import new_key
from mission.station import auth
from mission.station.service import Station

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
    """Drone link (with its outbox) and station, all running; use as a context manager or call :meth:`close`.

    Args:
        directory: the report directory (databases and the login file go there; earlier ones are removed).
        http: review page address ``HOST:PORT`` (port 0: a free one).
        catalogue: the species the drone's catalogue knows, offered to reviewers for assignment.
        onboard_catalogue: the drone's catalogue (the Spotter's), kept in step with the station's over the
            link; the station is asked for it before the flight (``sync_timeout_s``, wall) and its changes
            reach the drone at every contact. None: the drone's catalogue is not updated.
        sync_timeout_s: how long the drone waits for the station's catalogue before the flight.
    """

    def __init__(
        self,
        directory: str | Path,
        http: str = "127.0.0.1:0",
        catalogue: list[SpeciesEntry] = (),
        onboard_catalogue: OnboardCatalogue | None = None,
        sync_timeout_s: float = 10.0,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        _remove_previous(self.directory)
        self.station_db = self.directory / "station.db"
        key = new_key()
        self.station: Station | None = Station(
            self.station_db, http=http, link="udp:127.0.0.1:0", key=key
        ).start()
        host, port = self.station.http_address
        self.url = f"http://{host}:{port}/"  # the review page
        self.drone: DroneLink | None = None
        try:
            self.login_file = self._add_reviewer()
            for entry in catalogue:
                self.station.store.add_species(
                    entry.species_id, entry.scientific_name, entry.common_name, source="drone catalogue"
                )
            self.drone = DroneLink(
                self.directory / "outbox.db", key, self.station.link_address, catalogue=onboard_catalogue
            )
            self.catalogue_in_step = onboard_catalogue is not None and self.drone.sync_catalogue(
                sync_timeout_s
            )
        except BaseException:
            self._shutdown(5.0)
            raise
        self.sender = self.drone.sender
        logger.info("embedded station: review page %s (login in %s)", self.url, self.login_file)

    @property
    def outbox(self) -> Outbox | None:
        """The drone's outbox, where the onboard pipeline queues sightings (None once closed)."""
        return self.drone.outbox if self.drone is not None else None

    def _add_reviewer(self) -> Path:
        password = secrets.token_urlsafe(12)
        auth.add_user(self.station.store, REVIEWER, password)
        path = self.directory / "station_login.txt"
        # Written beside and renamed, so whoever waits for the file never reads it half written.
        partial = path.with_name(path.name + ".partial")
        fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as handle:
            handle.write(f"url: {self.url}\nusername: {REVIEWER}\npassword: {password}\n")
        os.replace(partial, path)
        return path

    def finish(self, ids: list[str], timeout_s: float = 30.0, poll_s: float = 0.05) -> Delivery:
        """Waits until the station has acknowledged every queued part (or ``timeout_s``, wall), then stops.

        Args:
            ids: the sightings queued in this flight (the report's list).
            timeout_s: deadline of the wait for the link to drain.
            poll_s: how often the outbox is checked.

        Raises:
            RuntimeError: the embedded station is already closed.
        """
        outbox = self.outbox
        if outbox is None:
            raise RuntimeError("the embedded station is already closed")
        waited_s = self.drone.wait_delivered(timeout_s, poll_s)
        undelivered = {ref.sighting_id for ref in outbox.pending(limit=1_000_000)}
        pending_parts = outbox.pending_count()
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
        """Stops the drone link and the station, each wait bounded by ``timeout_s``; idempotent."""
        if self.drone is not None:
            self.drone.close(timeout_s)
            self.drone = None
        if self.station is not None:
            self.station.stop(timeout_s)
            self.station = None

    def __enter__(self) -> EmbeddedStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

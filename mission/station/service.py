"""A running base station: the link receiver (UDP; sightings in, the catalogue out to the drones) and the
review web page (HTTP) over one store."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from werkzeug.serving import make_server

from mapping.cli_args import parse_address
from mission.link.receiver import StationReceiver
from mission.link.transports import LINK_ADDRESS, UdpTransport, run_station_link
from mission.station.link_key import keep_link_key, station_key
from mission.station.store import StationStore
from mission.station.web import create_app

log = logging.getLogger(__name__)

HTTP_EXAMPLE = "127.0.0.1:8080"


class Station:
    """A running station: the UDP link thread and the HTTP server thread over one store.

    Use ``start()``/``stop()`` or :func:`run_station`. ``http_address`` and ``link_address`` give the bound
    ports (useful with port 0).

    Args:
        db: the store: a SQLite file or a PostgreSQL DSN.
        http: review page address ``HOST:PORT`` (port 0: a free one).
        link: link address ``udp:HOST:PORT`` (port 0: a free one).
        key_file: the link key (hex); default: the database's (created on first use).
        key: the link key, made by the caller; the database keeps it. Not together with ``key_file``.
        max_pages: optional database size cap (SQLite pages).
        catalogue_file: the species catalogue a new station starts from (default: the shipped one,
            :func:`detection.runtime.checkpoints.default_catalogue_path`); read once, at the first start.
        seed_catalogue: False to start with an empty catalogue instead.

    Raises:
        ValueError: a bad address or key, or both ``key`` and ``key_file``; nothing is left open.
        OSError: an address cannot be bound.
    """

    def __init__(
        self, db: str | Path, http: str = HTTP_EXAMPLE, link: str = LINK_ADDRESS,
        key_file: Path | None = None, max_pages: int | None = None, key: bytes | None = None,
        catalogue_file: Path | None = None, seed_catalogue: bool = True,
    ) -> None:  # fmt: skip
        if key is not None and key_file is not None:
            raise ValueError("give the station a link key or a key file, not both")
        self.store = StationStore(db, max_pages=max_pages)
        self.transport: UdpTransport | None = None
        try:
            key = keep_link_key(self.store, key) if key is not None else station_key(self.store, key_file)
            if seed_catalogue:
                self.store.seed_catalogue(catalogue_file)
            # Both addresses before any socket is bound: a bad one leaves none open.
            _, host, port = parse_address(http, ("http",), HTTP_EXAMPLE, origin="--http")
            _, link_host, link_port = parse_address(link, ("udp",), LINK_ADDRESS, origin="--link")
            self.transport = UdpTransport((link_host, link_port))
            # The store is the inbox and the catalogue the drones are kept in step with.
            self.receiver = StationReceiver(
                self.store, key, mtu_bytes=self.transport.mtu_bytes, catalogue=self.store
            )
            try:
                self.http = make_server(host, port, create_app(self.store), threaded=True)
            except SystemExit:  # werkzeug exits the process when it cannot bind; a flight must go on
                raise OSError(f"--http {host}:{port}: cannot listen there (address in use?)") from None
        except BaseException:
            if self.transport is not None:
                self.transport.close()
            self.store.close()
            raise
        self.http_address = self.http.server_address[:2]
        self.link_address = self.transport.address
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> Station:
        self._threads = [
            threading.Thread(
                target=run_station_link, args=(self.receiver, self.transport, self._stop), daemon=True
            ),
            threading.Thread(target=self.http.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        log.info("station: http://%s:%d  link udp:%s:%d", *self.http_address, *self.link_address)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stops both threads (each join bounded by ``timeout_s``) and closes the sockets and the store."""
        self._stop.set()
        self.http.shutdown()
        for thread in self._threads:
            thread.join(timeout_s)
        self.transport.close()
        self.http.server_close()
        self.store.close()


def run_station(
    db: str | Path, http: str, link: str, key_file: Path | None = None, stop: threading.Event | None = None,
    ready: threading.Event | None = None, catalogue_file: Path | None = None,
) -> None:  # fmt: skip
    """Run the station until ``stop`` is set (or Ctrl-C); ``ready`` is set once it listens.

    ``catalogue_file`` is the catalogue a new station starts from (default: the shipped one).
    """
    station = Station(db, http, link, key_file, catalogue_file=catalogue_file).start()
    if ready is not None:
        ready.set()
    try:
        (stop or threading.Event()).wait()
    except KeyboardInterrupt:
        pass
    finally:
        station.stop()

"""A running base station: the link receiver (UDP; sightings in, the catalogue out to the drones) and the
review web page (HTTP or HTTPS, :mod:`mission.station.http_server`) over one store."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from mapping.cli_args import parse_address
from mission.link.receiver import StationReceiver
from mission.link.transports import LINK_ADDRESS, UdpTransport, run_station_link
from mission.station.http_server import HttpOptions, is_loopback, make_server
from mission.station.link_key import keep_link_key, station_key
from mission.station.store import StationStore
from mission.station.web import create_app

log = logging.getLogger(__name__)

HTTP_EXAMPLE = "127.0.0.1:8080"


class Station:
    """A running station: the UDP link thread and the HTTP server thread over one store.

    Use ``start()``/``stop()`` or :func:`run_station`. ``http_address`` and ``link_address`` give the bound
    ports (useful with port 0), ``link_key`` the fleet's key.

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
        secret_file: the station secret that seals the link key in the database (see
            :mod:`mission.station.link_key`; default ``$SYLVAN_STATION_SECRET_FILE`` or
            ``~/.config/sylvan/station-secret``); not read with ``key_file``.
        http_options: TLS, reverse proxy and allowed hosts of the review page; beyond loopback it may only
            listen with TLS or behind a proxy (default: plain HTTP, no extra hosts).

    Raises:
        ValueError: a bad address or key, or both ``key`` and ``key_file``; nothing is left open.
        StationError: the review page may not listen there (no TLS or proxy beyond loopback), a TLS file
            is unusable, or the secret file is unsafe or not the database's.
        OSError: an address cannot be bound.
    """

    def __init__(
        self, db: str | Path, http: str = HTTP_EXAMPLE, link: str = LINK_ADDRESS,
        key_file: Path | None = None, max_pages: int | None = None, key: bytes | None = None,
        catalogue_file: Path | None = None, seed_catalogue: bool = True, secret_file: Path | None = None,
        http_options: HttpOptions | None = None,
    ) -> None:  # fmt: skip
        if key is not None and key_file is not None:
            raise ValueError("give the station a link key or a key file, not both")
        http_options = http_options or HttpOptions()
        # Both addresses before anything is opened: a bad one leaves nothing behind.
        _, host, port = parse_address(http, ("http",), HTTP_EXAMPLE, origin="--http")
        _, link_host, link_port = parse_address(link, ("udp",), LINK_ADDRESS, origin="--link")
        self.store = StationStore(db, max_pages=max_pages)
        self.transport: UdpTransport | None = None
        try:
            if key is not None:
                self.link_key = keep_link_key(self.store, key, secret_file)
            else:
                self.link_key = station_key(self.store, key_file, secret_file)
            if seed_catalogue:
                self.store.seed_catalogue(catalogue_file)
            self.transport = UdpTransport((link_host, link_port))
            if not is_loopback(link_host):
                # Packets are authenticated and encrypted, so only a warning: the port is open to the network.
                log.warning("the link listens beyond loopback on udp:%s:%d", *self.transport.address)
            # The store is the inbox and the catalogue the drones are kept in step with.
            self.receiver = StationReceiver(
                self.store, self.link_key, mtu_bytes=self.transport.mtu_bytes, catalogue=self.store
            )
            # The bound host is a name browsers may use, unless it is the wildcard (then --allowed-host).
            hosts = (*http_options.allowed_hosts, *([host] if host not in ("0.0.0.0", "") else []))
            app = create_app(self.store, self.receiver.stats, allowed_hosts=hosts)
            self.http = make_server(app, host, port, http_options)
        except BaseException:
            if self.transport is not None:
                self.transport.close()
            self.store.close()
            raise
        self.http_address = self.http.address
        self.link_address = self.transport.address
        self.scheme = "https" if http_options.tls else "http"
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> Station:
        self._threads = [
            threading.Thread(
                target=run_station_link, args=(self.receiver, self.transport, self._stop), daemon=True
            ),
            threading.Thread(target=self.http.serve_forever, daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        log.info("station: %s://%s:%d  link udp:%s:%d", self.scheme, *self.http_address, *self.link_address)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stops both threads and the server's workers (each wait bounded by ``timeout_s``) and closes the
        sockets and the store."""
        self._stop.set()
        self.http.shutdown(timeout_s)
        for thread in self._threads:
            thread.join(timeout_s)
        self.transport.close()
        self.store.close()


def run_station(
    db: str | Path, http: str, link: str, key_file: Path | None = None, stop: threading.Event | None = None,
    ready: threading.Event | None = None, catalogue_file: Path | None = None, secret_file: Path | None = None,
    http_options: HttpOptions | None = None,
) -> None:  # fmt: skip
    """Run the station until ``stop`` is set (or Ctrl-C); ``ready`` is set once it listens.

    ``catalogue_file`` is the catalogue a new station starts from (default: the shipped one);
    ``secret_file`` and ``http_options`` as :class:`Station` takes them.
    """
    station = Station(
        db, http, link, key_file, catalogue_file=catalogue_file, secret_file=secret_file,
        http_options=http_options,
    ).start()  # fmt: skip
    if ready is not None:
        ready.set()
    try:
        (stop or threading.Event()).wait()
    except KeyboardInterrupt:
        pass
    finally:
        station.stop()

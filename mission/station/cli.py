"""``sylvan station``: the base station (link receiver + review web page), its users, key and exports.

    sylvan station --db station.db --http 127.0.0.1:8080 --link udp:127.0.0.1:14600
    sylvan station --db postgresql://sylvan@dbhost/station ...   (PostgreSQL, for a fleet of drones)
    sylvan station adduser --db station.db --username ana        (password asked, or --password-stdin)
    sylvan station key --db station.db --out link.key             (the key drones need)
    sylvan station export --db station.db --dwca out.zip --csv out.csv

``--db`` is a SQLite file (the default store) or a ``postgresql://user[:password]@host[:port]/dbname`` DSN
(the database must exist; tables are created on first use; prefer ``~/.pgpass`` or ``PGPASSWORD`` to a
password in the DSN). The link key is ``--key-file`` if given, else the one kept in the database (generated
at the first start, shared by every station process on the same PostgreSQL database).
"""

from __future__ import annotations

import argparse
import getpass
import logging
import os
import sys
import threading
from pathlib import Path

from werkzeug.serving import make_server

from mission.link.cli import read_key_file
from mission.link.packet import new_key
from mission.link.receiver import StationReceiver
from mission.link.transports import UdpTransport, parse_udp_url, run_station_link
from mission.station import auth
from mission.station.exports import build_csv, build_dwca
from mission.station.store import StationStore, StoreFullError
from mission.station.web import create_app

log = logging.getLogger(__name__)


def parse_http(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (an ``http://`` prefix is allowed) -> (host, port)."""
    host, _, port = address.removeprefix("http://").rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--http {address!r} must look like 127.0.0.1:8080")
    return host, int(port)


def station_key(store: StationStore, key_file: Path | None = None) -> bytes:
    """The link key: from ``key_file``, else the database's (created on first use)."""
    if key_file is not None:
        return read_key_file(key_file)
    stored = store.setting("link_key")
    if stored is None:
        stored = store.setdefault_setting("link_key", new_key().hex())
        log.info(
            "link key in the database; give it to the drones with `sylvan station key --db %s`", store.path
        )
    return bytes.fromhex(stored)


class Station:
    """A running station: the UDP link thread and the HTTP server thread over one store.

    Use ``start()``/``stop()`` or :func:`run`. ``http_address`` and ``link_address`` give the bound ports
    (useful with port 0).
    """

    def __init__(
        self, db: str | Path, http: str = "127.0.0.1:8080", link: str = "udp:127.0.0.1:14600",
        key_file: Path | None = None, max_pages: int | None = None,
    ) -> None:  # fmt: skip
        self.store = StationStore(db, max_pages=max_pages)
        self.transport: UdpTransport | None = None
        try:
            key = station_key(self.store, key_file)
            host, port = parse_http(http)  # before any socket is bound: a bad address leaves none open
            self.transport = UdpTransport(parse_udp_url(link))
            self.receiver = StationReceiver(self.store, key, mtu_bytes=self.transport.mtu_bytes)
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
        self._stop.set()
        self.http.shutdown()
        for thread in self._threads:
            thread.join(timeout_s)
        self.transport.close()
        self.http.server_close()
        self.store.close()


def run(
    db: str | Path, http: str, link: str, key_file: Path | None = None, stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> None:  # fmt: skip
    """Run the station until ``stop`` is set (or Ctrl-C)."""
    station = Station(db, http, link, key_file).start()
    if ready is not None:
        ready.set()
    try:
        (stop or threading.Event()).wait()
    except KeyboardInterrupt:
        pass
    finally:
        station.stop()


def run_adduser(db: str | Path, username: str, password: str) -> None:
    """Add a reviewer account (raises ValueError for a bad or existing name or a short password)."""
    store = StationStore(db)
    try:
        auth.add_user(store, username, password)
    finally:
        store.close()


def run_key(db: str | Path, out: Path) -> Path:
    """Write the station's link key (hex) to ``out`` (mode 0600) for provisioning drones."""
    store = StationStore(db)
    try:
        key = station_key(store)
    finally:
        store.close()
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(key.hex() + "\n")
    return out


def run_export(db: str | Path, dwca: Path | None = None, csv_path: Path | None = None) -> None:
    """Write the Darwin Core Archive and/or the CSV."""
    store = StationStore(db)
    try:
        if dwca:
            dwca.write_bytes(build_dwca(store))
        if csv_path:
            csv_path.write_text(build_csv(store))
    finally:
        store.close()


def _cmd(args: argparse.Namespace) -> int:
    action = getattr(args, "station_action", None)
    if action == "adduser":
        if args.password_stdin:
            password = sys.stdin.readline().rstrip("\n")
        else:
            password = getpass.getpass("password: ")
            if getpass.getpass("again: ") != password:
                raise ValueError("the passwords differ")
        run_adduser(args.db, args.username, password)
        log.info("user %s added", args.username)
    elif action == "key":
        log.info("link key written to %s", run_key(args.db, args.out))
    elif action == "export":
        run_export(args.db, args.dwca, args.csv)
    else:
        if args.db is None:
            raise ValueError("--db is required")
        run(args.db, args.http, args.link, args.key_file)
    return 0


DB_HELP = "station database: a SQLite file, or postgresql://user@host[:port]/dbname"


def add_subcommand(subparsers: argparse._SubParsersAction) -> None:
    """Register ``station`` (and its ``adduser``, ``key``, ``export`` actions) on the ``sylvan`` CLI."""
    p = subparsers.add_parser("station", help="run the base station (link receiver + review web page)")
    p.add_argument("--db", help=DB_HELP)
    p.add_argument("--http", default="127.0.0.1:8080", help="web page address HOST:PORT")
    p.add_argument("--link", default="udp:127.0.0.1:14600", help="link address udp:HOST:PORT")
    p.add_argument("--key-file", type=Path, default=None, help="link key (hex); default: the database's")
    p.set_defaults(func=_cmd)
    actions = p.add_subparsers(dest="station_action")
    db_kw = dict(required=True, help=DB_HELP)
    add = actions.add_parser("adduser", help="add a reviewer account")
    add.add_argument("--db", **db_kw)
    add.add_argument("--username", required=True)
    add.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    key = actions.add_parser("key", help="write the link key for the drones")
    key.add_argument("--db", **db_kw)
    key.add_argument("--out", type=Path, required=True)
    export = actions.add_parser("export", help="write the Darwin Core Archive and/or CSV")
    export.add_argument("--db", **db_kw)
    export.add_argument("--dwca", type=Path)
    export.add_argument("--csv", type=Path)


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m mission.station.cli station ...``) until mission/cli.py wires it."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="sylvan")
    add_subcommand(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError, StoreFullError) as error:
        log.error("%s", error)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""``sylvan station``: the base station (link receiver + review web page), its users, key and exports.

    sylvan station --db station.db --http 127.0.0.1:8080 --link udp:127.0.0.1:14600
    sylvan station --db postgresql://sylvan@dbhost/station ...   (PostgreSQL, for a fleet of drones)
    sylvan station --db station.db --http 0.0.0.0:8443 --tls-cert cert.pem --tls-key key.pem \
        --allowed-host station.example.org                         (HTTPS on the network)
    sylvan station --db station.db --http 127.0.0.1:8080 --behind-proxy --allowed-host station.example.org
                                                                   (behind nginx on this host, TLS there)
    sylvan station adduser --db station.db --username ana        (password asked, or --password-stdin)
    sylvan station adduser --db station.db --username eva --role admin
    sylvan station key --db station.db --out link.key             (the key drones need)
    sylvan station export --db station.db --format dwca --out dwca.zip --public-url https://station.example.org/
    sylvan station export --db station.db --format camtrap-dp|csv --out FILE   (settings kept from before)

``--db`` is a SQLite file (the default store) or a ``postgresql://user[:password]@host[:port]/dbname`` DSN
(the database must exist; tables are created on first use; prefer ``~/.pgpass`` or ``PGPASSWORD`` to a
password in the DSN). At its first start a station's catalogue is seeded from the shipped species catalogue
(or ``--catalogue FILE``); from then on the station's catalogue is the fleet's. The link key is
``--key-file`` if given, else the one kept in the database (generated at the first start, shared by every
station process on the same PostgreSQL database), sealed there with the station secret (``--secret-file``,
default ``$SYLVAN_STATION_SECRET_FILE`` or ``~/.config/sylvan/station-secret``, created 0600): every station
process on one PostgreSQL database needs the same secret file. The review page listens beyond loopback only
with ``--tls-cert``/``--tls-key`` or ``--behind-proxy`` (see :mod:`mission.station.http_server`); it answers
400 to a ``Host`` other than ``localhost``, ``127.0.0.1``, the bound host and each ``--allowed-host``.

This module only parses arguments: the work is :func:`mission.station.service.run_station` and the runners
of :mod:`mission.station.admin`.
"""

from __future__ import annotations

import argparse
import getpass
import logging
import sys
from pathlib import Path

from mission.link.transports import LINK_ADDRESS
from mission.station.admin import run_adduser, run_export, run_key
from mission.station.auth import REVIEWER, ROLES
from mission.station.exports import FORMATS
from mission.station.exports.settings import DEFAULT_LICENCE, LICENCES
from mission.station.http_server import HttpOptions
from mission.station.service import HTTP_EXAMPLE, run_station
from mission.station.store import StoreFullError

log = logging.getLogger(__name__)


def _cmd(args: argparse.Namespace) -> int:
    action = getattr(args, "station_action", None)
    if action == "adduser":
        if args.password_stdin:
            password = sys.stdin.readline().rstrip("\n")
        else:
            password = getpass.getpass("password: ")
            if getpass.getpass("again: ") != password:
                raise ValueError("the passwords differ")
        run_adduser(args.db, args.username, password, args.role)
        log.info("%s %s added", args.role, args.username)
    elif action == "key":
        log.info("link key written to %s", run_key(args.db, args.out, args.secret_file))
    elif action == "export":
        settings = {name: getattr(args, name) for name in EXPORT_OPTIONS}
        log.info(
            "%s export written to %s", args.format, run_export(args.db, args.format, args.out, **settings)
        )
    else:
        if args.db is None:
            raise ValueError("--db is required")
        options = HttpOptions(
            tls_cert=args.tls_cert, tls_key=args.tls_key, behind_proxy=args.behind_proxy,
            trusted_proxy=args.trusted_proxy, allowed_hosts=tuple(args.allowed_host),
        )  # fmt: skip
        run_station(
            args.db, args.http, args.link, args.key_file, catalogue_file=args.catalogue,
            secret_file=args.secret_file, http_options=options,
        )  # fmt: skip
    return 0


EXPORT_OPTIONS = {
    "public_url": "the station's public base URL (media identifiers: URL + media/<id>/<part>.jpg)",
    "licence": f"licence of data and images: {', '.join(LICENCES)} or its URL (default {DEFAULT_LICENCE})",
    "contact_name": "the contact person's name",
    "contact_email": "the contact person's e-mail address",
    "organisation": "the publishing organisation",
    "rights_holder": "who holds the rights to records and images (default: the organisation)",
    "language": "ISO 639 code of the metadata's language (default en)",
    "title": "the dataset's title",
}
DB_HELP = "station database: a SQLite file, or postgresql://user@host[:port]/dbname"
SECRET_HELP = "station secret sealing the link key in the database (default ~/.config/sylvan/station-secret)"


def add_subcommand(subparsers: argparse._SubParsersAction) -> None:
    """Register ``station`` (and its ``adduser``, ``key``, ``export`` actions) on the ``sylvan`` CLI."""
    p = subparsers.add_parser("station", help="run the base station (link receiver + review web page)")
    p.add_argument("--db", help=DB_HELP)
    p.add_argument("--http", default=HTTP_EXAMPLE, help="web page address HOST:PORT")
    p.add_argument("--link", default=LINK_ADDRESS, help="link address udp:HOST:PORT")
    p.add_argument("--key-file", type=Path, default=None, help="link key (hex); default: the database's")
    p.add_argument("--catalogue", type=Path, default=None,
                   help="species catalogue a new station starts from (default: the shipped one)")  # fmt: skip
    p.add_argument("--secret-file", type=Path, default=None, help=SECRET_HELP)
    p.add_argument(
        "--tls-cert", type=Path, default=None, help="serve HTTPS with this PEM certificate (chain)"
    )
    p.add_argument("--tls-key", type=Path, default=None, help="the PEM private key of --tls-cert")
    p.add_argument("--behind-proxy", action="store_true",
                   help="a TLS reverse proxy forwards to --http (its X-Forwarded-* trusted from "
                        "--trusted-proxy only)")  # fmt: skip
    p.add_argument("--trusted-proxy", default="127.0.0.1", metavar="IP",
                   help="the reverse proxy's address (default 127.0.0.1: on this host)")  # fmt: skip
    p.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a host name the review page may be reached by (repeatable)")  # fmt: skip
    p.set_defaults(func=_cmd)
    actions = p.add_subparsers(dest="station_action")
    db_kw = dict(required=True, help=DB_HELP)
    add = actions.add_parser("adduser", help="add a reviewer or admin account")
    add.add_argument("--db", **db_kw)
    add.add_argument("--username", required=True)
    add.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    add.add_argument("--role", choices=ROLES, default=REVIEWER, help="reviewer (default) or admin")
    key = actions.add_parser("key", help="write the link key for the drones")
    key.add_argument("--db", **db_kw)
    key.add_argument("--out", type=Path, required=True)
    key.add_argument("--secret-file", type=Path, default=None, help=SECRET_HELP)
    export = actions.add_parser(
        "export", help="write a Darwin Core Archive, a Camtrap DP package or an occurrence CSV",
        description="Options other than --db, --format and --out are stored in the station: later exports "
        "and the web downloads use them too.",
    )  # fmt: skip
    export.add_argument("--db", **db_kw)
    export.add_argument("--format", required=True, choices=FORMATS)
    export.add_argument("--out", type=Path, required=True, help="file to write (a zip, or the CSV)")
    for name, help_text in EXPORT_OPTIONS.items():
        export.add_argument("--" + name.replace("_", "-"), default=None, help=help_text)


def main(argv: list[str] | None = None) -> int:
    """``python -m mission.station.cli station ...``: the ``station`` subcommand alone, as ``sylvan`` runs it.

    Returns:
        The exit status: 0, or 2 after logging a bad input or a failed operation.
    """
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

"""A throwaway PostgreSQL cluster (initdb + pg_ctl in a temp dir, 127.0.0.1, a free port) for tests.

    with TemporaryPostgres.start() as cluster:
        dsn = cluster.create_database("station")       # postgresql://sylvan@127.0.0.1:PORT/station
        store = StationStore(dsn)

initdb refuses to run as root: as root the cluster runs as the ``postgres`` system user (``runuser``); any
other user runs it as itself. Binaries are looked up on PATH, then in ``/usr/lib/postgresql/*/bin``
(Debian's ``postgresql`` package). :func:`unavailable_reason` says why a cluster cannot be started.
"""

from __future__ import annotations

import glob
import logging
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

SERVER_USER = "postgres"
SUPERUSER = "sylvan"
START_TIMEOUT_S = 60


def find_bin_dir() -> Path | None:
    """The folder with initdb, pg_ctl and postgres, or None."""
    candidates = []
    on_path = shutil.which("initdb")
    if on_path:
        candidates.append(Path(os.path.realpath(on_path)).parent)
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for folder in candidates:
        if all((folder / name).is_file() for name in ("initdb", "pg_ctl", "postgres")):
            return folder
    return None


def _run_as() -> list[str]:
    """Command prefix to run the server as a non-root user."""
    if os.geteuid() != 0:
        return []
    return ["runuser", "-u", SERVER_USER, "--"]


def unavailable_reason() -> str | None:
    """Why no throwaway cluster can be started here (None when it can)."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "psycopg 3 is not installed (pip install 'psycopg[binary]')"
    if find_bin_dir() is None:
        return "no PostgreSQL server binaries (initdb, pg_ctl, postgres) found (apt-get install postgresql)"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam(SERVER_USER)
        except KeyError:
            return f"running as root and there is no {SERVER_USER!r} user for initdb"
        if shutil.which("runuser") is None:
            return "running as root and runuser (util-linux) is missing"
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class TemporaryPostgres:
    """A running cluster; :meth:`stop` (or leaving the ``with`` block) stops it and deletes its files."""

    def __init__(self, root: Path, bin_dir: Path, port: int) -> None:
        self.root, self.bin_dir, self.port = root, bin_dir, port
        self.data_dir = root / "data"
        self._databases = 0

    @classmethod
    def start(cls, timeout_s: float = START_TIMEOUT_S) -> TemporaryPostgres:
        """initdb and start a cluster; raises RuntimeError with the server's log on failure."""
        reason = unavailable_reason()
        if reason:
            raise RuntimeError(reason)
        bin_dir = find_bin_dir()
        root = Path(tempfile.mkdtemp(prefix="sylvan-pg-"))
        if os.geteuid() == 0:
            user = pwd.getpwnam(SERVER_USER)
            os.chown(root, user.pw_uid, user.pw_gid)
        cluster = cls(root, bin_dir, _free_port())
        try:
            cluster._run(
                "initdb", "-D", str(cluster.data_dir), "-U", SUPERUSER, "--auth=trust", "-E", "UTF8",
                "--locale=C", "--no-sync", timeout_s=timeout_s,
            )  # fmt: skip
            options = (
                f"-c listen_addresses=127.0.0.1 -p {cluster.port} -k {root} -c fsync=off "
                "-c synchronous_commit=off -c full_page_writes=off -c max_connections=40"
            )
            cluster._run(
                "pg_ctl", "-D", str(cluster.data_dir), "-l", str(root / "server.log"), "-w",
                "-t", str(int(timeout_s)), "-o", options, "start", timeout_s=timeout_s + 10,
            )  # fmt: skip
        except BaseException:
            cluster.stop()
            raise
        log.info("temporary PostgreSQL on 127.0.0.1:%d in %s", cluster.port, root)
        return cluster

    def _run(self, tool: str, *args: str, timeout_s: float) -> None:
        command = [*_run_as(), str(self.bin_dir / tool), *args]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, cwd=self.root)
        if done.returncode != 0:
            server_log = self.root / "server.log"
            tail = server_log.read_text()[-2000:] if server_log.exists() else ""
            raise RuntimeError(f"{tool} failed ({done.returncode}): {done.stderr.strip()}\n{tail}")

    def dsn(self, dbname: str = "postgres") -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, name: str | None = None) -> str:
        """A new empty database; returns its DSN."""
        import psycopg

        self._databases += 1
        name = name or f"station_{self._databases}"
        with psycopg.connect(self.dsn(), autocommit=True, connect_timeout=10) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.dsn(name)

    def stop(self) -> None:
        """Stop the server (fast shutdown) and delete the cluster's files."""
        if (self.data_dir / "postmaster.pid").exists():
            try:
                self._run("pg_ctl", "-D", str(self.data_dir), "-m", "fast", "-w", "-t", "30", "stop",
                          timeout_s=40)  # fmt: skip
            except (RuntimeError, subprocess.TimeoutExpired) as error:
                log.error("could not stop the temporary PostgreSQL in %s: %s", self.root, error)
                return  # keep the files: the server may still be using them
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> TemporaryPostgres:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

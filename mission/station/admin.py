"""Station administration as plain functions: reviewer accounts, the link key for drones, exports."""

from __future__ import annotations

from pathlib import Path

from mission.link.keys import write_key_file
from mission.station import auth
from mission.station.exports import build_csv, build_dwca
from mission.station.link_key import station_key
from mission.station.store import StationStore


def run_adduser(db: str | Path, username: str, password: str, role: str = auth.REVIEWER) -> None:
    """Add an account with ``role`` ('reviewer' or 'admin'); raises AccountError (a ValueError) for a bad or
    existing name, a bad role or a short password."""
    with StationStore(db) as store:
        auth.add_user(store, username, password, role)


def run_key(db: str | Path, out: Path, secret_file: Path | None = None) -> Path:
    """Write the station's link key (hex) to ``out`` (mode 0600) for provisioning drones; the key is opened
    with the station secret (``secret_file``; default: :func:`~mission.station.link_key.secret_path`)."""
    with StationStore(db) as store:
        key = station_key(store, secret_file=secret_file)
    return write_key_file(key, out)


def run_export(db: str | Path, dwca: Path | None = None, csv_path: Path | None = None) -> None:
    """Write the Darwin Core Archive and/or the CSV."""
    with StationStore(db) as store:
        if dwca:
            dwca.write_bytes(build_dwca(store))
        if csv_path:
            csv_path.write_text(build_csv(store))

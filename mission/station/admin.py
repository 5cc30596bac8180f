"""Station administration as plain functions: reviewer accounts, the link key for drones, exports."""

from __future__ import annotations

from pathlib import Path

from mission.link.keys import write_key_file
from mission.station import auth
from mission.station.exports import ExportSettings, build_export
from mission.station.exports.settings import SETTING_PREFIX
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


def run_export(db: str | Path, export_format: str, out: Path, **settings: str | None) -> Path:
    """Write one export (``dwca``, ``camtrap-dp`` or ``csv``) to ``out``.

    Args:
        settings: :class:`~mission.station.exports.ExportSettings` fields (``public_url``, ``licence``,
            ``contact_name``...); those not None are validated, then stored in the station's settings, so
            later exports and the web download use them too.

    Returns:
        ``out``.

    Raises:
        ExportError: an invalid setting or format (nothing stored, nothing written).
        NothingToExportError: nothing to publish in an archive.
    """
    with StationStore(db) as store:
        chosen = ExportSettings.from_store(store, **settings)
        for name, value in settings.items():
            if value is not None:
                store.set_setting(SETTING_PREFIX + name, getattr(chosen, name))
        data = build_export(store, export_format, chosen)
    out.write_bytes(data)
    return out

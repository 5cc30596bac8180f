"""The station's link key: the fleet's shared secret that drones encrypt their sightings with.

The key is a key file's if one is given, else the one the station's database keeps (created at the first
start, so every station process on one PostgreSQL database shares it). A composition that makes the key
itself hands it to the station, which keeps it in its database (:func:`keep_link_key`).

The database never holds the key in plain text: it holds it sealed (AES-256-GCM) under a key-encryption
key, the station secret, kept in a separate file readable only by its owner (mode 0600; created on first
use). The secret file is, in order: the one given (``--secret-file``), ``$SYLVAN_STATION_SECRET_FILE``, or
``~/.config/sylvan/station-secret`` (``$XDG_CONFIG_HOME`` honoured). So a copy of the database alone (a
backup, a stolen disk image of the data directory) does not yield the key. Every station process sharing
one PostgreSQL database must be given the same secret file. A database written before the key was sealed
(plain hex in ``settings``) is migrated on first open: the key sealed, the plain text deleted (on SQLite
with ``secure_delete`` and a WAL checkpoint, so its bytes are overwritten in the file; PostgreSQL frees
the old row version at its next vacuum).
"""

from __future__ import annotations

import logging
import os
import secrets
import tempfile
from contextlib import contextmanager
from pathlib import Path

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from mapping.errors import StationError
from mission.link.keys import read_key_file, write_key_file
from mission.link.packet import load_key, new_key
from mission.station.store import StationStore

log = logging.getLogger(__name__)

PLAIN_SETTING = "link_key"  # schema 3 and before: the key as hex; migrated, never written
SEALED_SETTING = "link_key_sealed"
SECRET_ENV = "SYLVAN_STATION_SECRET_FILE"
SEALED_PREFIX = "aes256gcm:"
ASSOCIATED_DATA = b"sylvan station link key v1"
SECRET_BYTES = 32
NONCE_BYTES = 12


class StationSecretError(StationError, ValueError):
    """The station secret file is unsafe or malformed, or not the one the database's link key was sealed
    with."""


def secret_path(secret_file: str | Path | None = None) -> Path:
    """Where the station secret is: ``secret_file``, else ``$SYLVAN_STATION_SECRET_FILE``, else
    ``$XDG_CONFIG_HOME/sylvan/station-secret`` (default ``~/.config``)."""
    if secret_file is not None:
        return Path(secret_file)
    if os.environ.get(SECRET_ENV):
        return Path(os.environ[SECRET_ENV])
    config = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return config / "sylvan" / "station-secret"


def station_secret(secret_file: str | Path | None = None) -> bytes:
    """The station secret (32 bytes) in ``secret_path(secret_file)``, created (mode 0600) if missing.

    Creation is atomic (written aside, then linked into place), so stations starting together agree.

    Raises:
        StationSecretError: the file can be read by others than its owner, or does not hold a secret.
    """
    path = secret_path(secret_file)
    if not path.exists():
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd, aside = tempfile.mkstemp(dir=path.parent, prefix=".station-secret-")  # mode 0600
        os.close(fd)
        try:
            write_key_file(secrets.token_bytes(SECRET_BYTES), aside)  # a key file, as the drones' is
            os.link(aside, path)
            log.info("station secret created in %s (the link key in the database is sealed with it)", path)
        except FileExistsError:
            pass  # another station made it first: use theirs
        finally:
            os.unlink(aside)
    if path.stat().st_mode & 0o077:
        raise StationSecretError(f"station secret {path} can be read by others: chmod 600 {path}")
    try:
        secret = read_key_file(path)
    except ValueError:
        secret = b""
    if len(secret) != SECRET_BYTES:
        raise StationSecretError(f"station secret {path} does not hold {SECRET_BYTES} bytes of hex")
    return secret


def seal(secret: bytes, key: bytes) -> str:
    """``key`` encrypted and authenticated under ``secret``, as text for the settings table."""
    nonce = secrets.token_bytes(NONCE_BYTES)
    return SEALED_PREFIX + (nonce + AESGCM(secret).encrypt(nonce, key, ASSOCIATED_DATA)).hex()


def unseal(secret: bytes, sealed: str, origin: str = "the database") -> bytes:
    """The key :func:`seal` sealed.

    Raises:
        StationSecretError: ``sealed`` was sealed under another secret, or is damaged.
    """
    try:
        raw = bytes.fromhex(sealed.removeprefix(SEALED_PREFIX))
        return AESGCM(secret).decrypt(raw[:NONCE_BYTES], raw[NONCE_BYTES:], ASSOCIATED_DATA)
    except (ValueError, InvalidTag):
        raise StationSecretError(
            f"the link key of {origin} does not open with this station secret: give the station the secret "
            f"file it was first started with (--secret-file or ${SECRET_ENV})"
        ) from None


@contextmanager
def _overwriting_deletes(store: StationStore):
    """On SQLite, rows deleted in the block are zeroed in the file, and the WAL is emptied after it."""
    if store.dialect != "sqlite":
        yield
        return
    with store.lock:
        before = store.db.one("PRAGMA secure_delete")[0]
        store.db.execute("PRAGMA secure_delete=ON")
        try:
            yield
        finally:
            store.db.execute(f"PRAGMA secure_delete={int(before)}")
        store.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")


def _store_sealed(store: StationStore, sealed: str, replace: bool) -> str:
    """Store ``sealed`` (replacing any key if ``replace``, else only if there is none) and delete a plain
    one; returns the sealed key the database now holds."""
    conflict = "DO UPDATE SET value=excluded.value" if replace else "DO NOTHING"
    with _overwriting_deletes(store), store.transaction([f"settings:{SEALED_SETTING}"]) as db:
        db.execute(f"INSERT INTO settings (key, value) VALUES (?, ?) ON CONFLICT (key) {conflict}",
                   (SEALED_SETTING, sealed))  # fmt: skip
        db.execute("DELETE FROM settings WHERE key=?", (PLAIN_SETTING,))
        return db.one("SELECT value FROM settings WHERE key=?", (SEALED_SETTING,))[0]


def station_key(
    store: StationStore, key_file: Path | None = None, secret_file: str | Path | None = None
) -> bytes:
    """The link key: from ``key_file``, else the database's (created on first use), opened with the station
    secret (:func:`station_secret` of ``secret_file``).

    Raises:
        StationSecretError: the secret file is unsafe, or not the one the database's key was sealed with.
        ValueError: ``key_file`` holds no valid key.
    """
    if key_file is not None:
        return read_key_file(key_file)
    secret = station_secret(secret_file)
    plain = store.setting(PLAIN_SETTING)
    sealed = store.setting(SEALED_SETTING)
    if plain is not None:
        sealed = _store_sealed(store, seal(secret, load_key(plain)), replace=False)
        log.info("link key of %s sealed with the station secret %s", store.path, secret_path(secret_file))
    elif sealed is None:
        sealed = _store_sealed(store, seal(secret, new_key()), replace=False)
        log.info(
            "link key in the database; give it to the drones with `sylvan station key --db %s`", store.path
        )
    return unseal(secret, sealed, str(store.path))


def keep_link_key(store: StationStore, key: bytes, secret_file: str | Path | None = None) -> bytes:
    """Make ``key`` the database's link key (replacing any earlier one), sealed with the station secret;
    returns it.

    Raises:
        ValueError: ``key`` is shorter than a link key must be.
        StationSecretError: the secret file is unsafe.
    """
    key = load_key(key)
    _store_sealed(store, seal(station_secret(secret_file), key), replace=True)
    return key

"""Station accounts and web sessions: scrypt password hashes, roles, server-side sessions with a CSRF token.

Session tokens are random (256 bit) and only their SHA-256 is stored, so a copy of the database does not
yield a valid cookie. Each session carries its own CSRF token that every state-changing request must echo.

A user is a ``reviewer`` (reviews individuals) or an ``admin`` (also manages users and the catalogue:
views guarded by :func:`require_admin`). A disabled account keeps its row and its hash behind a ``!``
prefix (as ``/etc/shadow`` does), so it can be enabled again; it cannot log in and its sessions end.

Refusing a login costs one scrypt run whatever the user name (unknown, disabled or known with a wrong
password), so the time of a refusal does not tell which names exist.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import re
import secrets
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import NamedTuple

from flask import abort, g, jsonify, request

from mapping.errors import StationError
from mission.station.store import StationStore, utc_now_iso

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
USERNAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
MIN_PASSWORD_CHARS = 8
SESSION_TTL = timedelta(hours=12)
REVIEWER, ADMIN = "reviewer", "admin"
ROLES = (REVIEWER, ADMIN)
DISABLED_PREFIX = "!"


class AccountError(StationError, ValueError):
    """An account operation was refused: a bad name, role or password, an existing or unknown user, or a
    change that would leave the station without an admin."""


class Session(NamedTuple):
    """A valid web session: who is signed in, the session's CSRF token and the user's role."""

    username: str
    csrf: str
    role: str


def hash_password(password: str) -> str:
    """``scrypt$N$r$p$salt$hash`` (hex) of ``password``."""
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=32)
    return f"scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    """Constant-time check of ``password`` against a ``hash_password`` string."""
    try:
        scheme, n, r, p, salt, digest = stored.split("$")
        if scheme != "scrypt":
            return False
        candidate = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=len(digest) // 2
        )
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(candidate.hex(), digest)


@functools.cache
def dummy_hash() -> str:
    """A hash of a random password, made once per process (the web app makes it when it is created, so no
    refusal pays for making it): checking against it costs what checking a real user's hash costs."""
    return hash_password(secrets.token_urlsafe(16))


def _check_new(username: str, password: str | None, role: str) -> None:
    if not USERNAME_RE.match(username):
        raise AccountError(f"username {username!r} must be 1-64 letters, digits or _.@-")
    if password is not None and len(password) < MIN_PASSWORD_CHARS:
        raise AccountError(f"password must have at least {MIN_PASSWORD_CHARS} characters")
    if role not in ROLES:
        raise AccountError(f"role {role!r} must be one of {', '.join(ROLES)}")


def add_user(store: StationStore, username: str, password: str, role: str = REVIEWER) -> None:
    """Create an account with ``role`` (``reviewer`` or ``admin``).

    Raises:
        AccountError (a ValueError): a bad name or role, a short password or an existing user.
    """
    _check_new(username, password, role)
    with store.transaction(["users"]) as db:
        if db.one("SELECT 1 FROM users WHERE username=?", (username,)):
            raise AccountError(f"user {username!r} already exists")
        db.execute(
            "INSERT INTO users (username, password_hash, created_utc, role) VALUES (?,?,?,?)",
            (username, hash_password(password), utc_now_iso(), role),
        )


def user_role(store: StationStore, username: str) -> str | None:
    """The role of an enabled account, None for an unknown or disabled one."""
    with store.lock:
        row = store.db.one("SELECT role, password_hash FROM users WHERE username=?", (username,))
    return row[0] if row and not row[1].startswith(DISABLED_PREFIX) else None


def list_users(store: StationStore) -> list[dict]:
    """Every account: ``username``, ``role``, ``disabled`` (bool), ``created_utc``; by name."""
    with store.lock:
        rows = store.db.all("SELECT username, role, password_hash, created_utc FROM users ORDER BY username")
    return [
        {
            "username": name,
            "role": role,
            "disabled": hashed.startswith(DISABLED_PREFIX),
            "created_utc": created,
        }
        for name, role, hashed, created in rows
    ]


def _enabled_admins(db, other_than: str) -> int:
    row = db.one(
        "SELECT count(*) FROM users WHERE role=? AND username<>? AND password_hash NOT LIKE ?",
        (ADMIN, other_than, DISABLED_PREFIX + "%"),
    )
    return row[0]


def _change_user(store: StationStore, username: str, change: Callable, keeps_admin: bool) -> None:
    """Run ``change(db, password_hash)`` on an existing account, refusing to remove the last enabled admin."""
    with store.transaction(["users"]) as db:
        row = db.one("SELECT role, password_hash FROM users WHERE username=?", (username,))
        if row is None:
            raise AccountError(f"no user {username!r}")
        is_admin = row[0] == ADMIN and not row[1].startswith(DISABLED_PREFIX)
        if is_admin and not keeps_admin and _enabled_admins(db, username) == 0:
            raise AccountError(f"{username!r} is the last admin: make another admin first")
        change(db, row[1])


def set_role(store: StationStore, username: str, role: str) -> None:
    """Give ``username`` the role ``role``. Raises AccountError for a bad role, an unknown user or the
    last admin's demotion."""
    _check_new(username, None, role)

    def change(db, _) -> None:
        db.execute("UPDATE users SET role=? WHERE username=?", (role, username))

    _change_user(store, username, change, keeps_admin=role == ADMIN)


def set_disabled(store: StationStore, username: str, disabled: bool) -> None:
    """Disable (its sessions end) or enable an account. Raises AccountError for an unknown user or the
    last admin's disabling."""

    def change(db, hashed: str) -> None:
        plain = hashed.removeprefix(DISABLED_PREFIX)
        new = DISABLED_PREFIX + plain if disabled else plain
        db.execute("UPDATE users SET password_hash=? WHERE username=?", (new, username))
        if disabled:
            db.execute("DELETE FROM web_sessions WHERE username=?", (username,))

    _change_user(store, username, change, keeps_admin=not disabled)


def remove_user(store: StationStore, username: str) -> None:
    """Delete an account and its sessions (its decisions keep its name). Raises AccountError for an unknown
    user or the last admin."""

    def change(db, _) -> None:
        db.execute("DELETE FROM web_sessions WHERE username=?", (username,))
        db.execute("DELETE FROM users WHERE username=?", (username,))

    _change_user(store, username, change, keeps_admin=False)


def authenticate(store: StationStore, username: str, password: str) -> bool:
    """True if ``username`` is an enabled account and ``password`` its password.

    Every refusal costs one scrypt run, as a success does: an unknown or disabled name is checked against
    a dummy hash of the same parameters.
    """
    with store.lock:
        row = store.db.one("SELECT password_hash FROM users WHERE username=?", (username,))
    if row is None or row[0].startswith(DISABLED_PREFIX):
        verify_password(password, dummy_hash())
        return False
    return verify_password(password, row[0])


def _token_key(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_session(store: StationStore, username: str) -> tuple[str, str]:
    """A new session for ``username``: (cookie token, CSRF token)."""
    token, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
    expires = (datetime.now(tz=UTC) + SESSION_TTL).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    with store.transaction() as db:
        db.execute("DELETE FROM web_sessions WHERE expires_utc < ?", (utc_now_iso(),))
        db.execute(
            "INSERT INTO web_sessions (token_sha256, username, csrf, expires_utc) VALUES (?,?,?,?)",
            (_token_key(token), username, csrf, expires),
        )
    return token, csrf


def lookup_session(store: StationStore, token: str | None) -> Session | None:
    """The session of a valid, unexpired token of an enabled account, else None."""
    if not token or len(token) > 200:
        return None
    with store.lock:
        row = store.db.one(
            "SELECT s.username, s.csrf, u.role FROM web_sessions s JOIN users u ON u.username = s.username "
            "WHERE s.token_sha256=? AND s.expires_utc > ? AND u.password_hash NOT LIKE ?",
            (_token_key(token), utc_now_iso(), DISABLED_PREFIX + "%"),
        )
    return Session(*row) if row else None


def delete_session(store: StationStore, token: str) -> None:
    with store.transaction() as db:
        db.execute("DELETE FROM web_sessions WHERE token_sha256=?", (_token_key(token),))


def require_admin(view: Callable) -> Callable:
    """Guard a Flask view of the app (behind its login wall, which sets ``g.role``) for admins only.

    A signed-in reviewer gets 403: JSON ``{"error": ...}`` under ``/api/``, the error page elsewhere.
    """

    @functools.wraps(view)
    def guarded(*args, **kwargs):
        if g.get("role") != ADMIN:
            if request.path.startswith("/api/"):
                return jsonify(error="admin only"), 403
            abort(403)
        return view(*args, **kwargs)

    return guarded

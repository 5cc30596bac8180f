"""Reviewer accounts and web sessions: scrypt password hashes, server-side sessions with a CSRF token.

Session tokens are random (256 bit) and only their SHA-256 is stored, so a copy of the database does not
yield a valid cookie. Each session carries its own CSRF token that every state-changing request must echo.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from datetime import UTC, datetime, timedelta

from mission.station.store import StationStore, utc_now_iso

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
USERNAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
MIN_PASSWORD_CHARS = 8
SESSION_TTL = timedelta(hours=12)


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


def add_user(store: StationStore, username: str, password: str) -> None:
    """Create a reviewer. Raises ValueError for a bad name, a short password or an existing user."""
    if not USERNAME_RE.match(username):
        raise ValueError(f"username {username!r} must be 1-64 letters, digits or _.@-")
    if len(password) < MIN_PASSWORD_CHARS:
        raise ValueError(f"password must have at least {MIN_PASSWORD_CHARS} characters")
    with store.transaction(["users"]) as db:
        if db.one("SELECT 1 FROM users WHERE username=?", (username,)):
            raise ValueError(f"user {username!r} already exists")
        db.execute(
            "INSERT INTO users (username, password_hash, created_utc) VALUES (?,?,?)",
            (username, hash_password(password), utc_now_iso()),
        )


def authenticate(store: StationStore, username: str, password: str) -> bool:
    with store.lock:
        row = store.db.one("SELECT password_hash FROM users WHERE username=?", (username,))
    if row is None:
        verify_password(password, hash_password("timing-equaliser"))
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


def lookup_session(store: StationStore, token: str | None) -> tuple[str, str] | None:
    """(username, csrf) for a valid, unexpired session token, else None."""
    if not token or len(token) > 200:
        return None
    with store.lock:
        row = store.db.one(
            "SELECT username, csrf FROM web_sessions WHERE token_sha256=? AND expires_utc > ?",
            (_token_key(token), utc_now_iso()),
        )
    return (row[0], row[1]) if row else None


def delete_session(store: StationStore, token: str) -> None:
    with store.transaction() as db:
        db.execute("DELETE FROM web_sessions WHERE token_sha256=?", (_token_key(token),))

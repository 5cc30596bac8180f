"""Login throttling: failed logins counted per user name and per client address, with growing lockouts.

The counts live in the database (``login_failures``), so they hold across station restarts and are shared
by every station process on one PostgreSQL database. Two counters see each failed login: ``user:NAME``
(whichever address it came from, known name or not, so a lockout tells nothing about which names exist)
and ``addr:ADDRESS`` (whichever name it tried). After ``max_failures`` failures a counter locks for
``base_lockout_s``, doubling with each further failure up to ``max_lockout_s``. While either counter of a
login is locked, the login is refused (HTTP 429 with ``Retry-After``) before its password is checked, and the
refusal is not counted.

What this gives against one attacker hammering one user from one address: after ``max_failures`` guesses
both the address and the user are locked. The address stays locked for ever longer, since its attempts
never stop; the user's lock is not renewed while the attacker's address is locked out, so once it expires
the user logs in with the right password from another address. An attacker spreading guesses over many
addresses still meets the user's lock, which then grows with every guess that gets through. A success
clears the user's and its address's counters; failures older than ``forget_after_s`` are forgotten.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from mission.station.store import StationStore

TIME_FORMAT = "%Y-%m-%dT%H:%M:%S.%fZ"
USER, ADDRESS = "user:", "addr:"


@dataclass(frozen=True)
class ThrottlePolicy:
    """When failed logins lock, and for how long.

    Attributes:
        max_failures: failures of one counter before its first lockout.
        base_lockout_s: the first lockout (seconds); each further failure doubles it.
        max_lockout_s: the longest lockout (seconds).
        forget_after_s: a counter whose last failure is older than this starts again from zero.
    """

    max_failures: int = 5
    base_lockout_s: float = 30.0
    max_lockout_s: float = 15 * 60.0
    forget_after_s: float = 24 * 3600.0

    def lockout_s(self, failures: int) -> float:
        """The lockout (seconds) after ``failures`` failures: 0 below ``max_failures``."""
        if failures < self.max_failures:
            return 0.0
        return min(self.base_lockout_s * 2.0 ** min(failures - self.max_failures, 32), self.max_lockout_s)


def _time(text: str | None) -> datetime | None:
    return datetime.strptime(text, TIME_FORMAT).replace(tzinfo=UTC) if text else None


def _keys(username: str, address: str) -> list[str]:
    return [USER + username[:64], ADDRESS + address[:64]]


class LoginThrottle:
    """The login throttle over a store's ``login_failures`` table.

    Args:
        store: the station's store.
        policy: thresholds and lockout lengths.
        clock: the current time (an aware UTC datetime); tests advance a fake one.
    """

    def __init__(
        self, store: StationStore, policy: ThrottlePolicy = ThrottlePolicy(),
        clock: Callable[[], datetime] = lambda: datetime.now(tz=UTC),
    ) -> None:  # fmt: skip
        self.store = store
        self.policy = policy
        self.clock = clock

    def retry_after_s(self, username: str, address: str) -> int:
        """Whole seconds until a login of ``username`` from ``address`` may be tried; 0: it may now."""
        now = self.clock()
        with self.store.lock:
            rows = self.store.db.all(
                "SELECT locked_until_utc FROM login_failures WHERE key IN (?,?)", _keys(username, address)
            )
        waits = [(_time(row[0]) - now).total_seconds() for row in rows if row[0]]
        return max([math.ceil(w) for w in waits if w > 0], default=0)

    def record_failure(self, username: str, address: str) -> int:
        """Count a failed login of ``username`` from ``address``; the lockout it caused (whole seconds, 0:
        none yet)."""
        now = self.clock()
        forget = now - timedelta(seconds=self.policy.forget_after_s)
        keys = _keys(username, address)
        lockout = 0.0
        with self.store.transaction(["login_failures:" + key for key in keys]) as db:
            db.execute(
                "DELETE FROM login_failures WHERE last_failure_utc < ?", (forget.strftime(TIME_FORMAT),)
            )
            for key in keys:
                row = db.one("SELECT failures FROM login_failures WHERE key=?", (key,))
                failures = (row[0] if row else 0) + 1
                seconds = self.policy.lockout_s(failures)
                until = (now + timedelta(seconds=seconds)).strftime(TIME_FORMAT) if seconds else None
                db.execute(
                    "INSERT INTO login_failures (key, failures, locked_until_utc, last_failure_utc) "
                    "VALUES (?,?,?,?) ON CONFLICT (key) DO UPDATE SET failures=excluded.failures, "
                    "locked_until_utc=excluded.locked_until_utc, last_failure_utc=excluded.last_failure_utc",
                    (key, failures, until, now.strftime(TIME_FORMAT)),
                )
                lockout = max(lockout, seconds)
        return math.ceil(lockout)

    def record_success(self, username: str, address: str) -> None:
        """Clear the counters of ``username`` and of ``address`` after a successful login."""
        self.unlock(*_keys(username, address))

    def unlock(self, *keys: str) -> None:
        """Forget the counters ``keys`` (``user:NAME``, ``addr:ADDRESS``), as an admin does."""
        with self.store.transaction(["login_failures:" + key for key in keys]) as db:
            for key in keys:
                db.execute("DELETE FROM login_failures WHERE key=?", (key,))

    def entries(self, limit: int = 200) -> list[dict]:
        """At most ``limit`` counters: ``key``, ``failures``, ``last_failure_utc``, ``locked_until_utc`` and
        ``retry_after_s`` (0 when not locked now); locked ones first, then by key."""
        now = self.clock()
        with self.store.lock:
            rows = self.store.db.dicts(
                "SELECT key, failures, locked_until_utc, last_failure_utc FROM login_failures ORDER BY key"
            )
        for row in rows:
            until = _time(row["locked_until_utc"])
            row["retry_after_s"] = max(0, math.ceil((until - now).total_seconds())) if until else 0
        return sorted(rows, key=lambda r: (r["retry_after_s"] == 0, r["key"]))[:limit]

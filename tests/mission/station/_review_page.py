"""A reviewer's HTTP client for the station's review page (urllib + a cookie jar), and a poller thread."""

from __future__ import annotations

import http.cookiejar
import re
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

ID_RE = re.compile(r'class="sighting" data-id="([0-9a-f-]{36})"')


class ReviewClient:
    """Logs in to the review page at ``url`` (``http://HOST:PORT/``) and fetches pages."""

    def __init__(self, url: str, username: str, password: str, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.timeout_s = timeout_s
        self.opener = urllib.request.build_opener(
            urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar())
        )
        form = self.get("/login")
        token = re.search(r'name="csrf_token" value="([^"]+)"', form).group(1)
        body = urllib.parse.urlencode({"username": username, "password": password, "csrf_token": token})
        with self.opener.open(f"{self.url}/login", body.encode(), timeout=timeout_s) as response:
            page = response.read().decode()
        if 'id="queue"' not in page:
            raise RuntimeError("login to the review page failed")

    def get(self, path: str) -> str:
        with self.opener.open(f"{self.url}{path}", timeout=self.timeout_s) as response:
            return response.read().decode()

    def queue_ids(self) -> list[str]:
        """Sighting ids on the review queue (all statuses), in page order."""
        return ID_RE.findall(self.get("/?status=all&limit=1000"))


def read_login(path: Path) -> dict[str, str]:
    """The ``key: value`` lines of ``station_login.txt``."""
    lines = path.read_text().splitlines()
    return dict(line.split(": ", 1) for line in lines if ": " in line)


class PagePoller(threading.Thread):
    """Waits for the login file, logs in and fetches the queue every ``period_s`` until stopped.

    ``pages`` counts the queue pages fetched, ``seen`` the sighting ids they showed; ``error`` keeps a
    failure, except a refused connection once pages were fetched (the station stopped at the end).
    """

    def __init__(self, login_file: Path, period_s: float = 1.0, deadline_s: float = 300.0) -> None:
        super().__init__(daemon=True)
        self.login_file = login_file
        self.period_s = period_s
        self.deadline = time.monotonic() + deadline_s
        self.stop_event = threading.Event()
        self.pages = 0
        self.seen: set[str] = set()
        self.error: Exception | None = None

    def run(self) -> None:
        while not self.login_file.exists():
            if self.stop_event.wait(0.1) or time.monotonic() > self.deadline:
                return
        try:
            login = read_login(self.login_file)
            client = ReviewClient(login["url"], login["username"], login["password"])
            while not self.stop_event.is_set() and time.monotonic() < self.deadline:
                self.seen.update(client.queue_ids())
                self.pages += 1
                self.stop_event.wait(self.period_s)
        except (urllib.error.URLError, ConnectionError) as error:
            if not self.pages:
                self.error = error
        except Exception as error:  # noqa: BLE001 - reported to the test, which fails on it
            self.error = error

    def stop(self, timeout_s: float = 10.0) -> None:
        self.stop_event.set()
        self.join(timeout_s)

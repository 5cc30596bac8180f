"""Review page speed (issue 17): server time of the review grid with 10,000 individuals in the store.

Fills a SQLite file and a throwaway PostgreSQL cluster (:mod:`mission.station.pg_cluster`, where its
binaries are installed) with ``--count`` individuals (:mod:`tests.mission.station._many_individuals`), then
times the grid's first page and each filter and sort through Flask's test client (a logged-in reviewer; no
network, no browser): the p50 and p90 of ``--repeats`` requests each, in ms. Target: every one ≤ 300 ms.

    .venv/bin/python bench/station_pages.py [--count 10000] [--repeats 20] [--engines sqlite,postgresql]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from mission.station import auth, pg_cluster
from mission.station.store import StationStore
from mission.station.web import SESSION_COOKIE, create_app
from tests.mission.station._many_individuals import fill_many

logger = logging.getLogger(__name__)
TARGET_MS = 300.0
PAGES = {
    "first page": "/",
    "status all": "/?status=all",
    "species": "/?status=all&species=sp-007",
    "novelty new": "/?novelty=new",
    "confidence ≥ 0.9": "/?min_probability=0.9",
    "flight": "/?status=all&flight=flight-03",
    "drone": "/?drone=drone-2",
    "date range": "/?status=all&from=2026-06-10&to=2026-06-12",
    "sort time": "/?sort=time",
    "sort newest": "/?sort=newest",
    "sort confidence": "/?sort=confidence",
    "sort uncertainty": "/?sort=uncertainty",
    "sort species": "/?sort=species",
    "page 200 rows": "/?limit=200",
    "deep page (offset 5000)": "/?status=all&offset=5000",
    "all filters": "/?status=pending&novelty=known&min_probability=0.7&drone=drone-1&from=2026-06-05"
    "&to=2026-06-25&sort=confidence",
}


def time_pages(store: StationStore, repeats: int) -> dict[str, tuple[float, float, int]]:
    """(p50 ms, p90 ms, HTTP status) of each of :data:`PAGES`."""
    auth.add_user(store, "bench", "a long enough password")
    token, _ = auth.create_session(store, "bench")
    client = create_app(store).test_client()
    client.set_cookie(SESSION_COOKIE, token)
    out = {}
    for name, path in PAGES.items():
        client.get(path)  # warm: templates compiled, pages in the cache as a reviewer's second visit
        times, status = [], 0
        for _ in range(repeats):
            start = time.perf_counter()
            response = client.get(path)
            times.append((time.perf_counter() - start) * 1e3)
            status = response.status_code
        out[name] = (float(np.percentile(times, 50)), float(np.percentile(times, 90)), status)
    return out


def run(count: int = 10_000, repeats: int = 20, engines: tuple[str, ...] = ("sqlite", "postgresql")) -> dict:
    """The timings by engine (an engine that cannot run here is left out, with a log line saying why)."""
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for engine in engines:
            cluster = None
            if engine == "sqlite":
                location = str(Path(folder) / "station.db")
            else:
                reason = pg_cluster.unavailable_reason()
                if reason:
                    logger.warning("PostgreSQL left out: %s", reason)
                    continue
                cluster = pg_cluster.TemporaryPostgres.start()
                location = cluster.create_database("bench")
            try:
                with StationStore(location) as store:
                    start = time.perf_counter()
                    fill_many(store, count)
                    logger.info(
                        "%s: %d individuals stored in %.1f s", engine, count, time.perf_counter() - start
                    )
                    results[engine] = time_pages(store, repeats)
            finally:
                if cluster is not None:
                    cluster.stop()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--engines", default="sqlite,postgresql")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    results = run(args.count, args.repeats, tuple(args.engines.split(",")))
    for engine, pages in results.items():
        print(f"\n{engine}, {args.count} individuals, server time per request (ms, {args.repeats} requests)")
        print(f"{'page':<26} {'p50':>7} {'p90':>7}  HTTP")
        for name, (p50, p90, status) in pages.items():
            flag = "" if p90 <= TARGET_MS else f"  over {TARGET_MS:.0f} ms"
            print(f"{name:<26} {p50:7.1f} {p90:7.1f}  {status}{flag}")


if __name__ == "__main__":
    main()

"""Review effort (issue 17): the actions a reviewer needs to clear a station's review queue in a real browser.

Copies the station database (default: the ``make demo`` flight's, ``out/demo/station.db``), serves it
on loopback and clears the queue with headless Chromium through selenium the way the browser test does
(:mod:`tests.mission.station._review_flow`: new species first with ``n``, false detections with ``r``, the
rest with shift-A and ``a``), counting every click, key press and typed text, the login's included.

What each individual really is comes from the flight's ``report.json`` beside the database when there is
one (each sighting's nearest true specimen): within ``--near-m`` of a specimen it is that species (a species
the catalogue lacks is confirmed as new, one name per species), farther it is a false detection. Without a
report every possible new species is confirmed and every match assigned to the detector's guess.
``--synthetic`` clears the browser test's queue instead (50 sightings of 10 animals from 5 drones,
:mod:`tests.mission.station._review_queue`), against its truth.

    .venv/bin/python bench/review_effort.py [--db out/demo/station.db] [--report PATH] [--near-m 5]
    .venv/bin/python bench/review_effort.py --synthetic
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
from pathlib import Path

from mission.station import auth
from mission.station.service import Station
from tests.mission.station._review_flow import CountingBrowser, Plan, clear_queue, plans_from_truth
from tests.mission.station._review_queue import CATALOGUE, fill_queue
from tests.mission.station.test_station_web import _browser_or_skip

logger = logging.getLogger(__name__)
PASSWORD = "bench reviewer password"


def plans_from_report(report: dict, catalogue: dict[str, str], near_m: float) -> dict[str, Plan]:
    """The right decision for each sighting of a flight report (``catalogue``: name by species id)."""
    plans = {}
    for item in report["sightings"]["items"]:
        truth, distance = item.get("nearest_species"), item.get("nearest_distance_m")
        if truth is None or distance is None or distance > near_m:
            plans[item["sighting_id"]] = Plan("reject")
        elif truth in catalogue:
            plans[item["sighting_id"]] = Plan("assign", species_id=truth, search=catalogue[truth])
        else:
            name = f"{truth.split(':')[-1].capitalize()} sp. nov."
            plans[item["sighting_id"]] = Plan("confirm_new", scientific_name=name)
    return plans


def run(db: Path | None, report: Path | None = None, near_m: float = 5.0) -> dict:
    """Clear a copy of ``db``'s queue (None: the synthetic one); the actions, individuals and what they
    were decided as."""
    driver = _browser_or_skip()
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / "station.db"
        if db is not None:
            shutil.copy(db, copy)
        station = Station(copy, http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
        try:
            store = station.store
            auth.add_user(store, "bench", PASSWORD)
            plans = {}
            if db is None:
                plans = plans_from_truth(fill_queue(store), {i: name for i, name, _ in CATALOGUE})
            catalogue = {c["species_id"]: c["scientific_name"] for c in store.catalogue()}
            if db is not None and report is not None and report.exists():
                plans = plans_from_report(json.loads(report.read_text()), catalogue, near_m)
            pending = store.counts().get("pending", 0)
            browser = CountingBrowser(driver, "http://{}:{}".format(*station.http_address))
            actions = clear_queue(browser, "bench", PASSWORD, plans)
            decided = store.list_sightings(None, 1000)
            wrong = [
                s["sighting_id"] for s in decided
                if s["sighting_id"] in plans and _outcome(s) != _expected(plans[s["sighting_id"]])
            ]  # fmt: skip
            return {
                "actions": actions, "individuals": pending, "still_pending": store.counts().get("pending", 0),
                "by_status": {k: v for k, v in store.counts().items() if k in ("assigned", "confirmed_new",
                                                                               "rejected", "merged")},
                "truth_known": bool(plans), "decided_against_truth": wrong,
            }  # fmt: skip
        finally:
            driver.quit()
            station.stop()


def _outcome(s: dict) -> tuple:
    if s["status"] == "assigned":
        return ("assign", s["decided_species_id"])
    if s["status"] == "confirmed_new":
        return ("confirm_new", s["scientific_name"])
    return (s["status"].removesuffix("ed"), None)


def _expected(plan: Plan) -> tuple:
    return (plan.action, plan.species_id if plan.action == "assign" else plan.scientific_name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, default=Path("out/demo/station.db"))
    parser.add_argument("--report", type=Path, help="the flight's report.json (default: beside the database)")
    parser.add_argument(
        "--near-m", type=float, default=5.0, help="farther from every specimen: a false detection"
    )
    parser.add_argument(
        "--synthetic", action="store_true", help="the browser test's 50 sightings of 10 animals"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)  # the browser's parallel requests queue
    db = None if args.synthetic else args.db
    result = run(db, args.report or args.db.parent / "report.json", args.near_m)
    print(f"{db or 'synthetic queue'}: {result['individuals']} individuals cleared in {result['actions']} "
          f"actions ({result['still_pending']} still pending)")  # fmt: skip
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

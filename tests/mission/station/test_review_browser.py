"""The review-effort figure in a real browser: 50 sightings of 10 animals cleared in at most 20 actions."""

from __future__ import annotations

from mission.station import auth
from mission.station.service import Station
from tests.mission.station._review_flow import CountingBrowser, clear_queue, plans_from_truth
from tests.mission.station._review_queue import CATALOGUE, fill_queue
from tests.mission.station.test_station_web import PASSWORD, _browser_or_skip

MAX_ACTIONS = 20


def test_queue_of_50_sightings_cleared_in_20_actions(tmp_path):
    driver = _browser_or_skip()
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        store = station.store
        auth.add_user(store, "ana", PASSWORD)
        truth = fill_queue(store)
        assert store.counts() == {**store.counts(), "pending": 10, "merged": 40}, (
            "5 reports of each animal merged"
        )
        driver.set_page_load_timeout(30)
        browser = CountingBrowser(driver, "http://{}:{}".format(*station.http_address))
        plans = plans_from_truth(truth, {species_id: name for species_id, name, _ in CATALOGUE})
        actions = clear_queue(browser, "ana", PASSWORD, plans)
        for sighting_id, expected in truth.items():
            decided = store.get_sighting(sighting_id)
            assert decided["reviewed_by"] == "ana", sighting_id
            if expected.action == "reject":
                assert decided["status"] == "rejected"
            elif expected.action == "confirm_new":
                assert (decided["status"], decided["scientific_name"]) == (
                    "confirmed_new",
                    expected.scientific_name,
                )
            else:
                assert (decided["status"], decided["decided_species_id"]) == ("assigned", expected.species_id)
        assert not store.list_sightings("pending"), "every individual decided"
        assert actions <= MAX_ACTIONS, f"{actions} actions"
    finally:
        driver.quit()
        station.stop()

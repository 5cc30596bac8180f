"""The review-effort figure in a real browser: 50 sightings of 10 animals cleared in at most 20 actions."""

from __future__ import annotations

from mission.station import auth, web_review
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


def test_map_both_ways_zoom_search_and_help_in_the_browser(tmp_path, monkeypatch):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver = _browser_or_skip()
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        auth.add_user(station.store, "ana", PASSWORD)
        truth = fill_queue(station.store)
        driver.set_page_load_timeout(30)
        driver.set_window_size(1400, 1000)
        browser = CountingBrowser(driver, "http://{}:{}".format(*station.http_address))
        driver.get(browser.base + "/")
        browser.type("#username", "ana")
        browser.type("#password", PASSWORD)
        body = browser.find("body")
        browser.click("#login")
        browser.loaded(body)
        # The grid's cursor (and a hovered card) highlights its point on the map.
        first, second = (c.get_attribute("data-id") for c in browser.all("#queue article.sighting")[:2])
        assert "hot" in browser.find(f"#pt-{first}").get_attribute("class")
        browser.key("j")
        assert "hot" in browser.find(f"#pt-{second}").get_attribute("class")
        assert "hot" not in browser.find(f"#pt-{first}").get_attribute("class")
        browser.key("?")
        assert browser.find("#help").is_displayed()
        # A point opens its individual.
        target = next(i for i, t in truth.items() if t.species_id == "sp-wolf")
        body = browser.find("body")
        browser.click(f"#pt-{target}")
        browser.loaded(body)
        assert driver.current_url.endswith(f"/sightings/{target}")
        # The photo zooms under the wheel and resets on 0, its box zooming with it.
        viewer = browser.find("#viewer")
        box_width = "return document.getElementById('photo-box').getBoundingClientRect().width"
        box_before = driver.execute_script(box_width)
        ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(viewer), 0, -200).perform()
        scale = float(viewer.get_attribute("data-scale"))
        assert scale > 1 and driver.execute_script(box_width) > 1.1 * box_before
        browser.key("0")
        assert float(viewer.get_attribute("data-scale")) == 1
        # A catalogue too large to send with the page is searched on the station as one types.
        monkeypatch.setattr(web_review, "EMBEDDED_CATALOGUE_MAX", 0)
        driver.refresh()
        assert browser.find(".picker").get_attribute("data-search") == "/api/species"
        browser.click("#species-search")
        browser.type("#species-search", "grey wo")
        suggestion = '#species-suggestions [data-species-id="sp-wolf"]'
        WebDriverWait(driver, 10).until(lambda d: d.find_elements(By.CSS_SELECTOR, suggestion))
        browser.click(suggestion)
        assert browser.find("#species").get_attribute("value") == "sp-wolf"
        assert driver.find_elements(By.CSS_SELECTOR, "#map .pt.current")
    finally:
        driver.quit()
        station.stop()

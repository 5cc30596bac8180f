"""Review web page: login wall on every route, CSRF, decisions with their author, and a real browser."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from mission.link.packet import DataChunk
from mission.station import auth
from mission.station.store import StationStore
from mission.station.web import create_app
from tests.mission.link.fixtures import make_sighting
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL

PASSWORD = "a long enough password"


def ingest(store: StationStore, sightings) -> None:
    chunks = [DataChunk(s.sighting_id, i, len(p), 0, p) for s in sightings for i, p in enumerate(s.parts())]
    store.add_chunks(chunks)


@pytest.fixture()
def station(station_db):  # noqa: F811 - every test using it runs on SQLite and on PostgreSQL
    store = StationStore(station_db)
    auth.add_user(store, "ana", PASSWORD)
    store.add_species("sp-1", "Gentiana lutea", "great yellow gentian")
    rng = np.random.default_rng(5)
    sightings = [make_sighting(rng, i, novel=i < 2) for i in range(4)]
    ingest(store, sightings)
    yield store, sightings
    store.close()


def login(client) -> str:
    page = client.get("/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    response = client.post("/login", data={"username": "ana", "password": PASSWORD, "csrf_token": token})
    assert response.status_code == 303
    home = client.get("/").get_data(as_text=True)
    return re.search(r'name="csrf_token" value="([^"]+)"', home).group(1)


def test_every_route_but_login_needs_credentials(station):
    store, sightings = station
    app = create_app(store)
    client = app.test_client()
    sid = sightings[0].sighting_id
    paths = []
    for rule in app.url_map.iter_rules():
        if rule.endpoint in ("static",) or rule.rule == "/login":
            continue
        path = rule.rule.replace("<sighting_id>", sid).replace("<int:part_index>", "1")
        for method in rule.methods - {"HEAD", "OPTIONS"}:
            paths.append((method, path))
    paths += [("GET", "/no/such/page"), ("GET", "/api/whatever")]
    assert len(paths) >= 12
    for method, path in paths:
        for cookie in (None, "forged-token"):
            if cookie:
                client.set_cookie("sylvan_session", cookie)
            else:
                client.delete_cookie("sylvan_session")
            response = client.open(path, method=method)
            if path.startswith(("/api/", "/images/", "/export/")):
                assert response.status_code == 401, (method, path)
            else:
                assert response.status_code in (302, 303) and response.location.endswith("/login"), (
                    method,
                    path,
                )
    assert store.list_sightings("pending", 100) and all(
        s["status"] == "pending" for s in store.list_sightings(None, 100)
    ), "no unauthenticated POST changed anything"


def test_login_wrong_password_and_csrf(station):
    store, _ = station
    client = create_app(store).test_client()
    page = client.get("/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    assert (
        client.post("/login", data={"username": "ana", "password": "nope", "csrf_token": token}).status_code
        == 401
    )
    assert client.post("/login", data={"username": "ana", "password": PASSWORD}).status_code == 403
    assert client.get("/api/counts").status_code == 401


def test_review_actions_store_who_decided_and_update_catalogue(station):
    store, sightings = station
    client = create_app(store).test_client()
    csrf = login(client)
    queue = client.get("/").get_data(as_text=True)
    assert all(s.sighting_id in queue for s in sightings) and "<svg" in queue
    detail = client.get(f"/sightings/{sightings[0].sighting_id}").get_data(as_text=True)
    assert f"/images/{sightings[0].sighting_id}/1" in detail and 'id="map"' in detail
    image = client.get(f"/images/{sightings[0].sighting_id}/1")
    assert image.mimetype == "image/jpeg" and image.data == sightings[0].thumbnail_jpeg
    # Without the CSRF token nothing happens.
    url = f"/sightings/{sightings[0].sighting_id}/decision"
    assert client.post(url, data={"action": "reject"}).status_code == 403
    assert (
        client.post(
            f"/api/sightings/{sightings[0].sighting_id}/decision", json={"action": "reject"}
        ).status_code
        == 403
    )
    assert store.get_sighting(sightings[0].sighting_id)["status"] == "pending"
    # Confirm as new species (form), assign (JSON API), reject with a note.
    form = {"action": "confirm_new", "scientific_name": "Gentiana sp. nov. A", "note": "<b>white</b> corolla",
            "csrf_token": csrf}  # fmt: skip
    assert client.post(url, data=form).status_code == 303
    api = client.post(f"/api/sightings/{sightings[1].sighting_id}/decision", headers={"X-CSRF-Token": csrf},
                      json={"action": "assign", "species_id": "sp-1", "note": "known"})  # fmt: skip
    assert api.status_code == 200 and api.json["status"] == "assigned"
    bad = client.post(f"/api/sightings/{sightings[2].sighting_id}/decision", headers={"X-CSRF-Token": csrf},
                      json={"action": "assign", "species_id": "sp-unknown"})  # fmt: skip
    assert bad.status_code == 400 and "unknown" in bad.json["error"]
    client.post(f"/sightings/{sightings[2].sighting_id}/decision",
                data={"action": "reject", "note": "blurred", "csrf_token": csrf})  # fmt: skip
    first = store.get_sighting(sightings[0].sighting_id)
    assert first["status"] == "confirmed_new" and first["reviewed_by"] == "ana"
    assert (
        first["decisions"][-1]["username"] == "ana"
        and first["decisions"][-1]["note"] == "<b>white</b> corolla"
    )
    names = {c["scientific_name"]: c for c in store.catalogue()}
    assert names["Gentiana sp. nov. A"]["source"] == f"sighting:{sightings[0].sighting_id}"
    assert client.get("/api/catalogue").json == store.catalogue(), "the next flight can fetch the catalogue"
    assert store.get_sighting(sightings[1].sighting_id)["scientific_name"] == "Gentiana lutea"
    assert store.get_sighting(sightings[2].sighting_id)["status"] == "rejected"
    # Notes are escaped in the page.
    assert "<b>white</b>" not in client.get(f"/sightings/{sightings[0].sighting_id}").get_data(as_text=True)
    pending = client.get("/api/sightings").json
    assert [s["sighting_id"] for s in pending] == [sightings[3].sighting_id]
    # Logging out invalidates the session on the server.
    assert client.post("/logout", data={"csrf_token": csrf}).status_code == 303
    assert client.get("/api/counts").status_code == 401


# -- real browser --------------------------------------------------------------------------------------
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def _browser_or_skip():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (PyPI)")
    if missing:
        message = (
            f"headless browser test needs {', '.join(missing)} (apt-get install chromium chromium-driver)"
        )
        if os.environ.get("SYLVAN_REQUIRE_BROWSER") == "1":
            pytest.fail(message + " and SYLVAN_REQUIRE_BROWSER=1")
        pytest.skip(message)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-dev-shm-usage",
    ]
    for flag in flags:  # fmt: skip
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _click_and_load(driver, element, url: str, timeout_s: float = 10.0) -> None:
    """Click and wait until the browser shows ``url`` and has finished loading it.

    A click returns as soon as the event is sent, so reading the page straight after it can read the
    old page (or none): CI once found no rows right after the login click.
    """
    from selenium.webdriver.support.ui import WebDriverWait

    element.click()
    WebDriverWait(driver, timeout_s).until(
        lambda d: d.current_url == url and d.execute_script("return document.readyState") == "complete"
    )


def test_review_in_headless_browser(tmp_path):
    from selenium.webdriver.common.by import By

    from mission.station.service import Station

    driver = _browser_or_skip()
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        auth.add_user(station.store, "ana", PASSWORD)
        rng = np.random.default_rng(6)
        sightings = [make_sighting(rng, i, novel=True) for i in range(3)]
        ingest(station.store, sightings)
        base = "http://{}:{}".format(*station.http_address)
        driver.set_page_load_timeout(30)
        driver.get(base + "/")
        assert driver.current_url.endswith("/login")
        driver.find_element(By.ID, "username").send_keys("ana")
        driver.find_element(By.ID, "password").send_keys(PASSWORD)
        _click_and_load(driver, driver.find_element(By.ID, "login"), base + "/")
        rows = driver.find_elements(By.CSS_SELECTOR, "article.sighting")
        assert sorted(r.get_attribute("data-id") for r in rows) == sorted(s.sighting_id for s in sightings)
        target = sightings[1].sighting_id
        link = driver.find_element(By.CSS_SELECTOR, f'article[data-id="{target}"] a.open')
        _click_and_load(driver, link, f"{base}/sightings/{target}")
        assert target in driver.find_element(By.ID, "title").text
        images = driver.find_elements(By.CSS_SELECTOR, "img.burst")
        assert len(images) == 2 and all(
            driver.execute_script("return arguments[0].naturalWidth", i) > 0 for i in images
        )
        assert driver.find_elements(By.CSS_SELECTOR, "#map circle.pt")
        driver.find_element(By.ID, "action-confirm").click()
        driver.find_element(By.ID, "scientific-name").send_keys("Saxifraga sp. nov. B")
        driver.find_element(By.ID, "note").send_keys("seen by browser test")
        # The station stores the decision before it redirects to the queue, so it is there once "/" is.
        _click_and_load(driver, driver.find_element(By.ID, "submit-decision"), base + "/")
        assert station.store.get_sighting(target)["reviewed_by"] == "ana"
        # The queue the browser was sent back to holds the two still pending, not the decided one.
        pending = sorted(
            r.get_attribute("data-id") for r in driver.find_elements(By.CSS_SELECTOR, "article.sighting")
        )
        assert pending == sorted(s.sighting_id for s in sightings if s.sighting_id != target)
        # The export as the logged-in browser gets it (a CSV link downloads, so fetch it in the page).
        text = driver.execute_async_script(
            "const done = arguments[0]; fetch('/export/occurrences.csv').then(r => r.text()).then(done);"
        )
        line = next(row for row in text.splitlines() if target in row)
        assert "HumanObservation" in line and "Saxifraga sp. nov. B" in line
    finally:
        driver.quit()
        station.stop()

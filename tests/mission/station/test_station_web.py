"""Review web page: login wall on every route, CSRF, decisions with their author, and a real browser."""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from mission.link.packet import DataChunk
from mission.station import auth
from mission.station.store import StationStore
from mission.station.web import create_app
from tests.mission.link.fixtures import make_sighting
from tests.mission.station._review_queue import fill_queue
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


def login(client, username: str = "ana") -> str:
    page = client.get("/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    response = client.post("/login", data={"username": username, "password": PASSWORD, "csrf_token": token})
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
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.support.ui import WebDriverWait

    element.click()
    # Mid-navigation chromedriver may answer the script with an error ("unhandled inspector error"): not yet.
    WebDriverWait(driver, timeout_s, ignored_exceptions=(WebDriverException,)).until(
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


# -- the review grid ---------------------------------------------------------------------------------------
@pytest.fixture()
def queue_station(station_db):  # noqa: F811 - on SQLite and on PostgreSQL
    store = StationStore(station_db)
    auth.add_user(store, "ana", PASSWORD)
    truth = fill_queue(store)
    yield store, truth
    store.close()


def card_ids(page: str) -> list[str]:
    return re.findall(r'<article class="sighting" data-id="([0-9a-f-]{36})"', page)


def test_grid_shows_individuals_by_name_with_probability_in_words(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    login(client)
    page = client.get("/").get_data(as_text=True)
    assert sorted(card_ids(page)) == sorted(truth), "one card per individual, merged reports on its page"
    assert 'id="queue"' in page and "4 more reports merged" in page
    names = re.findall(r'<div class="name">(.*?)</div>', page)
    assert "Sciurus vulgaris (red squirrel)" in names and not any("sp-" in name for name in names)
    assert page.count('<div class="name flag">Possible new species</div>') == 2
    assert re.search(r"(very likely|likely|possible) \(\d+ %\)", page) and "unsure (45 %)" in page
    assert not re.search(r"\d\d:\d\d:\d\d\.\d", page), "times without fractions of a second"
    # Novel first (the default order), then by time.
    assert [truth[i].novel for i in card_ids(page)][:2] == [True, True]
    # The map: a point per individual, linked to it, and a legend of species names.
    for sighting_id in truth:
        assert f'id="pt-{sighting_id}"' in page and f'href="/sightings/{sighting_id}" class="pt-link"' in page
    legend = re.search(r'<ul id="legend">(.*?)</ul>', page, re.S).group(1)
    assert "Capra ibex (Alpine ibex)" in legend and "possible new species" in legend
    # Every card is of drone 1's flight (the survivors): its survey area and track are the base layer.
    assert '<polygon class="area" points="' in page and '<polyline class="track" points="' in page
    assert "flight track" in legend and "survey area" in legend
    assert page.count('class="box" style="left:30.00%;top:25.00%;width:40.00%;height:55.00%"') == 10


# One queue per engine for every filter: the queue is read only, and building it is most of the time.
GRID_FILTERS = [
    ("novelty=new", lambda t: t.novel),
    ("novelty=known", lambda t: not t.novel),
    ("species=sp-squirrel", lambda t: t.guess == "sp-squirrel"),
    ("min_probability=0.7", lambda t: t.action != "reject"),
    ("drone=drone-1", lambda t: True),
    ("drone=drone-2", lambda t: False),  # drone 2's reports were merged into drone 1's
    ("status=assigned", lambda t: False),
    ("from=2026-09-21&to=2026-09-21", lambda t: True),
    ("from=2026-09-22", lambda t: False),
]


def test_grid_filters(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    login(client)
    for query, expected in GRID_FILTERS:
        page = client.get(f"/?{query}").get_data(as_text=True)
        assert sorted(card_ids(page)) == sorted(i for i, t in truth.items() if expected(t)), query


def test_grid_sorts_and_pages(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    login(client)
    probability = {i: store.get_sighting(i)["scores"]["species_probability"] for i in truth}
    ranked = card_ids(client.get("/?sort=confidence").get_data(as_text=True))
    assert ranked == sorted(truth, key=lambda i: -probability[i])
    assert card_ids(client.get("/?sort=uncertainty").get_data(as_text=True)) == ranked[::-1]
    by_time = card_ids(client.get("/?sort=time").get_data(as_text=True))
    assert card_ids(client.get("/?sort=newest").get_data(as_text=True)) == by_time[::-1]
    pages = [client.get(f"/?sort=time&limit=4&offset={o}").get_data(as_text=True) for o in (0, 4, 8)]
    assert [i for p in pages for i in card_ids(p)] == by_time
    assert 'id="next"' in pages[0] and 'id="prev"' not in pages[0] and 'id="next"' not in pages[2]
    assert '<span id="total">10</span>' in pages[1]
    for bad in ("sort=nope", "limit=x", "from=yesterday", "status=gone", "novelty=maybe"):
        assert client.get(f"/?{bad}").status_code == 400, bad


def test_assigning_each_to_its_guess_is_all_or_nothing(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    csrf = login(client)
    known = [i for i, t in truth.items() if t.action == "assign" and t.species_id == t.guess]
    assert len({truth[i].guess for i in known}) >= 2, "the queue has two guessed species"
    # Another reviewer decides the last one first: the page that showed it undecided is stale.
    last = max(known, key=lambda i: truth[i].guess)
    store.decide(last, "reject", "bo")
    form = {"id": known, "action": "assign_guess", "csrf_token": csrf}
    assert client.post("/decisions", data=form).status_code == 409
    assert {store.get_sighting(i)["status"] for i in known if i != last} == {"pending"}, "nothing saved"


def test_bulk_decisions(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    csrf = login(client)
    known = [i for i, t in truth.items() if t.action == "assign" and t.species_id == t.guess]
    novel = [i for i, t in truth.items() if t.novel]
    form = {"id": known, "action": "assign_guess", "back": "novelty=known"}
    assert client.post("/decisions", data=form).status_code == 403, "CSRF token needed"
    response = client.post("/decisions", data={**form, "csrf_token": csrf})
    assert response.status_code == 303 and response.location.endswith("/?novelty=known")
    for sighting_id in known:
        decided = store.get_sighting(sighting_id)
        assert (decided["status"], decided["decided_species_id"]) == ("assigned", truth[sighting_id].guess)
    # Two reports of one new species: one catalogue species, both individuals on it.
    form = {
        "id": novel,
        "action": "confirm_new",
        "scientific_name": "Saxifraga sp. nov. A",
        "csrf_token": csrf,
    }
    assert client.post("/decisions", data=form).status_code == 303
    species = {store.get_sighting(i)["decided_species_id"] for i in novel}
    assert (
        len(species) == 1
        and [c["scientific_name"] for c in store.catalogue()].count("Saxifraga sp. nov. A") == 1
    )
    rest = [i for i in truth if i not in known + novel]
    wolf = {"id": rest, "action": "assign", "species_id": "sp-wolf", "csrf_token": csrf}
    assert client.post("/decisions", data=wolf).status_code == 303
    assert {store.get_sighting(i)["decided_species_id"] for i in rest} == {"sp-wolf"}
    assert not store.list_sightings("pending")
    # A stale page (it showed them undecided) overwrites nothing: 409, saying what the decision is now.
    stale = client.post("/decisions", data={"id": rest, "action": "reject", "csrf_token": csrf})
    assert stale.status_code == 409 and b"changed since you saw it" in stale.data
    assert {store.get_sighting(i)["status"] for i in rest} == {"assigned"}
    seen = {f"seen-{i}": store.get_sighting(i)["decision_id"] for i in rest}
    change = {"id": rest, "reason": "a second look", "csrf_token": csrf, **seen}
    bad = client.post("/decisions", data={**change, "action": "assign", "species_id": "nope"})
    assert bad.status_code == 400 and b"unknown" in bad.data
    assert client.post("/decisions", data={**change, "action": "reject"}).status_code == 303
    assert {store.get_sighting(i)["status"] for i in rest} == {"rejected"}
    # A second reviewer validates ana's decisions from the grid.
    auth.add_user(store, "ben", PASSWORD)
    other = create_app(store).test_client()
    other_csrf = login(other, "ben")
    page = other.get("/?status=assigned").get_data(as_text=True)
    assert 'id="bulk-validate"' in page
    seen = {f"seen-{i}": store.get_sighting(i)["decision_id"] for i in known}
    form = {"id": known, "action": "validate", "csrf_token": other_csrf, "back": "status=assigned", **seen}
    assert other.post("/decisions", data=form).status_code == 303
    assert {store.get_sighting(i)["validated_by"] for i in known} == {"ben"}
    assert other.get("/?status=assigned").get_data(as_text=True).count("validated by ben") == len(known)
    assert client.post("/decisions", data={"action": "reject", "csrf_token": csrf}).status_code == 400


def test_individual_page_has_zoomable_photo_species_search_and_history(queue_station):
    store, truth = queue_station
    client = create_app(store).test_client()
    csrf = login(client)
    wolf = next(i for i, t in truth.items() if t.species_id == "sp-wolf")
    page = client.get(f"/sightings/{wolf}").get_data(as_text=True)
    assert 'id="viewer"' in page and 'id="photo"' in page and "/static/detail.js" in page
    assert page.count('class="member"') == 4, "the merged reports one click away"
    assert 'id="photo-box" class="box" style="left:30.00%;top:25.00%;width:40.00%;height:55.00%"' in page
    assert f'class="pt current" id="pt-{wolf}"' in page and '<polyline class="track"' in page
    # The detector's guess preselected, the catalogue searchable by name.
    assert 'id="species-search" class="species-search" value="Vulpes vulpes (red fox)"' in page
    assert re.search(r'name="species_id" id="species"\s+value="sp-fox"', page)
    assert "Canis lupus" in page and "grey wolf" in page
    form = {"action": "assign", "species_id": "sp-wolf", "csrf_token": csrf, "note": "<i>howl</i>"}
    client.post(f"/sightings/{wolf}/decision", data=form)
    page = client.get(f"/sightings/{wolf}").get_data(as_text=True)
    history = re.search(r'<ol id="decisions">(.*?)</ol>', page, re.S).group(1)
    assert "ana" in history and "Canis lupus" in history and "&lt;i&gt;howl&lt;/i&gt;" in history


def test_static_assets_are_the_stations_own():
    root = Path(__file__).parents[3] / "mission" / "station"
    text = "".join(p.read_text() for p in [*root.glob("templates/*.html"), *root.glob("static/*")])
    # (an SVG's namespace is a name, not a fetch)
    assert not re.search(r"https?://(?!www\.w3\.org/)", text), (
        "no CDN or tile server: the station works offline"
    )
    assert "<script>" not in text and " on" + "click=" not in text, (
        "no inline script (CSP default-src 'self')"
    )


def test_first_page_of_10000_individuals_in_300_ms(tmp_path):
    from tests.mission.station._many_individuals import fill_many

    with StationStore(tmp_path / "station.db") as store:
        fill_many(store, 10_000)
        auth.add_user(store, "ana", PASSWORD)
        client = create_app(store).test_client()
        login(client)
        times = []
        for _ in range(7):
            start = time.perf_counter()
            assert client.get("/").status_code == 200
            times.append(time.perf_counter() - start)
        assert float(np.median(times)) <= 0.3, times


def test_the_login_page_is_styled_without_a_session(station):
    store, _ = station
    client = create_app(store).test_client()
    page = client.get("/login").get_data(as_text=True)
    sheet = re.search(r'<link rel="stylesheet" href="([^"]+)"', page).group(1)
    response = client.get(sheet)
    assert response.status_code == 200 and b"{" in response.data  # the station's CSS, no session needed
    css = Path(__file__).parents[3] / "mission" / "station" / "static" / "station.css"
    assert response.mimetype == "text/css" and response.data == css.read_bytes()
    assert client.get("/api/sightings").status_code == 401  # the data still is not

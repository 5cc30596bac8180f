"""Catalogue management on the station: admins add and name species and add reference photos, reviewers
only read and search; a name with quotes and commas survives every path (form, page, JSON, search, a
decision, the drones' catalogue link, the CSV export); on SQLite and on PostgreSQL."""

from __future__ import annotations

import csv
import html
import io
import re

import cv2
import numpy as np
import pytest
from markupsafe import escape

from mission.link import catalogue_sync
from mission.station import auth
from mission.station.catalogue_store import MAX_PHOTO_BYTES
from mission.station.exports import build_csv
from mission.station.store import ReviewError, StationStore
from mission.station.web import create_app
from tests.mission.link.fixtures import small_jpeg
from tests.mission.station._records import MODEL, send, sighting, unit
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL
from tests.mission.station.test_station_web import PASSWORD

AWKWARD = "Carex \"nova\", sp. A, 'Sylvan' <b>&</b>"


@pytest.fixture()
def station(station_db):  # noqa: F811 - every test using it runs on SQLite and on PostgreSQL
    store = StationStore(station_db)
    for username in ("ana", "root"):
        auth.add_user(store, username, PASSWORD)
    store.conn.execute("UPDATE users SET role='admin' WHERE username='root'")
    store.add_species("sp-1", "Gentiana lutea", "great yellow gentian")
    yield store
    store.close()


def login(client, username: str) -> str:
    form = client.get("/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" value="([^"]+)"', form).group(1)
    answer = client.post("/login", data={"username": username, "password": PASSWORD, "csrf_token": token})
    assert answer.status_code == 303
    page = client.get("/catalogue").get_data(as_text=True)
    return re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)


def noise_jpeg(rng: np.random.Generator, size_px: int) -> bytes:
    """A JPEG of random pixels (hard to compress: about 1 byte per pixel at quality 95)."""
    ok, buffer = cv2.imencode(".jpg", rng.integers(0, 256, (size_px, size_px, 3), np.uint8),
                              [cv2.IMWRITE_JPEG_QUALITY, 95])  # fmt: skip
    assert ok
    return buffer.tobytes()


def test_a_reviewer_reads_the_catalogue_but_only_an_admin_edits_it(station):
    store = station
    rng = np.random.default_rng(31)
    reviewer = create_app(store).test_client()
    csrf = login(reviewer, "ana")
    listing = reviewer.get("/catalogue").get_data(as_text=True)
    assert "Gentiana lutea" in listing and 'id="add-species"' not in listing
    assert 'id="edit-species"' not in reviewer.get("/catalogue/sp-1").get_data(as_text=True)
    revision = store.catalogue_revision()
    refused = [
        reviewer.post("/catalogue", data={"scientific_name": "Abies alba", "csrf_token": csrf}),
        reviewer.post("/catalogue/sp-1", data={"scientific_name": "Gentiana x", "csrf_token": csrf}),
        reviewer.post(
            "/catalogue/sp-1/photos",
            data={"photo": (io.BytesIO(small_jpeg(rng)), "a.jpg"), "csrf_token": csrf},
        ),  # fmt: skip
        reviewer.post("/api/species", json={"scientific_name": "Abies alba"}, headers={"X-CSRF-Token": csrf}),
        reviewer.post("/api/species/sp-1", json={"scientific_name": "G. x"}, headers={"X-CSRF-Token": csrf}),
    ]
    assert [r.status_code for r in refused] == [403] * 5
    assert store.catalogue_revision() == revision and store.species("sp-1")["photos"] == []
    assert [c["scientific_name"] for c in store.catalogue()] == ["Gentiana lutea"]

    admin = create_app(store).test_client()
    csrf = login(admin, "root")
    assert 'id="add-species"' in admin.get("/catalogue").get_data(as_text=True)
    added = admin.post("/catalogue", data={"scientific_name": "Abies  alba", "vernacular_name": "silver fir",
                                           "csrf_token": csrf})  # fmt: skip
    assert added.status_code == 303 and added.location.endswith("/catalogue/station:abies-alba")
    fir = store.species("station:abies-alba")
    assert (fir["scientific_name"], fir["vernacular_name"], fir["added_by"]) == (
        "Abies alba",
        "silver fir",
        "root",
    )
    assert store.catalogue_revision() == revision + 1, "the drones get the new species"
    taken = admin.post("/catalogue", data={"scientific_name": "abies ALBA", "csrf_token": csrf})
    assert taken.status_code == 400 and "already" in taken.get_data(as_text=True)
    bad_id = admin.post("/api/species", json={"scientific_name": "Picea abies", "species_id": "a b/c"},
                        headers={"X-CSRF-Token": csrf})  # fmt: skip
    assert bad_id.status_code == 400
    spruce = admin.post("/api/species", json={"scientific_name": "Picea abies", "species_id": "sp-2"},
                        headers={"X-CSRF-Token": csrf})  # fmt: skip
    assert spruce.status_code == 201 and spruce.json["species_id"] == "sp-2"
    names = {"scientific_name": "Gentiana punctata", "vernacular_name": "spotted gentian", "csrf_token": csrf}
    renamed = admin.post("/catalogue/sp-1", data=names)
    assert renamed.status_code == 303
    [change] = store.catalogue_changes(revision + 2, MODEL)
    assert (change.species_id, change.scientific_name, change.vernacular_name) == (
        "sp-1", "Gentiana punctata", "spotted gentian"
    )  # fmt: skip
    assert store.species("sp-1")["edited_by"] == "root"
    assert (
        admin.post("/catalogue/no-such", data={"scientific_name": "X y", "csrf_token": csrf}).status_code
        == 404
    )
    empty = admin.post("/api/species/sp-1", json={"scientific_name": " "}, headers={"X-CSRF-Token": csrf})
    assert empty.status_code == 400 and store.species("sp-1")["scientific_name"] == "Gentiana punctata"


def test_reference_photos_are_checked_jpegs_within_the_cap(station):
    store = station
    rng = np.random.default_rng(32)
    admin = create_app(store).test_client()
    csrf = login(admin, "root")
    big = noise_jpeg(rng, 400)
    assert 64 * 1024 < len(big) < MAX_PHOTO_BYTES, "over the app's 64 KiB cap, within the photo cap"

    def upload(data: bytes, licence: str = "CC-BY-4.0"):
        form = {"photo": (io.BytesIO(data), "photo.jpg"), "licence": licence, "csrf_token": csrf}
        return admin.post("/catalogue/sp-1/photos", content_type="multipart/form-data", data=form)

    assert upload(big).status_code == 303
    assert upload(small_jpeg(rng), "").status_code == 303
    assert upload(b"GIF89a not a jpeg").status_code == 400
    assert upload(b"\xff\xd8\xff" + bytes(2000)).status_code == 400, "a JPEG header alone is not a photo"
    assert upload(b"\xff\xd8\xff" + bytes(MAX_PHOTO_BYTES)).status_code == 400, "over the photo cap"
    assert upload(bytes(MAX_PHOTO_BYTES + 128 * 1024)).status_code == 413, "over the request cap"
    photos = store.species("sp-1")["photos"]
    assert [(p["licence"], p["added_by"]) for p in photos] == [("CC-BY-4.0", "root"), (None, "root")]
    served = admin.get(f"/catalogue/photos/{photos[0]['id']}")
    assert served.status_code == 200 and served.mimetype == "image/jpeg" and served.data == big
    assert admin.get("/catalogue/photos/999999").status_code == 404
    page = admin.get("/catalogue/sp-1").get_data(as_text=True)
    assert f"/catalogue/photos/{photos[1]['id']}" in page and "CC-BY-4.0" in page
    # Elsewhere the app's cap holds.
    assert (
        admin.post("/catalogue", data={"scientific_name": "x" * 70000, "csrf_token": csrf}).status_code == 413
    )
    with pytest.raises(ReviewError, match="no catalogue species"):
        store.add_species_photo("sp-404", big, "root")


def test_search_finds_by_any_name_best_matches_first(station):
    store = station
    for species_id, name, vernacular in (
        ("shared:squirrel", "Sciurus vulgaris", "red squirrel"), ("fox", "Vulpes vulpes", "red fox"),
        ("fir", "Abies alba", "silver fir"), ("tit", "Parus major", "great tit"),
        ("umlaut", "Ölandia fictiva", "Öland weed"),
    ):  # fmt: skip
        store.add_species(species_id, name, vernacular)

    def ids(query: str, limit: int = 20) -> list[str]:
        return [s["species_id"] for s in store.search_species(query, limit)]

    assert ids("vul") == ["fox", "shared:squirrel"], "a name's start before a word's start"
    assert ids("RED") == ["shared:squirrel", "fox"], "vernacular names, then by scientific name"
    assert ids("squirrel") == ["shared:squirrel"] and ids("shared") == ["shared:squirrel"]
    assert ids("fir") == ["fir"] and ids("ajor") == ["tit"] and ids("öLAND") == ["umlaut"]
    assert ids("nothing like it") == []
    assert ids("", 3) == ["fir", "sp-1", "tit"], "an empty query lists by scientific name"
    reviewer = create_app(store).test_client()
    login(reviewer, "ana")
    found = reviewer.get("/api/species", query_string={"q": "red", "limit": "1"})
    assert found.status_code == 200 and [s["species_id"] for s in found.json] == ["shared:squirrel"]
    assert found.json[0]["vernacular_name"] == "red squirrel" and found.json[0]["provisional"] is False
    assert reviewer.get("/api/species", query_string={"limit": "many"}).status_code == 400
    listing = reviewer.get("/catalogue", query_string={"q": "fir"}).get_data(as_text=True)
    assert "Abies alba" in listing and "Vulpes" not in listing


def test_a_name_with_quotes_and_commas_round_trips_everywhere(station):
    store = station
    rng = np.random.default_rng(33)
    novel = sighting(rng, species_id=None, embedding=unit(1, 2))
    send(store, novel)
    admin = create_app(store).test_client()
    csrf = login(admin, "root")
    form = {"scientific_name": AWKWARD, "vernacular_name": 'a "sedge", wet', "species_id": "carex",
            "csrf_token": csrf}  # fmt: skip
    assert admin.post("/catalogue", data=form).status_code == 303
    assert store.species("carex")["scientific_name"] == AWKWARD
    page = admin.get("/catalogue/carex").get_data(as_text=True)
    assert "<b>&</b>" not in page and str(escape(AWKWARD)) in page, "escaped on the page"
    assert html.unescape(re.search(r'id="scientific-name"[^>]*value="([^"]*)"', page).group(1)) == AWKWARD
    assert admin.get("/api/species/carex").json["scientific_name"] == AWKWARD
    assert admin.get("/api/species", query_string={"q": '"nova", sp'}).json[0]["scientific_name"] == AWKWARD
    api = admin.post(f"/api/sightings/{novel.sighting_id}/decision", headers={"X-CSRF-Token": csrf},
                     json={"action": "assign", "species_id": "carex"})  # fmt: skip
    assert api.status_code == 200 and api.json["scientific_name"] == AWKWARD
    # To the drones over the catalogue link's wire format.
    [change] = [c for c in store.catalogue_changes(0, MODEL) if c.species_id == "carex"]
    message = catalogue_sync.encode_message(0, change.revision, change.revision, MODEL,
                                            [catalogue_sync.encode_change(change, MODEL)])  # fmt: skip
    [received] = catalogue_sync.decode_message(message).changes
    assert (received.scientific_name, received.vernacular_name) == (AWKWARD, 'a "sedge", wet')
    rows = list(csv.DictReader(io.StringIO(build_csv(store))))
    assert [r["scientificName"] for r in rows] == [AWKWARD]
    # Renamed through the JSON API, with quotes and commas again.
    again = AWKWARD.replace("nova", "novissima")
    edited = admin.post("/api/species/carex", json={"scientific_name": again, "vernacular_name": None},
                        headers={"X-CSRF-Token": csrf})  # fmt: skip
    assert edited.status_code == 200 and edited.json["scientific_name"] == again
    assert edited.json["vernacular_name"] is None
    assert store.get_sighting(novel.sighting_id)["scientific_name"] == again
    assert [r["scientificName"] for r in csv.DictReader(io.StringIO(build_csv(store)))] == [again]

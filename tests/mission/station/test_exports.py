"""Exports read back by the real libraries: the Darwin Core Archive by python-dwca-reader, the Camtrap DP
package validated by frictionless (offline, against the Camtrap DP 1.0 constraints), the CSV by ``csv``;
formula injection neutralised in every one; bad input (nothing to publish, quotes and commas in a name, a
photo never stored, bad settings)."""

from __future__ import annotations

import csv
import io
import json
import math
import zipfile

import numpy as np
import pytest
from dwca.read import DwCAReader

from mapping.messages import NavState
from mission.onboard.flight_track import FlightTrack
from mission.station import auth
from mission.station.admin import run_export
from mission.station.cli import main as station_main
from mission.station.exports import (
    ExportError,
    ExportSettings,
    NothingToExportError,
    build_camtrap_dp,
    build_csv,
    build_dwca,
)
from mission.station.exports.records import FORMULA_TRIGGERS
from mission.station.store import StationStore
from mission.station.web import create_app
from tests.mission.link.fixtures import small_jpeg
from tests.mission.station._records import PLANE, send, sighting, unit, update
from tests.mission.station.camtrap_offline import validate_package
from tests.mission.station.test_station_postgres import station_db  # noqa: F401 - fixture: SQLite and PostgreSQL
from tests.mission.station.test_station_web import PASSWORD, login

DWC = "http://rs.tdwg.org/dwc/terms/"
DC = "http://purl.org/dc/terms/"
QUOTED_NAME = 'Gentiana "lutea", L.'
FORMULA = '=HYPERLINK("http://x","y")'
AREA_ENU_M = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]])
SETTINGS = ExportSettings(
    public_url="https://station.example.org",
    contact_name="Ana Sousa",
    contact_email="ana@example.org",
    organisation='Alpine Survey, "North"',
    title="Drone survey, Val Bavona 2026",
)


def _survey(store: StationStore, drone_id: str = "drone-1", note: str = 'seen twice, "clearly"') -> dict:
    """Six individuals: assigned, confirmed new, machine-named, unnamed novel, rejected, and one of another
    drone merged into the assigned one; a flight record (``s["flight"]``) holds the first three."""
    store.add_species("sp-1", QUOTED_NAME)
    store.add_species("sp-2", "Rupicapra rupicapra", "chamois")
    rng = np.random.default_rng(3)
    s = {
        "assigned": sighting(rng, drone_id, 0, 0, radius_m=3.2, burst=2, embedding=unit(1, 0)),
        "new": sighting(rng, drone_id, 40, 10, species_id=None, embedding=unit(0, 1)),
        "machine": sighting(rng, drone_id, -30, 20, radius_m=2.0, species_id="sp-2"),
        "novel": sighting(rng, drone_id, 400, -300, species_id=None),
        "rejected": sighting(rng, drone_id, 10, 60),
        "merged": sighting(rng, "drone-2", 0.5, 0, radius_m=3.0, embedding=unit(1, 0.05)),
    }
    send(store, *s.values())
    track = FlightTrack(PLANE, AREA_ENU_M, drone_id)
    track.add(NavState(t_ns=0, T_world_body=np.eye(4), velocity_world_mps=np.zeros(3)))
    flight = track.record(ended=True)
    send(store, flight)
    with store.transaction() as db:  # the individuals name their flight, as a drone's records do
        for key in ("assigned", "new", "machine"):
            db.execute(
                "UPDATE sightings SET flight_id=? WHERE sighting_id=?", (flight.flight_id, s[key].sighting_id)
            )
    s["flight"] = flight
    assert store.get_sighting(s["merged"].sighting_id)["merged_into"] == s["assigned"].sighting_id
    store.decide(s["assigned"].sighting_id, "assign", "ana", note, species_id="sp-1")
    store.decide(s["new"].sighting_id, "confirm_new", "bo", "", scientific_name="Saxifraga sp. nov. B")
    store.decide(s["rejected"].sighting_id, "reject", "ana", "a rock")
    return s


def _dwca(tmp_path, data: bytes):
    path = tmp_path / "dwca.zip"
    path.write_bytes(data)
    return DwCAReader(str(path))


def test_dwca_opens_in_dwca_reader_with_names_media_and_eml(station_db, tmp_path):  # noqa: F811
    with StationStore(station_db) as store:
        s = _survey(store)
        data = build_dwca(store, SETTINGS)
        radius = {k: store.get_sighting(s[k].sighting_id)["uncertainty_m"] for k in ("assigned", "machine")}
        images = {
            sid: [store.get_image(sid, i) for i in (1, 2, 3)]
            for sid in (s["assigned"].sighting_id, s["merged"].sighting_id)
        }
    archive = zipfile.ZipFile(io.BytesIO(data))
    with _dwca(tmp_path, data) as dwca:
        rows = {row.id: row for row in dwca.rows}
        ids = {f"urn:uuid:{s[k].sighting_id}" for k in ("assigned", "new", "machine")}
        assert set(rows) == ids, "rejected, merged and the unnamed novel one are not published"
        assigned = rows[f"urn:uuid:{s['assigned'].sighting_id}"].data
        assert assigned[DWC + "scientificName"] == QUOTED_NAME, (
            "the catalogue's name, quotes and comma intact"
        )
        assert (assigned[DWC + "basisOfRecord"], assigned[DWC + "identifiedBy"]) == (
            "HumanObservation",
            "ana",
        )
        assert assigned[DWC + "occurrenceRemarks"] == 'seen twice, "clearly"'
        assert assigned[DWC + "taxonRank"] == "" and assigned[DWC + "kingdom"] == "", "not guessed"
        # The stored 95 % radius (fused with the merged individual's) is a fraction of a metre over 2 m:
        # Darwin Core's maximum radius is it rounded up.
        assert 2.0 < radius["assigned"] < 3.0 and assigned[DWC + "coordinateUncertaintyInMeters"] == "3"
        assert (
            assigned[DC + "license"] == SETTINGS.licence_url
            and assigned[DC + "rightsHolder"] == SETTINGS.holder
        )
        new = rows[f"urn:uuid:{s['new'].sighting_id}"].data
        assert (
            new[DWC + "scientificName"] == "Saxifraga sp. nov. B"
            and "provisional" in new[DWC + "taxonRemarks"]
        )
        machine = rows[f"urn:uuid:{s['machine'].sighting_id}"].data
        assert (machine[DWC + "basisOfRecord"], machine[DWC + "scientificName"]) == (
            "MachineObservation",
            "Rupicapra rupicapra",
        )
        assert machine[DWC + "vernacularName"] == "chamois"
        assert machine[DWC + "identificationVerificationStatus"] == "unverified"
        assert float(machine[DWC + "decimalLatitude"]) == pytest.approx(
            s["machine"].metadata.lat_deg, abs=1e-7
        )
        assert radius["machine"] == 2.0 and machine[DWC + "coordinateUncertaintyInMeters"] == "2"
        media = rows[f"urn:uuid:{s['assigned'].sighting_id}"].extensions
        assert len(media) == 3 + 2, "its own photos and those of the drone-2 individual merged into it"
        for extension in media:
            identifier = extension.data[DC + "identifier"]
            assert identifier.startswith("https://station.example.org/media/") and identifier.endswith(".jpg")
            link_id, part = identifier.removeprefix("https://station.example.org/media/")[:-4].split("/")
            assert archive.read(f"media/{link_id}_{part}.jpg") == images[link_id][int(part) - 1]
            assert extension.data[DC + "license"] == SETTINGS.licence_url
            assert extension.data[DC + "rightsHolder"] == 'Alpine Survey, "North"'
            assert extension.data[DC + "format"] == "image/jpeg"
        assert len(rows[f"urn:uuid:{s['machine'].sighting_id}"].extensions) == 2, "thumbnail and burst frame"
        eml = dwca.metadata
        dataset = eml.find("dataset")
        assert dataset.findtext("title") == SETTINGS.title and dataset.findtext("language") == "en"
        assert dataset.findtext("contact/electronicMailAddress") == "ana@example.org"
        assert dataset.findtext("contact/individualName/surName") == "Sousa"
        assert dataset.find("intellectualRights/para/ulink").get("url") == SETTINGS.licence_url
        box = dataset.find("coverage/geographicCoverage/boundingCoordinates")
        lats = [float(r.data[DWC + "decimalLatitude"]) for r in rows.values()]
        lons = [float(r.data[DWC + "decimalLongitude"]) for r in rows.values()]
        assert float(box.findtext("southBoundingCoordinate")) == pytest.approx(min(lats))
        assert float(box.findtext("northBoundingCoordinate")) == pytest.approx(max(lats))
        assert float(box.findtext("westBoundingCoordinate")) == pytest.approx(min(lons))
        assert float(box.findtext("eastBoundingCoordinate")) == pytest.approx(max(lons))
        dates = sorted(r.data[DWC + "eventDate"][:10] for r in rows.values())
        assert dataset.findtext("coverage/temporalCoverage/rangeOfDates/beginDate/calendarDate") == dates[0]
        assert dataset.findtext("coverage/temporalCoverage/rangeOfDates/endDate/calendarDate") == dates[-1]
        assert "95 %" in dataset.findtext("methods/methodStep/description/para")


def test_occurrence_ids_are_stable_and_the_dataset_keeps_its_id(tmp_path):
    with StationStore(tmp_path / "s.db") as store:
        _survey(store)
        first, second = build_dwca(store, SETTINGS), build_dwca(store, SETTINGS)
    with _dwca(tmp_path, first) as a:
        ids_a, package_a = [r.id for r in a.rows], a.metadata.get("packageId")
    with _dwca(tmp_path, second) as b:
        assert [r.id for r in b.rows] == ids_a and b.metadata.get("packageId") == package_a


def test_camtrap_dp_validates_with_frictionless(tmp_path):
    with StationStore(tmp_path / "s.db") as store:
        s = _survey(store)
        data = build_camtrap_dp(store, SETTINGS)
    report = validate_package(data, tmp_path / "package")
    assert report.valid, report.flatten(["rowNumber", "fieldName", "type", "note"])
    assert report.stats["errors"] == 0 and report.stats["tasks"] == 3
    descriptor = json.loads((tmp_path / "package" / "datapackage.json").read_text())
    assert (
        descriptor["profile"]
        == "https://raw.githubusercontent.com/tdwg/camtrap-dp/1.0/camtrap-dp-profile.json"
    )
    assert {t["scientificName"] for t in descriptor["taxonomic"]} == {
        QUOTED_NAME,
        "Saxifraga sp. nov. B",
        "Rupicapra rupicapra",
    }
    assert [c["email"] for c in descriptor["contributors"] if c["role"] == "contact"] == ["ana@example.org"]
    assert {lic["scope"] for lic in descriptor["licenses"]} == {"data", "media"}

    def table(name: str) -> list[dict]:
        return list(csv.DictReader(io.StringIO((tmp_path / "package" / f"{name}.csv").read_text())))

    flight_id = s["flight"].flight_id
    deployments = {d["deploymentID"]: d for d in table("deployments")}
    day = next(k for k in deployments if k != flight_id)
    assert set(deployments) == {flight_id, day} and day.startswith("drone-1-"), "the flight, and a drone-day"
    flight = deployments[flight_id]
    # At the survey area's centroid, with a radius holding its corners (the 40 x 20 m area's half diagonal).
    centre = PLANE.to_wgs84(np.array([20.0, 10.0, 0.0]))[:2]
    assert (float(flight["latitude"]), float(flight["longitude"])) == pytest.approx(tuple(centre), abs=1e-7)
    assert int(flight["coordinateUncertainty"]) == math.ceil(math.hypot(20.0, 10.0))
    assert flight["deploymentStart"] <= min(o["eventStart"] for o in table("observations"))
    observations = {o["observationID"]: o for o in table("observations")}
    assert set(observations) == {s[k].sighting_id for k in ("assigned", "new", "machine", "novel")}
    assigned = observations[s["assigned"].sighting_id]
    assert (assigned["scientificName"], assigned["classificationMethod"], assigned["classifiedBy"]) == (
        QUOTED_NAME,
        "human",
        "ana",
    )
    assert (assigned["deploymentID"], assigned["observationLevel"], assigned["count"]) == (
        flight_id,
        "event",
        "1",
    )
    novel = observations[s["novel"].sighting_id]
    assert (novel["observationType"], novel["scientificName"], novel["deploymentID"]) == (
        "unclassified",
        "",
        day,
    )
    media = table("media")
    own = [m for m in media if m["mediaComments"].endswith(s["assigned"].sighting_id)]
    assert len(own) == 5 and all(m["deploymentID"] == flight_id for m in own)
    for row in media:
        assert (tmp_path / "package" / row["filePath"]).is_file()


def test_camtrap_validation_is_not_vacuous(tmp_path):
    """The same check refuses a package that breaks the Camtrap DP tables."""
    with StationStore(tmp_path / "s.db") as store:
        _survey(store)
        data = build_camtrap_dp(store, SETTINGS)
    broken = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as source, zipfile.ZipFile(broken, "w") as target:
        for name in source.namelist():
            content = source.read(name)
            if name == "observations.csv":
                content = content.replace(b",event,animal,", b",event,plant,", 1)
            target.writestr(name, content)
    report = validate_package(broken.getvalue(), tmp_path / "broken")
    assert not report.valid
    assert {e[0] for e in report.flatten(["type"])} == {"constraint-error"}


def _cells(data: bytes, kind: str) -> list[tuple[str, str]]:
    """Every (column, cell) of an export's text tables."""
    out = []
    if kind == "csv":
        tables = [data.decode()]
    else:
        archive = zipfile.ZipFile(io.BytesIO(data))
        tables = [archive.read(n).decode() for n in archive.namelist() if n.endswith((".csv", ".txt"))]
    for text in tables:
        delimiter = "\t" if "\t" in text.split("\n", 1)[0] else ","
        reader = csv.DictReader(
            io.StringIO(text),
            delimiter=delimiter,
            quoting=csv.QUOTE_MINIMAL if delimiter == "," else csv.QUOTE_NONE,
        )
        out += [(column, value) for row in reader for column, value in row.items()]
    return out


@pytest.mark.parametrize("kind", ["csv", "dwca", "camtrap-dp"])
def test_formula_injection_neutralised_in_every_export(tmp_path, kind):
    with StationStore(tmp_path / "s.db") as store:
        _survey(store, drone_id=FORMULA, note="@SUM(A1:A9)")
        store.add_species("sp-3", "+Evil name")
        store.conn.execute("UPDATE sightings SET reviewed_by='-2+3' WHERE reviewed_by='bo'")
        store.conn.execute(
            "UPDATE sightings SET species_id='sp-3' WHERE novel=0 AND status='pending'"
        )  # the machine-named individual now carries the formula-like catalogue name
        settings = ExportSettings(title="=1+1", organisation="@org")
        build = {
            "csv": lambda: build_csv(store, settings).encode(),
            "dwca": lambda: build_dwca(store, settings),
            "camtrap-dp": lambda: build_camtrap_dp(store, settings),
        }[kind]
        cells = _cells(build(), kind)
    numeric = ("decimalLatitude", "decimalLongitude", "latitude", "longitude")
    for column, value in cells:
        if value.startswith(FORMULA_TRIGGERS):
            assert column in numeric and float(value) < 0, (column, value)
    values = {value for _, value in cells}
    assert "'" + FORMULA in values or any(v.startswith("'" + FORMULA) for v in values), (
        "drone id kept, defused"
    )
    assert {"'@SUM(A1:A9)", "'+Evil name", "'-2+3"} <= values | {v.split("; ")[-1] for v in values}


def test_nothing_to_publish(tmp_path, caplog):
    db = tmp_path / "s.db"
    with StationStore(db) as store:
        with pytest.raises(NothingToExportError):
            build_dwca(store, SETTINGS)
        with pytest.raises(NothingToExportError):
            build_camtrap_dp(store, SETTINGS)
        assert build_csv(store, SETTINGS).count("\n") == 1, "a header-only CSV"
        rng = np.random.default_rng(1)
        novel, rejected = sighting(rng, species_id=None), sighting(rng, east_m=50)
        send(store, novel, rejected)
        store.decide(rejected.sighting_id, "reject", "ana")
        with pytest.raises(NothingToExportError, match="nothing to publish"):
            build_dwca(store, SETTINGS)  # no reviewed individual and no named one
        report = validate_package(build_camtrap_dp(store, SETTINGS), tmp_path / "package")
        assert report.valid, report.flatten(["type", "note"])
        assert len(build_csv(store, SETTINGS).splitlines()) == 2
    out = tmp_path / "none.zip"
    assert station_main(["station", "export", "--db", str(db), "--format", "dwca", "--out", str(out)]) == 2
    assert not out.exists() and "nothing to publish" in caplog.text


def test_photo_never_stored_is_left_out(tmp_path):
    with StationStore(tmp_path / "s.db") as store:
        store.add_species("sp-1", QUOTED_NAME)
        rng = np.random.default_rng(2)
        whole, partial = sighting(rng, burst=2), sighting(rng, east_m=30, burst=2)
        send(store, whole, update(whole, 1, photo=small_jpeg(rng)))
        send(store, partial, parts=[0, 2])  # its thumbnail (part 1) and last frame never arrived
        data = build_dwca(store, SETTINGS)
        package = build_camtrap_dp(store, SETTINGS)
    with _dwca(tmp_path, data) as dwca:
        media = {
            row.id: [e.data[DC + "identifier"].rsplit("/", 1)[-1] for e in row.extensions]
            for row in dwca.rows
        }
    assert media[f"urn:uuid:{partial.sighting_id}"] == ["2.jpg"]
    assert len(media[f"urn:uuid:{whole.sighting_id}"]) == 3 + 1, "its own three photos and its update's"
    assert validate_package(package, tmp_path / "package").valid


def test_export_cli_stores_settings_and_the_web_download_uses_them(tmp_path):
    db = tmp_path / "s.db"
    with StationStore(db) as store:
        s = _survey(store)
        auth.add_user(store, "ana", PASSWORD)
    out = tmp_path / "camtrap.zip"
    argv = [
        "station",
        "export",
        "--db",
        str(db),
        "--format",
        "camtrap-dp",
        "--out",
        str(out),
        "--public-url",
        "https://station.example.org",
        "--contact-email",
        "ana@example.org",
        "--licence",
        "CC0-1.0",
    ]
    assert station_main(argv) == 0
    assert validate_package(out.read_bytes(), tmp_path / "package").valid
    run_export(db, "csv", tmp_path / "o.csv")
    with open(tmp_path / "o.csv", newline="") as f:  # the stored licence, though this export named none
        assert {r["license"] for r in csv.DictReader(f)} == {
            "http://creativecommons.org/publicdomain/zero/1.0/legalcode"
        }
    assert "CC0" in json.loads((tmp_path / "package" / "datapackage.json").read_text())["licenses"][0]["name"]
    with StationStore(db) as store:
        assert store.setting("export.public_url") == "https://station.example.org/"
        client = create_app(store).test_client()
        login(client)
        response = client.get("/export/dwca.zip")
        assert response.status_code == 200
        with _dwca(tmp_path, response.data) as dwca:
            row = next(r for r in dwca.rows if r.id.endswith(s["assigned"].sighting_id))
            url = row.extensions[0].data[DC + "identifier"]
            assert row.data[DC + "license"] == "http://creativecommons.org/publicdomain/zero/1.0/legalcode"
        assert url.startswith("https://station.example.org/media/")
        link_id, name = url.rsplit("/", 2)[-2:]
        photo = client.get(url.removeprefix("https://station.example.org"))
        assert photo.status_code == 200 and photo.data == store.get_image(
            link_id, int(name.removesuffix(".jpg"))
        )
        camtrap = client.get("/export/camtrap-dp.zip")
        assert camtrap.status_code == 200
        assert validate_package(camtrap.data, tmp_path / "web-package").valid
        package = json.loads((tmp_path / "web-package" / "datapackage.json").read_text())
        assert "CC0" in package["licenses"][0]["name"]
        assert client.get("/media/no-such-id/1.jpg").status_code == 404
        client.delete_cookie("sylvan_session")
        assert client.get(url.removeprefix("https://station.example.org")).status_code in (302, 303, 401)


def test_bad_settings_are_refused(tmp_path):
    db = tmp_path / "s.db"
    with StationStore(db) as store:
        _survey(store)
    for option, value in (
        ("--licence", "GPL-3.0"),
        ("--public-url", "ftp://x"),
        ("--contact-email", "ana"),
        ("--language", "English"),
    ):
        out = tmp_path / "x.zip"
        argv = ["station", "export", "--db", str(db), "--format", "dwca", "--out", str(out), option, value]
        assert station_main(argv) == 2 and not out.exists()
    with StationStore(db) as store:
        assert store.setting("export.licence") is None, "nothing stored from a refused export"
    with pytest.raises(ExportError, match="unknown export format"):
        run_export(db, "xlsx", tmp_path / "x")

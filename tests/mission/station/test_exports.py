"""Darwin Core Archive and CSV exports: structure (meta.xml), terms, basisOfRecord, media, exclusions."""

from __future__ import annotations

import csv
import io
import zipfile
from xml.etree import ElementTree

import numpy as np

from mission.link.packet import DataChunk
from mission.station.exports import build_csv, build_dwca
from mission.station.store import StationStore
from tests.mission.link.fixtures import make_sighting

NS = {"t": "http://rs.tdwg.org/dwc/text/"}
DWC = "http://rs.tdwg.org/dwc/terms/"


def _store(tmp_path):
    store = StationStore(tmp_path / "station.db")
    store.add_species("sp-1", "Gentiana lutea")
    rng = np.random.default_rng(7)
    sightings = [make_sighting(rng, i, novel=(i == 0), burst=2) for i in range(4)]
    sightings[1] = make_sighting(rng, 1, novel=False, burst=2)
    store.add_chunks(
        [DataChunk(s.sighting_id, i, len(p), 0, p) for s in sightings for i, p in enumerate(s.parts())]
    )
    return store, sightings


def _read_table(archive: zipfile.ZipFile, element) -> list[dict[str, str]]:
    """Read a DwC-A data file the way a consumer does: through meta.xml's field indices and terms."""
    location = element.find("t:files/t:location", NS).text
    lines = archive.read(location).decode().rstrip("\n").split("\n")
    header = lines[0].split("\t")
    fields = {int(f.get("index")): f.get("term") for f in element.findall("t:field", NS)}
    rows = []
    for line in lines[1:]:
        values = line.split("\t")
        assert len(values) == len(header)
        row = {fields[i].rsplit("/", 1)[-1]: v for i, v in enumerate(values) if i in fields}
        id_element = element.find("t:id", NS)
        if id_element is None:
            id_element = element.find("t:coreid", NS)
        row["_id"] = values[int(id_element.get("index"))]
        rows.append(row)
    for index, term in fields.items():
        assert header[index] == term.rsplit("/", 1)[-1], "meta.xml index matches the header column"
    return rows


def test_dwca_structure_and_review_states(tmp_path):
    store, sightings = _store(tmp_path)
    store.decide(
        sightings[0].sighting_id, "confirm_new", "ana", "new!", scientific_name="Gentiana sp. nov. A"
    )
    store.decide(sightings[2].sighting_id, "reject", "ana", "blurred")
    archive = zipfile.ZipFile(io.BytesIO(build_dwca(store)))
    assert {"meta.xml", "eml.xml", "occurrence.txt", "multimedia.txt"} <= set(archive.namelist())
    meta = ElementTree.fromstring(archive.read("meta.xml"))
    core = meta.find("t:core", NS)
    assert core.get("rowType") == DWC + "Occurrence"
    extension = meta.find("t:extension", NS)
    assert extension.get("rowType") == "http://rs.gbif.org/terms/1.0/Multimedia"
    ElementTree.fromstring(archive.read("eml.xml"))
    occurrences = {row["occurrenceID"]: row for row in _read_table(archive, core)}
    expected_ids = {f"urn:uuid:{s.sighting_id}" for i, s in enumerate(sightings) if i != 2}
    assert set(occurrences) == expected_ids, "rejected sighting left out"
    confirmed = occurrences[f"urn:uuid:{sightings[0].sighting_id}"]
    assert confirmed["basisOfRecord"] == "HumanObservation"
    assert confirmed["scientificName"] == "Gentiana sp. nov. A" and confirmed["identifiedBy"] == "ana"
    machine = occurrences[f"urn:uuid:{sightings[3].sighting_id}"]
    assert machine["basisOfRecord"] == "MachineObservation"
    s3 = sightings[3].metadata
    assert float(machine["decimalLatitude"]) == round(s3.lat_deg, 7)
    assert float(machine["decimalLongitude"]) == round(s3.lon_deg, 7)
    assert abs(float(machine["coordinateUncertaintyInMeters"]) - s3.uncertainty_m) < 0.01
    assert machine["eventDate"] == s3.time_utc
    media = _read_table(archive, extension)
    assert len(media) == 3 * 3
    by_sighting = {s.sighting_id: s for s in sightings}
    for row in media:
        assert row["_id"] in occurrences and row["format"] == "image/jpeg" and row["type"] == "StillImage"
        sid, part = row["identifier"].removeprefix("media/").removesuffix(".jpg").rsplit("_", 1)
        assert archive.read(row["identifier"]) == by_sighting[sid].images[int(part) - 1]


def test_csv_matches_dwca(tmp_path):
    store, sightings = _store(tmp_path)
    store.decide(sightings[1].sighting_id, "assign", "bo", "ok", species_id="sp-1")
    rows = list(csv.DictReader(io.StringIO(build_csv(store))))
    assert len(rows) == 4
    assigned = next(r for r in rows if r["occurrenceID"].endswith(sightings[1].sighting_id))
    assert (assigned["basisOfRecord"], assigned["scientificName"], assigned["taxonID"]) == (
        "HumanObservation", "Gentiana lutea", "sp-1",
    )  # fmt: skip
    novel = next(r for r in rows if r["occurrenceID"].endswith(sightings[0].sighting_id))
    assert novel["scientificName"] == "" and "new species" in novel["identificationRemarks"]


def test_empty_store_exports_valid_archive(tmp_path):
    store = StationStore(tmp_path / "s.db")
    archive = zipfile.ZipFile(io.BytesIO(build_dwca(store)))
    assert archive.read("occurrence.txt").decode().count("\n") == 1
    assert build_csv(store).count("\n") == 1

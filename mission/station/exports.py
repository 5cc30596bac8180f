"""Exports a biologist can use: a Darwin Core Archive (occurrence core + Simple Multimedia extension,
meta.xml, eml.xml, images) and a flat occurrence CSV.

One occurrence per individual: rejected ones are left out, and so are those merged into another (the same
animal seen by another drone), whose photos appear with the survivor's, as do the photos of its updates. A
sighting that no one has reviewed is a ``MachineObservation`` named by
the detector's catalogue match (empty name and a remark for a possible new species); a reviewed one is a
``HumanObservation`` with the reviewer's identification (``identifiedBy``, ``dateIdentified``).
"""

from __future__ import annotations

import csv
import io
import zipfile
from xml.sax.saxutils import escape, quoteattr

from mission.station.store import StationStore, utc_now_iso

DWC = "http://rs.tdwg.org/dwc/terms/"
DC = "http://purl.org/dc/terms/"
OCCURRENCE_TERMS = [
    "occurrenceID", "basisOfRecord", "scientificName", "taxonID", "eventDate", "decimalLatitude",
    "decimalLongitude", "geodeticDatum", "coordinateUncertaintyInMeters", "occurrenceStatus", "recordedBy",
    "identifiedBy", "dateIdentified", "identificationVerificationStatus", "identificationRemarks",
    "occurrenceRemarks",
]  # fmt: skip
MULTIMEDIA_TERMS = [("type", DC), ("format", DC), ("identifier", DC), ("title", DC), ("created", DC)]


def occurrence_rows(store: StationStore) -> list[dict[str, str]]:
    """One Darwin Core occurrence per individual neither rejected nor merged, in time order."""
    names = {row["species_id"]: row["scientific_name"] for row in store.catalogue()}
    rows = []
    sightings = sorted(
        store.list_sightings(status=None, limit=10**9), key=lambda s: (s["time_utc"], s["sighting_id"])
    )
    for s in sightings:
        if s["status"] in ("rejected", "merged"):
            continue
        reviewed = s["status"] in ("confirmed_new", "assigned")
        note = ""
        if reviewed:
            decision = store.get_sighting(s["sighting_id"])["decisions"][-1]
            note = decision["note"]
            name, taxon = s["scientific_name"] or "", s["decided_species_id"] or ""
            remarks = (
                "confirmed as a new species" if s["status"] == "confirmed_new" else "assigned by reviewer"
            )
        else:
            taxon = s["species_id"] or ""
            name = names.get(taxon, taxon)
            remarks = "possible new species (machine detection)" if s["novel"] else "machine detection"
        rows.append(
            {
                "occurrenceID": f"urn:uuid:{s['sighting_id']}",
                "basisOfRecord": "HumanObservation" if reviewed else "MachineObservation",
                "scientificName": name,
                "taxonID": taxon,
                "eventDate": s["time_utc"],
                "decimalLatitude": f"{s['lat_deg']:.7f}",
                "decimalLongitude": f"{s['lon_deg']:.7f}",
                "geodeticDatum": "WGS84",
                "coordinateUncertaintyInMeters": f"{s['uncertainty_m']:.2f}",
                "occurrenceStatus": "present",
                "recordedBy": s["drone_id"],
                "identifiedBy": (s["reviewed_by"] or "") if reviewed else s["model_version"],
                "dateIdentified": (s["reviewed_utc"] or "") if reviewed else "",
                "identificationVerificationStatus": "verified" if reviewed else "unverified",
                "identificationRemarks": remarks,
                "occurrenceRemarks": note,
            }
        )
    return rows


def _tsv(header: list[str], rows: list[list[str]]) -> str:
    def clean(value: str) -> str:
        return str(value).replace("\t", " ").replace("\r", " ").replace("\n", " ")

    return "\n".join("\t".join(clean(v) for v in row) for row in [header, *rows]) + "\n"


def _meta_xml() -> str:
    core = "\n".join(
        f'    <field index="{i}" term="{DWC}{term}"/>' for i, term in enumerate(OCCURRENCE_TERMS) if i > 0
    )
    ext = "\n".join(
        f'    <field index="{i + 1}" term="{ns}{term}"/>' for i, (term, ns) in enumerate(MULTIMEDIA_TERMS)
    )
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<archive xmlns="http://rs.tdwg.org/dwc/text/" metadata="eml.xml">
  <core encoding="UTF-8" fieldsTerminatedBy="\\t" linesTerminatedBy="\\n" fieldsEnclosedBy=""
        ignoreHeaderLines="1" rowType="{DWC}Occurrence">
    <files><location>occurrence.txt</location></files>
    <id index="0"/>
    <field index="0" term="{DWC}occurrenceID"/>
{core}
  </core>
  <extension encoding="UTF-8" fieldsTerminatedBy="\\t" linesTerminatedBy="\\n" fieldsEnclosedBy=""
        ignoreHeaderLines="1" rowType="http://rs.gbif.org/terms/1.0/Multimedia">
    <files><location>multimedia.txt</location></files>
    <coreid index="0"/>
{ext}
  </extension>
</archive>
"""


def _eml_xml(title: str) -> str:
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<eml:eml xmlns:eml="eml://ecoinformatics.org/eml-2.1.1" packageId={quoteattr("sylvan-" + utc_now_iso())}
         system="sylvan" scope="system">
  <dataset>
    <title>{escape(title)}</title>
    <creator><organizationName>Sylvan base station</organizationName></creator>
    <pubDate>{utc_now_iso()[:10]}</pubDate>
    <abstract><para>Sightings from autonomous survey drones, reviewed at the base station.</para></abstract>
  </dataset>
</eml:eml>
"""


def _photo_title(sighting_id: str, link_id: str, part_index: int) -> str:
    if link_id != sighting_id:
        return f"photo {link_id}"  # an update's, or an individual's merged into this one
    return "thumbnail" if part_index == 1 else f"burst frame {part_index - 1}"


def build_dwca(store: StationStore, title: str = "Sylvan drone survey sightings") -> bytes:
    """The Darwin Core Archive as zip bytes: occurrence.txt, multimedia.txt, meta.xml, eml.xml, media/."""
    occurrences = occurrence_rows(store)
    wanted = [row["occurrenceID"].removeprefix("urn:uuid:") for row in occurrences]
    event_dates = {row["occurrenceID"]: row["eventDate"] for row in occurrences}
    buffer = io.BytesIO()
    media_rows = []
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for sighting_id, link_id, part_index, data in store.image_rows(wanted):
            path = f"media/{link_id}_{part_index}.jpg"
            archive.writestr(path, data)
            occurrence_id = f"urn:uuid:{sighting_id}"
            title_text = _photo_title(sighting_id, link_id, part_index)
            media_rows.append(
                [occurrence_id, "StillImage", "image/jpeg", path, title_text, event_dates[occurrence_id]]
            )
        archive.writestr(
            "occurrence.txt",
            _tsv(OCCURRENCE_TERMS, [[row[t] for t in OCCURRENCE_TERMS] for row in occurrences]),
        )
        archive.writestr("multimedia.txt", _tsv(["coreid"] + [t for t, _ in MULTIMEDIA_TERMS], media_rows))
        archive.writestr("meta.xml", _meta_xml())
        archive.writestr("eml.xml", _eml_xml(title))
    return buffer.getvalue()


def build_csv(store: StationStore) -> str:
    """The occurrences as one CSV (Darwin Core column names), for a spreadsheet."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=OCCURRENCE_TERMS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(occurrence_rows(store))
    return out.getvalue()

"""The Darwin Core Archive for GBIF: occurrence core, Simple Multimedia extension, meta.xml, EML 2.1.1,
photos.

One occurrence per published individual that has a scientific name (:mod:`.records`): GBIF requires
``scientificName``, so a possible new species no reviewer has confirmed stays out (it is in the CSV). A
reviewed individual is a ``HumanObservation`` (``identifiedBy``, ``dateIdentified``, verified); an unreviewed
one a ``MachineObservation`` named by the detector's catalogue match (unverified). A provisional name (a
species new to science awaiting its description) says so in ``taxonRemarks``.

``coordinateUncertaintyInMeters`` is a maximum radius in Darwin Core: the store's ``uncertainty_m`` is the
radius of the circle holding the organism with 95 % probability (``detection.runtime.sighting``, computed
from the position covariance by ``radius_95_m``), published rounded up to whole metres; the EML methods say
so. ``eventDate`` is the track's first to last detection (an ISO 8601 interval) or one instant.

Photos are in the archive (``media/``) and listed with ``identifier`` = the configured public base URL +
``media/<link_id>/<part_index>.jpg`` (the station serves that path, behind its login: a documented limit
for a public dataset), with ``license`` and ``rightsHolder`` per image. The data files are tab-separated
without quoting; tabs and line breaks inside a value become spaces. Free text is neutralised against
spreadsheet formulas (:func:`.records.neutralise`).
"""

from __future__ import annotations

import io
import zipfile
from xml.etree import ElementTree as ET

from mission.station.exports.records import (
    Individual,
    archive_photos,
    collect,
    neutralise,
    radius_m,
    utc_text,
)
from mission.station.exports.settings import ExportError, ExportSettings, dataset_id
from mission.station.store import utc_now_iso

DWC = "http://rs.tdwg.org/dwc/terms/"
DC = "http://purl.org/dc/terms/"
TEXT = "http://rs.tdwg.org/dwc/text/"
EML = "eml://ecoinformatics.org/eml-2.1.1"
MULTIMEDIA_ROW = "http://rs.gbif.org/terms/1.0/Multimedia"
OCCURRENCE_TERMS = [
    ("occurrenceID", DWC),
    ("basisOfRecord", DWC),
    ("license", DC),
    ("rightsHolder", DC),
    ("datasetName", DWC),
    ("eventDate", DWC),
    ("samplingProtocol", DWC),
    ("scientificName", DWC),
    ("taxonID", DWC),
    ("taxonRank", DWC),
    ("kingdom", DWC),
    ("vernacularName", DWC),
    ("taxonRemarks", DWC),
    ("decimalLatitude", DWC),
    ("decimalLongitude", DWC),
    ("geodeticDatum", DWC),
    ("coordinateUncertaintyInMeters", DWC),
    ("individualCount", DWC),
    ("occurrenceStatus", DWC),
    ("recordedBy", DWC),
    ("identifiedBy", DWC),
    ("dateIdentified", DWC),
    ("identificationVerificationStatus", DWC),
    ("identificationRemarks", DWC),
    ("occurrenceRemarks", DWC),
]
MULTIMEDIA_TERMS = [
    ("type", DC),
    ("format", DC),
    ("identifier", DC),
    ("title", DC),
    ("created", DC),
    ("license", DC),
    ("rightsHolder", DC),
]
SAMPLING_PROTOCOL = "autonomous drone survey; stereo camera with onboard detection and catalogue check"


class NothingToExportError(ExportError):
    """The store holds no individual to publish: an archive without records would be refused by GBIF."""


def event_date(ind: Individual) -> str:
    """The track's first to last detection as an ISO 8601 interval, or one instant."""
    start, end = utc_text(ind.event_start), utc_text(ind.event_end)
    return start if start == end else f"{start}/{end}"


def occurrence_row(ind: Individual, settings: ExportSettings) -> dict[str, str]:
    """One individual's Darwin Core terms (the CSV export shares them)."""
    if ind.reviewed:
        remarks = (
            "confirmed as a species new to science"
            if ind.status == "confirmed_new"
            else "assigned by reviewer"
        )
        if ind.validated_by:
            remarks += f"; validated by {ind.validated_by}"
    else:
        remarks = "possible new species (machine detection)" if ind.novel else "machine detection"
        if ind.probability is not None:
            remarks += f"; species probability {ind.probability:.2f}"
    return {
        "occurrenceID": ind.occurrence_id,
        "basisOfRecord": "HumanObservation" if ind.reviewed else "MachineObservation",
        "license": settings.licence_url,
        "rightsHolder": neutralise(settings.holder),
        "datasetName": neutralise(settings.title),
        "eventDate": event_date(ind),
        "samplingProtocol": SAMPLING_PROTOCOL,
        "scientificName": ind.scientific_name,
        "taxonID": ind.taxon_id,
        "taxonRank": ind.taxon_rank,
        "kingdom": ind.kingdom,
        "vernacularName": ind.vernacular_name,
        "taxonRemarks": "provisional name of an undescribed species" if ind.provisional else "",
        "decimalLatitude": f"{ind.lat_deg:.7f}",
        "decimalLongitude": f"{ind.lon_deg:.7f}",
        "geodeticDatum": "EPSG:4326",
        "coordinateUncertaintyInMeters": str(radius_m(ind.uncertainty_m)),
        "individualCount": "1",
        "occurrenceStatus": "present",
        "recordedBy": ind.drone_id,
        "identifiedBy": ind.identified_by,
        "dateIdentified": ind.identified_utc,
        "identificationVerificationStatus": "verified" if ind.reviewed else "unverified",
        "identificationRemarks": remarks,
        "occurrenceRemarks": ind.note,
    }


def _tsv(header: list[str], rows: list[list[str]]) -> str:
    def clean(value: str) -> str:
        return str(value).replace("\t", " ").replace("\r", " ").replace("\n", " ")

    return "\n".join("\t".join(clean(v) for v in row) for row in [header, *rows]) + "\n"


def _meta_xml() -> bytes:
    ET.register_namespace("", TEXT)
    archive = ET.Element(f"{{{TEXT}}}archive", metadata="eml.xml")
    for tag, row_type, location, terms, id_tag in (
        ("core", DWC + "Occurrence", "occurrence.txt", OCCURRENCE_TERMS, "id"),
        ("extension", MULTIMEDIA_ROW, "multimedia.txt", MULTIMEDIA_TERMS, "coreid"),
    ):
        element = ET.SubElement(
            archive,
            f"{{{TEXT}}}{tag}",
            encoding="UTF-8",
            fieldsTerminatedBy="\\t",
            linesTerminatedBy="\\n",
            fieldsEnclosedBy="",
            ignoreHeaderLines="1",
            rowType=row_type,
        )
        files = ET.SubElement(element, f"{{{TEXT}}}files")
        ET.SubElement(files, f"{{{TEXT}}}location").text = location
        ET.SubElement(element, f"{{{TEXT}}}{id_tag}", index="0")
        offset = 0 if tag == "core" else 1  # the extension's column 0 is the core id
        for i, (term, ns) in enumerate(terms):
            ET.SubElement(element, f"{{{TEXT}}}field", index=str(i + offset), term=ns + term)
    return ET.tostring(archive, encoding="UTF-8", xml_declaration=True)


def _party(parent: ET.Element, tag: str, settings: ExportSettings) -> None:
    """An EML responsible party (creator, metadataProvider, contact): person, organisation, e-mail."""
    party = ET.SubElement(parent, tag)
    if settings.contact_name.strip():
        person = ET.SubElement(party, "individualName")
        *given, surname = settings.contact_name.split()
        if given:
            ET.SubElement(person, "givenName").text = " ".join(given)
        ET.SubElement(person, "surName").text = surname
    if settings.organisation.strip() or not settings.contact_name.strip():
        ET.SubElement(party, "organizationName").text = settings.organisation or "Sylvan base station"
    if settings.contact_email:
        ET.SubElement(party, "electronicMailAddress").text = settings.contact_email


def _para(parent: ET.Element, tag: str, text: str) -> ET.Element:
    element = ET.SubElement(parent, tag)
    ET.SubElement(element, "para").text = text
    return element


METHODS = (
    "Autonomous survey drones fly planned lines over the study area with a forward stereo camera. An onboard "
    "detector finds organisms, follows each one across frames as one individual, places it from many views "
    "(bearing rays and stereo depth, fused with the drone's GPS-aided pose estimate) and checks it against "
    "the species catalogue; the individual's record, photos and later refinements are sent to the base "
    "station, where reviewers confirm a species, assign one from the catalogue or reject the record. "
    "coordinateUncertaintyInMeters is the radius of the circle that holds the organism with 95 % "
    "probability, computed from the position's covariance and rounded up to whole metres (a maximum "
    "radius, as Darwin Core asks). Records no reviewer has decided are MachineObservations named by the "
    "detector's catalogue match; possible new species no reviewer has confirmed are not published. Text "
    "fields starting with = + - or @ carry a leading apostrophe (spreadsheet formula injection)."
)


def _eml_xml(inds: list[Individual], settings: ExportSettings, package_id: str, now: str) -> bytes:
    ET.register_namespace("eml", EML)
    root = ET.Element(
        f"{{{EML}}}eml",
        {
            "packageId": package_id,
            "system": "http://gbif.org",
            "scope": "system",
            "{http://www.w3.org/XML/1998/namespace}lang": settings.language,
        },
    )
    dataset = ET.SubElement(root, "dataset")
    ET.SubElement(dataset, "alternateIdentifier").text = package_id
    ET.SubElement(
        dataset, "title", {"{http://www.w3.org/XML/1998/namespace}lang": settings.language}
    ).text = settings.title
    _party(dataset, "creator", settings)
    _party(dataset, "metadataProvider", settings)
    ET.SubElement(dataset, "pubDate").text = now[:10]
    ET.SubElement(dataset, "language").text = settings.language
    _para(
        dataset,
        "abstract",
        f"{len(inds)} organisms recorded by autonomous survey drones and reviewed at a "
        f"Sylvan base station ({settings.holder}).",
    )
    rights = ET.SubElement(ET.SubElement(dataset, "intellectualRights"), "para")
    rights.text = "This work is licensed under a "
    link = ET.SubElement(rights, "ulink", url=settings.licence_url)
    ET.SubElement(link, "citetitle").text = f"{settings.licence_title} License"
    link.tail = "."
    coverage = ET.SubElement(dataset, "coverage")
    geographic = ET.SubElement(coverage, "geographicCoverage")
    ET.SubElement(geographic, "geographicDescription").text = "Bounding box of the published occurrences."
    box = ET.SubElement(geographic, "boundingCoordinates")
    lats, lons = [i.lat_deg for i in inds], [i.lon_deg for i in inds]
    for tag, value in (("west", min(lons)), ("east", max(lons)), ("north", max(lats)), ("south", min(lats))):
        ET.SubElement(box, f"{tag}BoundingCoordinate").text = f"{value:.7f}"
    dates = ET.SubElement(ET.SubElement(coverage, "temporalCoverage"), "rangeOfDates")
    first, last = min(i.event_start for i in inds), max(i.event_end for i in inds)
    ET.SubElement(ET.SubElement(dates, "beginDate"), "calendarDate").text = first.date().isoformat()
    ET.SubElement(ET.SubElement(dates, "endDate"), "calendarDate").text = last.date().isoformat()
    _party(dataset, "contact", settings)
    methods = ET.SubElement(dataset, "methods")
    _para(ET.SubElement(methods, "methodStep"), "description", METHODS)
    sampling = ET.SubElement(methods, "sampling")
    extent = ET.SubElement(sampling, "studyExtent")
    _para(extent, "description", "The survey areas of the flights, inside the bounding box above.")
    _para(sampling, "samplingDescription", SAMPLING_PROTOCOL)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def build_dwca(store, settings: ExportSettings | None = None) -> bytes:
    """The Darwin Core Archive as zip bytes: occurrence.txt, multimedia.txt, meta.xml, eml.xml, media/.

    Args:
        store: the station's :class:`~mission.station.store.StationStore`.
        settings: the export's metadata (default: the store's settings).

    Raises:
        NothingToExportError: no individual with a name to publish.
        ExportError: a stored setting is invalid.
    """
    settings = settings or ExportSettings.from_store(store)
    inds = [ind for ind in collect(store) if ind.scientific_name]
    if not inds:
        raise NothingToExportError(
            "nothing to publish: no individual that is named (reviewed, or matched to the catalogue) and "
            "neither rejected nor merged"
        )
    now = utc_now_iso()
    rows = [occurrence_row(ind, settings) for ind in inds]
    media_rows = []
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for photo, ind in archive_photos(archive, store, inds):
            media_rows.append(
                [
                    ind.occurrence_id,
                    "StillImage",
                    "image/jpeg",
                    settings.media_url(photo.link_id, photo.part_index, photo.archive_path),
                    photo.title,
                    utc_text(photo.taken),
                    settings.licence_url,
                    neutralise(settings.holder),
                ]
            )
        media_rows.sort(key=lambda row: (row[0], row[3]))
        names = [term for term, _ in OCCURRENCE_TERMS]
        archive.writestr("occurrence.txt", _tsv(names, [[row[t] for t in names] for row in rows]))
        archive.writestr("multimedia.txt", _tsv(["coreid"] + [t for t, _ in MULTIMEDIA_TERMS], media_rows))
        archive.writestr("meta.xml", _meta_xml())
        archive.writestr("eml.xml", _eml_xml(inds, settings, dataset_id(store), now))
    return buffer.getvalue()

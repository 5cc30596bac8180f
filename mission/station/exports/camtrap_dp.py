"""Camtrap DP 1.0 (https://camtrap-dp.tdwg.org/): datapackage.json, deployments.csv, media.csv,
observations.csv and the photos, as one zip.

- deployments = flights (:mod:`.deployments`);
- media = every photo of a published individual, in the package (``filePath`` ``media/...``), timed by the
  record that carried it; a merged individual's photos (another drone's) are listed under the survivor's
  deployment, where its observation is;
- observations = individuals, at ``observationLevel`` ``event``: an individual is followed over many frames
  and its photos are a few crops of them, so the observation spans the track (``eventStart``/``eventEnd``
  from its first and last detection; ``eventID`` and ``individualID`` its sighting id; ``count`` 1).
  Reviewed: ``classificationMethod`` human, ``classifiedBy`` the reviewer; otherwise machine, the model
  version and its species probability. ``observationType`` is ``animal`` for an individual with a name and
  ``unclassified`` for a possible new species no reviewer has confirmed.

The package names the published profile and table schemas (URLs, as the standard asks); copies of their
constraints for offline validation lie in ``mission/station/camtrap_dp/``. Free text is neutralised against
spreadsheet formulas (:func:`.records.neutralise`), since these CSV files open in spreadsheets too.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from importlib import resources

from mission.station.exports.deployments import Deployment, build_deployments
from mission.station.exports.dwca import NothingToExportError
from mission.station.exports.records import Individual, archive_photos, collect, neutralise, utc_text
from mission.station.exports.settings import ExportSettings, dataset_id
from mission.station.store import utc_now_iso

CAMTRAP_DP = "https://raw.githubusercontent.com/tdwg/camtrap-dp/1.0/"
PROFILE_URL = CAMTRAP_DP + "camtrap-dp-profile.json"
TABLES = ("deployments", "media", "observations")


def schema_url(table: str) -> str:
    """The published Camtrap DP 1.0 table schema of ``table``."""
    return f"{CAMTRAP_DP}{table}-table-schema.json"


def vendored(name: str) -> bytes:
    """A file of the offline copy (``camtrap-dp-profile.json``, ``<table>-table-schema.json``)."""
    return resources.files("mission.station").joinpath("camtrap_dp", name).read_bytes()


def columns(table: str) -> list[str]:
    """The field names of a Camtrap DP table, in order (the CSV header)."""
    return [f["name"] for f in json.loads(vendored(f"{table}-table-schema.json"))["fields"]]


def _csv(table: str, rows: list[dict]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns(table), lineterminator="\n", extrasaction="raise")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def _deployment_row(d: Deployment) -> dict:
    return {
        "deploymentID": d.deployment_id,
        "locationName": f"survey flight {d.deployment_id}"
        if d.from_flight
        else f"flights of {d.drone_id} on {d.start.date().isoformat()}",
        "latitude": f"{d.lat_deg:.7f}",
        "longitude": f"{d.lon_deg:.7f}",
        "coordinateUncertainty": str(d.radius_m),
        "deploymentStart": utc_text(d.start),
        "deploymentEnd": utc_text(d.end),
        "cameraID": d.drone_id,
        "timestampIssues": "false",
        "baitUse": "false",
        "deploymentComments": "autonomous drone survey flight"
        if d.from_flight
        else "drone-day of individuals without a flight record",
    }


def _observation_row(ind: Individual, deployment_id: str) -> dict:
    named = bool(ind.scientific_name)
    comments = "; ".join(
        text
        for text in (
            "provisional name of an undescribed species" if ind.provisional else "",
            f"validated by {ind.validated_by}" if ind.validated_by else "",
            ind.note,
        )
        if text
    )
    return {
        "observationID": ind.sighting_id,
        "deploymentID": deployment_id,
        "eventID": ind.sighting_id,
        "eventStart": utc_text(ind.event_start),
        "eventEnd": utc_text(ind.event_end),
        "observationLevel": "event",
        "observationType": "animal" if named else "unclassified",
        "taxonID": ind.taxon_id if named else "",
        "scientificName": ind.scientific_name,
        "count": "1",
        "individualID": ind.sighting_id,
        "classificationMethod": "human" if ind.reviewed else "machine",
        "classifiedBy": ind.identified_by,
        "classificationTimestamp": ind.identified_utc,
        "classificationProbability": "" if ind.probability is None else f"{ind.probability:.3f}",
        "observationComments": neutralise(comments),
    }


def _taxonomic(inds: list[Individual]) -> list[dict]:
    taxa: dict[str, dict] = {}
    for ind in inds:
        if ind.scientific_name and ind.scientific_name not in taxa:
            taxon = {"scientificName": ind.scientific_name}
            if ind.taxon_id:
                taxon["taxonID"] = ind.taxon_id
            if ind.taxon_rank in (
                "kingdom",
                "phylum",
                "class",
                "order",
                "family",
                "genus",
                "species",
                "subspecies",
            ):
                taxon["taxonRank"] = ind.taxon_rank
            if ind.kingdom:
                taxon["kingdom"] = ind.kingdom
            taxa[ind.scientific_name] = taxon
    return sorted(taxa.values(), key=lambda t: t["scientificName"])


def _contributors(settings: ExportSettings) -> list[dict]:
    contact = {
        "title": settings.contact_name or settings.organisation or "Sylvan base station",
        "role": "contact",
    }
    if settings.contact_email:
        contact["email"] = settings.contact_email
    if settings.organisation:
        contact["organization"] = settings.organisation
    return [contact, {"title": settings.holder or contact["title"], "role": "rightsHolder"}]


def datapackage(
    settings: ExportSettings, package_id: str, deployments: list[Deployment], inds: list[Individual], now: str
) -> dict:
    """The ``datapackage.json`` descriptor."""
    west, east = min(d.lon_deg for d in deployments), max(d.lon_deg for d in deployments)
    south, north = min(d.lat_deg for d in deployments), max(d.lat_deg for d in deployments)
    licence = {"name": settings.licence, "path": settings.licence_url}
    return {
        "profile": PROFILE_URL,
        "name": f"sylvan-{package_id}",
        "id": package_id,
        "created": now,
        "title": settings.title,
        "contributors": _contributors(settings),
        "description": f"{len(inds)} individuals seen by autonomous survey drones on {len(deployments)} "
        "deployments (flights), reviewed at a Sylvan base station.",
        "sources": [{"title": "Sylvan base station"}],
        "licenses": [{**licence, "scope": "data"}, {**licence, "scope": "media"}],
        "project": {
            "id": package_id,
            "title": settings.title,
            "description": "Drone surveys: each flight covers a planned area on parallel lines; an onboard "
            "detector photographs the organisms it finds and follows each as one individual.",
            "samplingDesign": "opportunistic",
            "captureMethod": ["activityDetection"],
            "individualAnimals": False,
            "observationLevel": ["event"],
        },
        "spatial": {
            "type": "Polygon",
            "bbox": [west, south, east, north],
            "coordinates": [[[west, south], [east, south], [east, north], [west, north], [west, south]]],
        },
        "temporal": {
            "start": min(d.start for d in deployments).date().isoformat(),
            "end": max(d.end for d in deployments).date().isoformat(),
        },
        "taxonomic": _taxonomic(inds),
        "resources": [
            {
                "name": table,
                "path": f"{table}.csv",
                "profile": "tabular-data-resource",
                "format": "csv",
                "mediatype": "text/csv",
                "encoding": "utf-8",
                "schema": schema_url(table),
            }
            for table in TABLES
        ],
    }


def build_camtrap_dp(store, settings: ExportSettings | None = None) -> bytes:
    """The Camtrap DP package as zip bytes: datapackage.json, the three tables, media/.

    Args:
        store: the station's :class:`~mission.station.store.StationStore`.
        settings: the export's metadata (default: the store's settings).

    Raises:
        NothingToExportError: no deployment (no flight with a place, no individual) to publish.
        ExportError: a stored setting is invalid.
    """
    settings = settings or ExportSettings.from_store(store)
    inds = collect(store)
    deployments, deployment_of = build_deployments(store, inds)
    if not deployments:
        raise NothingToExportError(
            "nothing to publish: no flight and no individual neither rejected nor merged"
        )
    media = []
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for photo, ind in archive_photos(archive, store, inds):
            media.append(
                {
                    "mediaID": photo.media_id,
                    "deploymentID": deployment_of[ind.sighting_id],
                    "captureMethod": "activityDetection",
                    "timestamp": utc_text(photo.taken),
                    "filePath": photo.archive_path,
                    "filePublic": "true",
                    "fileName": photo.archive_path.rsplit("/", 1)[-1],
                    "fileMediatype": "image/jpeg",
                    "mediaComments": f"{photo.title}; individual {ind.sighting_id}",
                }
            )
        media.sort(key=lambda row: (row["deploymentID"], row["timestamp"], row["mediaID"]))
        observations = [_observation_row(ind, deployment_of[ind.sighting_id]) for ind in inds]
        archive.writestr("deployments.csv", _csv("deployments", [_deployment_row(d) for d in deployments]))
        archive.writestr("media.csv", _csv("media", media))
        archive.writestr("observations.csv", _csv("observations", observations))
        descriptor = datapackage(settings, dataset_id(store), deployments, inds, utc_text_now())
        archive.writestr("datapackage.json", json.dumps(descriptor, indent=2, ensure_ascii=False) + "\n")
    return buffer.getvalue()


def utc_text_now() -> str:
    """The station's time now, as Camtrap DP's ``created`` (whole seconds, ``Z``)."""
    return utc_now_iso()[:19] + "Z"

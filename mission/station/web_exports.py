"""The export routes: the Darwin Core Archive, the Camtrap DP package and the occurrence CSV as downloads,
and the photos at the stable paths the archives' media identifiers name.

Every route is behind the app's login wall, ``/media/`` included: a public base URL makes the identifiers
absolute, but fetching them needs a session (a public dataset's images need the archive's own copies, or a
proxy that serves ``/media/`` publicly). The downloads use the export settings stored in the station
(:class:`~mission.station.exports.ExportSettings`, written by ``sylvan station export``).
"""

from __future__ import annotations

from flask import Blueprint, Response, jsonify

from mission.link.packet import MAX_PART_INDEX
from mission.station.exports import (
    ExportError,
    ExportSettings,
    NothingToExportError,
    build_camtrap_dp,
    build_csv,
    build_dwca,
)
from mission.station.store import StationStore


def exports_blueprint(store: StationStore) -> Blueprint:
    """The export and media routes over ``store`` (behind the app's login wall)."""
    bp = Blueprint("exports", __name__)

    def download(build, mimetype: str, filename: str):
        try:
            body = build(store, ExportSettings.from_store(store))
        except NothingToExportError as error:
            return jsonify(error=str(error)), 409
        except ExportError as error:
            return jsonify(error=f"export settings: {error}"), 500
        return Response(
            body, mimetype=mimetype, headers={"Content-Disposition": f"attachment; filename={filename}"}
        )

    @bp.get("/export/dwca.zip")
    def export_dwca():
        return download(build_dwca, "application/zip", "sylvan-dwca.zip")

    @bp.get("/export/camtrap-dp.zip")
    def export_camtrap_dp():
        return download(build_camtrap_dp, "application/zip", "sylvan-camtrap-dp.zip")

    @bp.get("/export/occurrences.csv")
    def export_csv():
        return download(build_csv, "text/csv", "sylvan-occurrences.csv")

    @bp.get("/media/<link_id>/<int:part_index>.jpg")
    def media(link_id: str, part_index: int):
        data = store.get_image(link_id, part_index) if part_index <= MAX_PART_INDEX else None
        if data is None:
            return jsonify(error="no such photo"), 404
        return Response(data, mimetype="image/jpeg")

    return bp

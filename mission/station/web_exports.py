"""The export routes: the Darwin Core Archive and the occurrence CSV, as downloads."""

from __future__ import annotations

from flask import Blueprint, Response

from mission.station.exports import build_csv, build_dwca
from mission.station.store import StationStore


def exports_blueprint(store: StationStore) -> Blueprint:
    """The export routes over ``store`` (behind the app's login wall)."""
    bp = Blueprint("exports", __name__)

    @bp.get("/export/dwca.zip")
    def export_dwca():
        return Response(
            build_dwca(store), mimetype="application/zip",
            headers={"Content-Disposition": "attachment; filename=sylvan-dwca.zip"},
        )  # fmt: skip

    @bp.get("/export/occurrences.csv")
    def export_csv():
        return Response(build_csv(store), mimetype="text/csv")

    return bp

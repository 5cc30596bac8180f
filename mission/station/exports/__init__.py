"""Exports a biologist can publish or open: a Darwin Core Archive for GBIF (:mod:`.dwca`), a Camtrap DP
package (:mod:`.camtrap_dp`) and an occurrence CSV for spreadsheets (:mod:`.occurrence_csv`).

All three read the same published individuals (:mod:`.records`: one per individual neither rejected nor
merged, named from the catalogue, free text neutralised against spreadsheet formulas) and the same
metadata (:class:`.settings.ExportSettings`: the station's settings, overridden per export).
"""

from __future__ import annotations

from mission.station.exports.camtrap_dp import build_camtrap_dp
from mission.station.exports.dwca import NothingToExportError, build_dwca
from mission.station.exports.occurrence_csv import build_csv
from mission.station.exports.settings import ExportError, ExportSettings

FORMATS = ("dwca", "camtrap-dp", "csv")
__all__ = [
    "FORMATS",
    "ExportError",
    "ExportSettings",
    "NothingToExportError",
    "build_camtrap_dp",
    "build_csv",
    "build_dwca",
    "build_export",
]


def build_export(store, export_format: str, settings: ExportSettings | None = None) -> bytes:
    """One export as bytes: ``dwca`` and ``camtrap-dp`` are zip archives, ``csv`` UTF-8 text.

    Raises:
        ExportError: an unknown format or an invalid setting.
        NothingToExportError: nothing to publish (the archives; the CSV is then its header).
    """
    if export_format == "dwca":
        return build_dwca(store, settings)
    if export_format == "camtrap-dp":
        return build_camtrap_dp(store, settings)
    if export_format == "csv":
        return build_csv(store, settings).encode()
    raise ExportError(f"unknown export format {export_format!r}; expected one of {', '.join(FORMATS)}")

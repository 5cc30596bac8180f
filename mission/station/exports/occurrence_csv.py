"""The occurrences as one CSV for a spreadsheet: Darwin Core column names, every published individual.

Unlike the Darwin Core Archive, it keeps the possible new species no reviewer has confirmed (empty
``scientificName``, a remark saying so): it is the working list, not the publication. Every text cell is
neutralised against spreadsheet formula injection (OWASP: a leading apostrophe before ``= + - @``, tab or
carriage return); the coordinate columns are numbers the export formats itself and stay as they are.
"""

from __future__ import annotations

import csv
import io

from mission.station.exports.dwca import OCCURRENCE_TERMS, occurrence_row
from mission.station.exports.records import collect, neutralise
from mission.station.exports.settings import ExportSettings

NUMERIC_COLUMNS = ("decimalLatitude", "decimalLongitude")


def build_csv(store, settings: ExportSettings | None = None) -> str:
    """The occurrences as CSV text (header only when there are none).

    Args:
        store: the station's :class:`~mission.station.store.StationStore`.
        settings: the export's metadata (default: the store's settings).
    """
    settings = settings or ExportSettings.from_store(store)
    names = [term for term, _ in OCCURRENCE_TERMS]
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for ind in collect(store):
        row = occurrence_row(ind, settings)
        writer.writerow({k: v if k in NUMERIC_COLUMNS else neutralise(v) for k, v in row.items()})
    return out.getvalue()

"""The sightings part of the flight report: what the Spotter sent, what the station got, against the truth.

A sighting here is one individual in its latest state (its first record with the updates queued after it).
:func:`summarise_sightings` compares each sighting with the world's true specimens (the simulator knows them):
its georeferencing error is the horizontal distance (m, ENU) to the nearest true specimen of the species it
was labelled with, or, for a sighting flagged novel, to the nearest specimen of a species the catalogue
does not hold. The nearest specimen of any species says what was most likely seen. Seen from the specimens:
the nearest sighting of each (any label, and correctly labelled), so false detections elsewhere do not hide
how well the organisms that were found are placed. :func:`draw_sightings` puts both on a map axis,
:func:`markdown_lines` writes the report section.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from detection.runtime.sighting import SightingMetadata
from mapping.frames import LocalTangentPlane


@dataclass
class SightingRow:
    """One sighting in the report; positions ENU (m), distances horizontal (m)."""

    sighting_id: str
    t_s: float
    position_world_m: list[float]
    uncertainty_m: float
    novel: bool
    species_id: str | None
    delivered: bool
    nearest_species: str | None
    nearest_distance_m: float | None
    georef_error_m: float | None  # to the nearest specimen of its label (novel: of a non-catalogue species)


@dataclass
class SightingsSummary:
    """The report.json ``sightings`` object."""

    count: int
    novel: int
    known: int
    by_species: dict[str, int]
    delivered: int
    undelivered: list[str]
    pending_parts: int
    drain_wait_s: float
    georef_error_median_m: float | None
    georef_error_max_m: float | None
    specimens_in_world: int
    specimens_sighted: int  # true specimens with a sighting (any label) within 3 m
    near_a_specimen: int  # sightings within 3 m of a true specimen (the rest are false detections)
    specimens_labelled: int  # true specimens with a correctly labelled sighting within 3 m
    specimen_error_median_m: float | None  # median over sighted specimens of the nearest sighting's distance
    station_url: str
    station_db: str
    station_login_file: str
    detector: dict = field(default_factory=dict)
    link: dict = field(default_factory=dict)
    items: list[SightingRow] = field(default_factory=list)
    specimens: list[dict] = field(default_factory=list)  # truth: species_id, position_world_m, height_m...
    individuals: dict = field(
        default_factory=dict
    )  # mission.simulated.individuals_report (report.json's own key)

    def to_dict(self) -> dict:
        return asdict(self)


SIGHTED_WITHIN_M = 3.0


def summarise_sightings(
    sightings: list[SightingMetadata],
    delivered_ids: list[str],
    specimens: list,
    home: LocalTangentPlane,
    catalogue_species: set[str],
    *,
    undelivered: list[str] = (),
    pending_parts: int = 0,
    drain_wait_s: float = 0.0,
    station_url: str = "",
    station_db: str = "",
    station_login_file: str = "",
    detector: dict | None = None,
    link: dict | None = None,
    individuals: dict | None = None,
) -> SightingsSummary:
    """Matches the sightings to the true specimens.

    Args:
        sightings: the individuals the outbox queued, each in its latest state.
        delivered_ids: the ids the station acknowledged in full.
        specimens: the world's specimen objects (``species_id``, ``position_world_m``: ENU base, m).
        home: the tangent plane of the ENU frame (sightings carry WGS84).
        catalogue_species: species ids the drone's catalogue knows.
    """
    truth_xy = np.array([o.position_world_m[:2] for o in specimens], float).reshape(-1, 2)
    truth_species = [o.species_id for o in specimens]
    delivered = set(delivered_ids)
    rows, near = [], 0
    for m in sightings:
        p = home.to_enu(m.lat_deg, m.lon_deg, m.alt_m)
        d = np.linalg.norm(truth_xy - p[:2], axis=1) if len(truth_xy) else np.zeros(0)
        nearest = int(np.argmin(d)) if len(d) else None
        near += int(nearest is not None and d[nearest] <= SIGHTED_WITHIN_M)

        def wanted(species: str, m=m) -> bool:
            return species not in catalogue_species if m.novel else species == m.species_id

        same = [d[k] for k, sp in enumerate(truth_species) if wanted(sp)]
        rows.append(
            SightingRow(
                sighting_id=m.sighting_id,
                t_s=m.t_ns * 1e-9,
                position_world_m=[float(v) for v in p],
                uncertainty_m=float(m.uncertainty_m),
                novel=bool(m.novel),
                species_id=m.species_id,
                delivered=m.sighting_id in delivered,
                nearest_species=truth_species[nearest] if nearest is not None else None,
                nearest_distance_m=float(d[nearest]) if nearest is not None else None,
                georef_error_m=float(min(same)) if same else None,
            )
        )
    errors = [r.georef_error_m for r in rows if r.georef_error_m is not None]
    truth = []
    for o, xy in zip(specimens, truth_xy, strict=True):
        known = o.species_id in catalogue_species
        d_any = [float(np.linalg.norm(np.array(r.position_world_m[:2]) - xy)) for r in rows]
        d_right = [
            d
            for d, r in zip(d_any, rows, strict=True)
            if (r.novel if not known else (not r.novel and r.species_id == o.species_id))
        ]
        truth.append(
            {
                "species_id": o.species_id,
                "position_world_m": [float(v) for v in o.position_world_m],
                "in_catalogue": known,
                "height_m": float(o.height_m),
                "nearest_sighting_m": min(d_any, default=None),
                "nearest_correct_sighting_m": min(d_right, default=None),
            }
        )
    sighted_errors = [
        t["nearest_sighting_m"] for t in truth if t["nearest_sighting_m"] is not None
        and t["nearest_sighting_m"] <= SIGHTED_WITHIN_M
    ]  # fmt: skip
    by_species: dict[str, int] = {}
    for r in rows:
        label = "novel" if r.novel else str(r.species_id)
        by_species[label] = by_species.get(label, 0) + 1
    return SightingsSummary(
        count=len(rows),
        novel=sum(r.novel for r in rows),
        known=sum(not r.novel for r in rows),
        by_species=dict(sorted(by_species.items())),
        delivered=sum(r.delivered for r in rows),
        undelivered=list(undelivered),
        pending_parts=int(pending_parts),
        drain_wait_s=float(drain_wait_s),
        georef_error_median_m=float(np.median(errors)) if errors else None,
        georef_error_max_m=float(max(errors)) if errors else None,
        specimens_in_world=len(specimens),
        specimens_sighted=len(sighted_errors),
        near_a_specimen=near,
        specimens_labelled=sum(
            t["nearest_correct_sighting_m"] is not None
            and t["nearest_correct_sighting_m"] <= SIGHTED_WITHIN_M
            for t in truth
        ),
        specimen_error_median_m=float(np.median(sighted_errors)) if sighted_errors else None,
        station_url=station_url,
        station_db=station_db,
        station_login_file=station_login_file,
        detector=dict(detector or {}),
        link=dict(link or {}),
        items=rows,
        specimens=truth,
        individuals=dict(individuals or {}),
    )


def draw_sightings(ax, summary: SightingsSummary) -> None:
    """True specimens (stars: green in the catalogue, orange not) and sightings (squares: novel)."""
    for k, spec in enumerate(summary.specimens):
        x, y = spec["position_world_m"][:2]
        colour = "tab:green" if spec["in_catalogue"] else "tab:orange"
        ax.plot(x, y, "*", ms=11, color=colour, mec="k", mew=0.5, label="true specimen" if k == 0 else None)
        ax.annotate(
            spec["species_id"].split(":")[-1], (x, y), fontsize=6, xytext=(4, 4), textcoords="offset points"
        )
    for k, row in enumerate(summary.items):
        x, y = row.position_world_m[:2]
        ax.plot(
            x,
            y,
            "s" if row.novel else "o",
            ms=6,
            mfc="none",
            mec="tab:purple" if row.delivered else "tab:red",
            mew=1.5,
            label="sighting (square: novel; red: undelivered)" if k == 0 else None,
        )


def _fmt(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def markdown_lines(summary: SightingsSummary | None) -> list[str]:
    """The report.md section on sightings and the station."""
    if summary is None:
        return ["## Sightings", "", "Flown without the detector and station (`--no-station`).", ""]
    s = summary
    species = ", ".join(f"{k} {v}" for k, v in s.by_species.items()) or "none"
    det = s.detector
    lines = [
        "## Sightings and the base station",
        "",
        f"- sightings: **{s.count}** ({s.novel} possible new species, {s.known} known: {species})",
        f"- delivered to the station: **{s.delivered} of {s.count}**"
        + (
            f"; still undelivered: {len(s.undelivered)} ({s.pending_parts} parts)"
            if s.undelivered
            else f" (link drained in {s.drain_wait_s:.1f} s after landing)"
        ),
        f"- georeferencing error against the nearest true specimen of the labelled species: median "
        f"{_fmt(s.georef_error_median_m)} m, max {_fmt(s.georef_error_max_m)} m",
        f"- true specimens in the world: {s.specimens_in_world}; sighted (a sighting within "
        f"{SIGHTED_WITHIN_M:.0f} m): {s.specimens_sighted}, of which correctly labelled: "
        f"{s.specimens_labelled}; nearest sighting of each sighted specimen: median "
        f"{_fmt(s.specimen_error_median_m)} m",
        f"- sightings within {SIGHTED_WITHIN_M:.0f} m of a true specimen: {s.near_a_specimen} of {s.count} "
        "(the others are false detections)",
        f"- detector: {det.get('frames_detected', 0)} frames, "
        f"{_fmt(det.get('wall_ms_per_frame'), 1)} ms wall and {_fmt(det.get('cpu_ms_per_frame'), 1)} ms CPU "
        f"per frame; updates of individuals already reported: {det.get('updates_queued', 0)}",
        f"- station: review page {s.station_url} (served during the flight; reopen with "
        f"`sylvan station --db {s.station_db}`), login in `{s.station_login_file}`",
        "",
    ]
    if s.items:
        lines += [
            "| sighting | t (s) | east, north (m) | ± (m) | label | nearest true specimen | error (m) "
            "| delivered |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in s.items:
            label = "possible new species" if r.novel else str(r.species_id)
            nearest = (
                f"{r.nearest_species} at {_fmt(r.nearest_distance_m, 1)} m" if r.nearest_species else "none"
            )
            east, north = r.position_world_m[:2]
            cells = [
                r.sighting_id[:8],
                f"{r.t_s:.1f}",
                f"{east:.1f}, {north:.1f}",
                f"{r.uncertainty_m:.1f}",
                label,
                nearest,
                _fmt(r.georef_error_m),
                "yes" if r.delivered else "no",
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines

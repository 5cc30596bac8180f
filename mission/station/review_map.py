"""The review pages' map of a flight: its survey area and track as the base layer, individuals coloured by
species, drawn as SVG by the template (no tiles: the station works offline).

:func:`flight_map` turns WGS84 positions into the template's picture coordinates (local ENU metres,
north up, one scale for both axes); it knows nothing of HTML, so every name it passes on is escaped by the
template.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.frames import LocalTangentPlane

# Distinguishable on the map's pale ground; a species keeps its colour across the pages of one query.
PALETTE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#17becf", "#bcbd22", "#7f7f7f",
    "#393b79", "#637939", "#8c6d31",
)  # fmt: skip
NOVEL_COLOUR = "#e377c2"  # possible new species: one colour for all, whatever the nearest guess
MARGIN_PX = 14


@dataclass
class MapPoint:
    """An individual on the map (``x``, ``y``, ``radius`` in picture pixels)."""

    sighting_id: str
    x: float
    y: float
    radius: float
    colour: str
    title: str
    current: bool = False


@dataclass
class FlightMap:
    """What the template draws: ``area`` and ``track`` as SVG point lists ("x,y x,y"), the points, the
    legend (colour, name) and a scale bar of ``bar_m`` metres ``bar_px`` long."""

    width: int
    height: int
    area: str = ""
    track: str = ""
    points: list[MapPoint] = field(default_factory=list)
    legend: list[tuple[str, str]] = field(default_factory=list)
    bar_m: float = 0.0
    bar_px: float = 0.0


def species_colours(keys: list[str]) -> dict[str, str]:
    """A colour per species key (sorted, so a species keeps its colour on every page of a query)."""
    return {key: PALETTE[i % len(PALETTE)] for i, key in enumerate(sorted(set(keys)))}


def flight_map(
    individuals: list[dict], flight: dict | None = None, current: str | None = None, size_px: int = 420
) -> FlightMap | None:
    """The map of ``individuals`` over ``flight``'s survey area and track.

    Args:
        individuals: dicts with ``sighting_id``, ``lat_deg``, ``lon_deg``, ``uncertainty_m`` (95 % radius,
            m), ``novel``, ``species_key`` (what colours it) and ``species_label`` (the legend's name).
        flight: a flight as :meth:`~mission.station.store.StationStore.get_flight` gives it
            (``area_latlon_deg`` and ``track_latlon_deg``: ``[[lat, lon], ...]``), or None.
        current: the individual drawn highlighted (its own page).
        size_px: the longer side of the picture.

    Returns:
        None when there is nothing to draw.
    """
    area = [tuple(p) for p in (flight or {}).get("area_latlon_deg") or []]
    track = [tuple(p) for p in (flight or {}).get("track_latlon_deg") or []]
    located = [s for s in individuals if math.isfinite(s["lat_deg"]) and math.isfinite(s["lon_deg"])]
    every = area + track + [(s["lat_deg"], s["lon_deg"]) for s in located]
    if not every:
        return None
    lat0, lon0 = float(np.mean([p[0] for p in every])), float(np.mean([p[1] for p in every]))
    plane = LocalTangentPlane(lat0, lon0, 0.0)

    def en(lat: float, lon: float) -> tuple[float, float]:
        east, north, _ = plane.to_enu(lat, lon, 0.0)
        return float(east), float(north)

    area_en, track_en = [en(*p) for p in area], [en(*p) for p in track]
    points_en = [en(s["lat_deg"], s["lon_deg"]) for s in located]
    reach = [(e, n, s["uncertainty_m"]) for (e, n), s in zip(points_en, located, strict=True)]
    reach += [(e, n, 0.0) for e, n in area_en + track_en]
    east_lo = min(e - min(r, 50.0) for e, _, r in reach)
    east_hi = max(e + min(r, 50.0) for e, _, r in reach)
    north_lo = min(n - min(r, 50.0) for _, n, r in reach)
    north_hi = max(n + min(r, 50.0) for _, n, r in reach)
    span_e, span_n = max(east_hi - east_lo, 10.0), max(north_hi - north_lo, 10.0)
    scale = (size_px - 2 * MARGIN_PX) / max(span_e, span_n)
    width = int(round(span_e * scale + 2 * MARGIN_PX))
    height = int(round(span_n * scale + 2 * MARGIN_PX + 16))  # room for the scale bar

    def xy(east: float, north: float) -> tuple[float, float]:
        return MARGIN_PX + (east - east_lo) * scale, MARGIN_PX + (north_hi - north) * scale

    def svg_points(coords: list[tuple[float, float]]) -> str:
        return " ".join("{:.1f},{:.1f}".format(*xy(e, n)) for e, n in coords)

    colours = species_colours([s["species_key"] for s in located if not s["novel"]])
    out = FlightMap(width, height, area=svg_points(area_en), track=svg_points(track_en))
    for (east, north), s in zip(points_en, located, strict=True):
        x, y = xy(east, north)
        colour = NOVEL_COLOUR if s["novel"] else colours[s["species_key"]]
        out.points.append(
            MapPoint(s["sighting_id"], x, y, s["uncertainty_m"] * scale, colour, s["species_label"],
                     s["sighting_id"] == current)
        )  # fmt: skip
    names = {s["species_key"]: s["species_label"] for s in located if not s["novel"]}
    out.legend = [(colours[key], names[key]) for key in sorted(names, key=names.get)]
    if any(s["novel"] for s in located):
        out.legend.append((NOVEL_COLOUR, "possible new species"))
    out.bar_m = 10 ** math.floor(math.log10(max(span_e, span_n) / 2))
    out.bar_px = out.bar_m * scale
    return out

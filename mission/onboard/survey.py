"""Survey planning: lawnmower (boustrophedon) coverage of a polygon, line spacing from the camera footprint,
and QGC WPL 110 waypoint files.

Frames: polygons and waypoints are world ENU metres (x east, y north); WGS84 polygons are converted with
:class:`mapping.frames.LocalTangentPlane` (the home point is the ENU origin). Altitudes in waypoint files are
relative to home (MAV_FRAME_GLOBAL_RELATIVE_ALT, frame 3), as QGroundControl writes them.

Footprint of a forward camera pitched down by ``pitch_down_deg`` at ``altitude_agl_m``: the optical axis
meets flat ground at the slant range ``h / sin(pitch)`` (capped at the mapping range); the swath there is
``2 * range * tan(hfov / 2)`` wide. Lines are spaced by the swath times ``1 - overlap``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from mapping.errors import ConfigError, MissionError
from mapping.frames import LocalTangentPlane

logger = logging.getLogger(__name__)

QGC_HEADER = "QGC WPL 110"
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3


class PolygonError(MissionError):
    """An unusable survey polygon (empty, degenerate, self-intersecting, non-finite)."""


class WaypointFileError(ConfigError, MissionError):
    """A QGC WPL file that cannot be read; the message names the file and line.

    A :class:`mapping.errors.ConfigError` (bad file contents) that is also a
    :class:`mapping.errors.MissionError` (the plan cannot be flown).
    """


# ------------------------------------------------------------------------------------------- polygons
def _segments_cross(p1, p2, q1, q2) -> bool:
    """Proper or touching intersection of segments p1p2 and q1q2."""

    def orient(a, b, c) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    def on_segment(a, b, c) -> bool:
        return (
            min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12
            and min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12
        )

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 != 0 and d3 * d4 != 0:
        return True
    return (
        (d1 == 0 and on_segment(q1, q2, p1))
        or (d2 == 0 and on_segment(q1, q2, p2))
        or (d3 == 0 and on_segment(p1, p2, q1))
        or (d4 == 0 and on_segment(p1, p2, q2))
    )


def polygon_area_m2(polygon_xy: np.ndarray) -> float:
    """Signed shoelace area (positive counter-clockwise)."""
    x, y = np.asarray(polygon_xy, dtype=float).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def validate_polygon(polygon_xy, name: str = "polygon") -> np.ndarray:
    """Checks a simple polygon and returns it as (N, 2) floats without a repeated closing vertex.

    Raises:
        PolygonError: fewer than 3 distinct vertices, non-finite values, zero area, or crossing edges
            (the message names the two edges).
    """
    points = np.asarray(polygon_xy, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise PolygonError(f"{name}: expected a list of [x, y] vertices, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise PolygonError(f"{name}: vertices must be finite numbers")
    if len(points) > 1 and np.allclose(points[0], points[-1]):
        points = points[:-1]
    if len(np.unique(np.round(points, 9), axis=0)) < 3:
        raise PolygonError(f"{name}: needs at least 3 distinct vertices, got {len(points)}")
    n = len(points)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbouring edges share a vertex
            if _segments_cross(points[i], points[(i + 1) % n], points[j], points[(j + 1) % n]):
                raise PolygonError(f"{name}: edges {i} and {j} cross (the polygon intersects itself)")
    extent = np.ptp(points, axis=0)
    if abs(polygon_area_m2(points)) <= 1e-9 * max(float(extent[0] * extent[1]), 1e-300):
        raise PolygonError(f"{name}: has zero area (its vertices are collinear)")
    return points


def point_in_polygon(polygon_xy: np.ndarray, x_m: float, y_m: float) -> bool:
    """Even-odd rule."""
    poly = np.asarray(polygon_xy, dtype=float)
    inside = False
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if (y1 > y_m) != (y2 > y_m) and x_m < (x2 - x1) * (y_m - y1) / (y2 - y1) + x1:
            inside = not inside
    return inside


# ------------------------------------------------------------------------------------------ footprint
def footprint_width_m(
    altitude_agl_m: float, hfov_deg: float, pitch_down_deg: float, max_range_m: float = 15.0
) -> float:
    """Swath width of a forward camera where its optical axis meets the ground (see the module docstring)."""
    if altitude_agl_m <= 0 or not 0 < hfov_deg < 180:
        raise ValueError("altitude_agl_m must be > 0 and hfov_deg in (0, 180)")
    pitch = np.radians(pitch_down_deg)
    slant = max_range_m if pitch <= 0 else min(max_range_m, altitude_agl_m / np.sin(pitch))
    return float(2.0 * slant * np.tan(np.radians(hfov_deg) / 2.0))


def line_spacing_m(footprint_m: float, overlap: float) -> float:
    """Distance between neighbouring lines for a swath and an overlap fraction in [0, 1)."""
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    return float(footprint_m * (1.0 - overlap))


# ------------------------------------------------------------------------------------------ lawnmower
@dataclass(frozen=True, slots=True)
class SurveyLine:
    """One pass: from start to end (world ENU x, y, metres)."""

    start_xy_m: tuple[float, float]
    end_xy_m: tuple[float, float]


def _longest_edge_angle(polygon: np.ndarray) -> float:
    edges = np.roll(polygon, -1, axis=0) - polygon
    k = int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))
    return float(np.arctan2(edges[k, 1], edges[k, 0]))


def lawnmower(
    polygon_xy, spacing_m: float, sweep_angle_rad: float | None = None, inset_m: float = 0.0
) -> list[SurveyLine]:
    """Boustrophedon lines covering a simple polygon.

    Args:
        polygon_xy: (N, 2) vertices, world ENU metres (validated with :func:`validate_polygon`).
        spacing_m: distance between lines (> 0).
        sweep_angle_rad: direction of the lines (ENU, CCW from east); default along the longest edge.
        inset_m: the lines start and end this far inside the boundary.

    Returns:
        Lines in flying order, alternating direction. A concave polygon can give several segments per
        sweep; they are flown in order along the sweep.
    """
    polygon = validate_polygon(polygon_xy)
    if not spacing_m > 0:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m}")
    angle = _longest_edge_angle(polygon) if sweep_angle_rad is None else float(sweep_angle_rad)
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, s], [-s, c]])  # world -> sweep frame (lines along +u)
    local = polygon @ R.T
    vmin, vmax = local[:, 1].min(), local[:, 1].max()
    # Each line covers +-spacing/2: ceil(width / spacing) lines, centred across the polygon.
    count = max(1, int(np.ceil((vmax - vmin) / spacing_m - 1e-9)))
    offset = 0.5 * ((vmax - vmin) - (count - 1) * spacing_m)
    lines: list[SurveyLine] = []
    forward = True
    edges = list(zip(local, np.roll(local, -1, axis=0), strict=True))
    for k in range(count):
        v = vmin + offset + k * spacing_m
        crossings = []
        for (u1, v1), (u2, v2) in edges:
            if (v1 > v) != (v2 > v):
                crossings.append(u1 + (v - v1) * (u2 - u1) / (v2 - v1))
        crossings.sort()
        segments = [
            (a + inset_m, b - inset_m)
            for a, b in zip(crossings[::2], crossings[1::2], strict=False)
            if b - a > 2 * inset_m
        ]
        if not forward:
            segments = [(b, a) for a, b in reversed(segments)]
        for a, b in segments:
            start = R.T @ np.array([a, v])
            end = R.T @ np.array([b, v])
            lines.append(SurveyLine((float(start[0]), float(start[1])), (float(end[0]), float(end[1]))))
        forward = not forward
    return lines


def lawnmower_rectangle(
    xmin_m: float, xmax_m: float, ymin_m: float, ymax_m: float, spacing_m: float
) -> list[SurveyLine]:
    """Lines along x (east) across an axis-aligned rectangle, anchored on its southern edge.

    The first line lies on ``y = ymin_m`` and is flown east; the others follow every ``spacing_m`` north,
    alternating direction, the last within ``spacing_m`` of ``ymax_m``. They are the lines
    :func:`lawnmower` lays over the band their swaths (``spacing_m`` wide each) cover.
    """
    if not spacing_m > 0:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m}")
    count = int(np.floor((ymax_m - ymin_m) / spacing_m + 1e-9)) + 1
    south, north = ymin_m - spacing_m / 2.0, ymin_m + (count - 0.5) * spacing_m
    band = [(xmin_m, south), (xmax_m, south), (xmax_m, north), (xmin_m, north)]
    return lawnmower(band, spacing_m, sweep_angle_rad=0.0)


def lines_to_waypoints(lines: list[SurveyLine]) -> np.ndarray:
    """(2 * lines, 2) waypoints: each line's start then end."""
    if not lines:
        return np.zeros((0, 2))
    return np.array([p for line in lines for p in (line.start_xy_m, line.end_xy_m)], dtype=float)


@dataclass(frozen=True, slots=True)
class Route:
    """Waypoints given one by one (a plan file, a point to inspect) instead of planned over an area.

    Attributes:
        points: (N, 2): ENU ``[x_m, y_m]`` about home (``frame="enu"``) or WGS84 ``[lat_deg, lon_deg]``.
        frame: ``"enu"`` or ``"wgs84"``.
    """

    points: tuple[tuple[float, float], ...]
    frame: Literal["enu", "wgs84"] = "enu"

    def xy_enu_m(self, home: LocalTangentPlane | None) -> np.ndarray:
        """(N, 2) world ENU metres (``home`` is needed for a WGS84 route).

        Raises:
            MissionError: a WGS84 route without ``home``.
        """
        points = np.asarray(self.points, dtype=float).reshape(-1, 2)
        if self.frame == "enu":
            return points
        if home is None:
            raise MissionError("route: a wgs84 route needs the home position")
        return wgs84_polygon_to_enu(points, home)


def wgs84_polygon_to_enu(vertices_lat_lon_deg, home: LocalTangentPlane) -> np.ndarray:
    """(N, 2) lat/lon degrees -> (N, 2) ENU x, y metres about ``home``."""
    alt0 = home.to_wgs84(np.zeros(3))[2]
    points = np.asarray(vertices_lat_lon_deg, dtype=float).reshape(-1, 2)
    return np.array([home.to_enu(float(lat), float(lon), alt0)[:2] for lat, lon in points]).reshape(-1, 2)


# -------------------------------------------------------------------------------------- QGC WPL 110
@dataclass(frozen=True, slots=True)
class WplItem:
    """One line of a QGC WPL 110 file (MAVLink MISSION_ITEM fields)."""

    seq: int
    current: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    autocontinue: int = 1


def write_qgc_wpl(
    path: str | Path,
    waypoints_enu_m: np.ndarray,
    home: LocalTangentPlane,
    altitude_rel_m: float | np.ndarray,
) -> list[WplItem]:
    """Writes home (item 0, absolute altitude) then one NAV_WAYPOINT per ENU point (relative altitude)."""
    points = np.asarray(waypoints_enu_m, dtype=float).reshape(-1, 2)
    altitudes = np.broadcast_to(np.asarray(altitude_rel_m, dtype=float), (len(points),))
    lat0, lon0, alt0 = home.to_wgs84(np.zeros(3))
    items = [WplItem(0, 1, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), lat0, lon0, alt0)]
    for k, ((x, y), alt) in enumerate(zip(points, altitudes, strict=True), start=1):
        lat, lon, _ = home.to_wgs84(np.array([x, y, 0.0]))
        items.append(
            WplItem(k, 0, MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), lat, lon, alt)
        )
    lines = [QGC_HEADER]
    for it in items:
        fields = [it.seq, it.current, it.frame, it.command, *it.params]
        lines.append(
            "\t".join(str(v) for v in fields)
            + f"\t{it.latitude_deg:.8f}\t{it.longitude_deg:.8f}\t{it.altitude_m:.6f}\t{it.autocontinue}"
        )
    Path(path).write_text("\n".join(lines) + "\n")
    return items


def read_qgc_wpl(path: str | Path) -> list[WplItem]:
    """Reads a QGC WPL 110 file.

    Raises:
        WaypointFileError: missing file, wrong header, or a line without 12 valid fields (names the line).
    """
    path = Path(path)
    if not path.is_file():
        raise WaypointFileError(f"{path}: no such file")
    text = path.read_text(errors="replace").splitlines()
    if not text or text[0].strip() != QGC_HEADER:
        raise WaypointFileError(f"{path}:1: expected the header {QGC_HEADER!r}")
    items = []
    for number, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        fields = line.split("\t") if "\t" in line else line.split()
        if len(fields) != 12:
            raise WaypointFileError(f"{path}:{number}: expected 12 fields, got {len(fields)}")
        try:
            seq, current, frame, command = (int(f) for f in fields[:4])
            p1, p2, p3, p4, lat, lon, alt = (float(f) for f in fields[4:11])
            auto = int(fields[11])
        except ValueError as error:
            raise WaypointFileError(f"{path}:{number}: {error}") from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and np.isfinite(alt)):
            raise WaypointFileError(f"{path}:{number}: latitude/longitude/altitude out of range")
        items.append(WplItem(seq, current, frame, command, (p1, p2, p3, p4), lat, lon, alt, auto))
    return items


def wpl_route(items: list[WplItem]) -> tuple[Route, np.ndarray]:
    """The NAV_WAYPOINT items after the home item as a WGS84 route and their altitudes above home (m).

    Altitudes in MAV_FRAME_GLOBAL_RELATIVE_ALT are taken as they are; absolute ones (MAV_FRAME_GLOBAL) less
    the home item's altitude (item 0, as QGroundControl writes it).

    Raises:
        WaypointFileError: no home item, or no NAV_WAYPOINT after it.
    """
    home = next((it for it in items if it.seq == 0), None)
    if home is None:
        raise WaypointFileError("the plan has no home item (seq 0)")
    points, altitudes = [], []
    for it in items:
        if it.seq == 0 or it.command != MAV_CMD_NAV_WAYPOINT:
            continue
        points.append((it.latitude_deg, it.longitude_deg))
        rel = it.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT
        altitudes.append(it.altitude_m if rel else it.altitude_m - home.altitude_m)
    if not points:
        raise WaypointFileError("the plan has no NAV_WAYPOINT (16) item after home")
    return Route(tuple(points), "wgs84"), np.array(altitudes)


def wpl_to_enu(items: list[WplItem], home: LocalTangentPlane) -> np.ndarray:
    """The NAV_WAYPOINT items after the home item as (N, 3) ENU (x, y, altitude above home)."""
    out = []
    for it in items:
        if it.seq == 0 or it.command != MAV_CMD_NAV_WAYPOINT:
            continue
        xy = home.to_enu(it.latitude_deg, it.longitude_deg, 0.0)[:2]
        if it.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT:
            z = it.altitude_m
        else:
            z = it.altitude_m - home.to_wgs84(np.zeros(3))[2]
        out.append([xy[0], xy[1], z])
    return np.array(out).reshape(-1, 3)

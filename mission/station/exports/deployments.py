"""Camtrap DP deployments from flights: where and when a drone's camera was looking.

One deployment per flight in the ``flights`` table (its id the flight id): placed at the centroid of its
survey area (``metadata.area_latlon_deg``, ``[[lat, lon], ...]``), else of its track
(``track_latlon_deg``), else of its individuals; ``coordinateUncertainty`` is the radius (m, rounded up) of
the circle about that point holding the area (or track, or individuals); start and end are the flight's,
widened to hold every event seen on it. An individual without a known flight (older data: ``flight_id``
NULL, or a flight not received) belongs to one deployment per drone per UTC day, ``<drone_id>-<date>``,
placed and timed from those individuals alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from mapping.frames import LocalTangentPlane
from mission.station.exports.records import Individual, neutralise, parse_utc


@dataclass
class Deployment:
    """A Camtrap DP deployment.

    Attributes:
        deployment_id: the flight id, or ``<drone_id>-<YYYY-MM-DD>`` for individuals without a flight.
        drone_id: the drone (Camtrap ``cameraID``).
        lat_deg, lon_deg: WGS84 centre (degrees); ``radius_m`` the circle about it that holds the survey.
        start, end: UTC times the deployment covers.
        from_flight: True for a flight record, False for a drone-day built from its individuals.
    """

    deployment_id: str
    drone_id: str
    lat_deg: float
    lon_deg: float
    radius_m: int
    start: datetime
    end: datetime
    from_flight: bool


def fallback_id(drone_id: str, moment: datetime) -> str:
    """The deployment of a drone's individuals without a flight: one per UTC day."""
    return f"{drone_id}-{moment.date().isoformat()}"


def _centre(points_latlon: list[tuple[float, float]], polygon: bool) -> tuple[float, float, int]:
    """Centre (lat, lon) and covering radius (m, rounded up, >= 1) of points (a polygon's area centroid)."""
    lat0, lon0 = (
        float(np.mean([p[0] for p in points_latlon])),
        float(np.mean([p[1] for p in points_latlon])),
    )
    plane = LocalTangentPlane(lat0, lon0, 0.0)
    xy = np.array([plane.to_enu(lat, lon, 0.0)[:2] for lat, lon in points_latlon])
    centre = xy.mean(axis=0)
    if polygon and len(xy) >= 3:
        x, y = xy[:, 0], xy[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        area = cross.sum() / 2.0
        if abs(area) > 1e-6:  # a degenerate polygon (a line) keeps the vertex mean
            centre = np.array(
                [((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]
            ) / (6.0 * area)
    lat, lon, _ = plane.to_wgs84(np.array([centre[0], centre[1], 0.0]))
    radius = float(np.max(np.hypot(*(xy - centre).T))) if len(xy) else 0.0
    return float(lat), float(lon), max(1, math.ceil(radius))


def build_deployments(store, inds: list[Individual]) -> tuple[list[Deployment], dict[str, str]]:
    """The deployments and each individual's deployment id (by sighting id).

    Args:
        store: the station's store (its flights are read once).
        inds: the published individuals (:func:`~mission.station.exports.records.collect`).
    """
    flights = {f["flight_id"]: f for f in store.flights()}
    of: dict[str, str] = {}
    groups: dict[str, list[Individual]] = {}
    for ind in inds:
        key = ind.flight_id if ind.flight_id in flights else fallback_id(ind.drone_id, ind.time)
        of[ind.sighting_id] = key
        groups.setdefault(key, []).append(ind)
    out = []
    for flight_id, row in flights.items():
        seen = groups.pop(flight_id, [])
        area = [tuple(map(float, p[:2])) for p in row["area_latlon_deg"]]
        track = [tuple(map(float, p[:2])) for p in row["track_latlon_deg"]]
        points = area or track or [(i.lat_deg, i.lon_deg) for i in seen]
        if not points:
            continue  # a flight record with neither area, track nor individuals has no place
        lat, lon, radius = _centre(points, polygon=bool(area))
        start = parse_utc(row["started_utc"])
        end = parse_utc(row["ended_utc"]) if row["ended_utc"] else start
        start = min([start, *(i.event_start for i in seen)])
        end = max([end, start, *(i.event_end for i in seen)])
        out.append(Deployment(flight_id, neutralise(row["drone_id"]), lat, lon, radius, start, end, True))
    for key, seen in groups.items():
        lat, lon, radius = _centre([(i.lat_deg, i.lon_deg) for i in seen], polygon=False)
        radius = max(radius, max(math.ceil(i.uncertainty_m) for i in seen))
        start, end = min(i.event_start for i in seen), max(i.event_end for i in seen)
        out.append(Deployment(key, seen[0].drone_id, lat, lon, radius, start, end, False))
    out.sort(key=lambda d: (d.start, d.deployment_id))
    return out, of

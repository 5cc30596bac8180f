"""The flight's own record for the station: the survey area and the estimated track, as a
:class:`~detection.runtime.sighting.FlightRecord`.

The station draws a flight's map from it (the area and the track under the individuals) and groups the
individuals by flight. The track is the estimated position (never ground truth), decimated to one point per
``spacing_m`` of travel and capped at the record's point limit (every other point dropped when it fills, so a
long flight keeps its whole shape at a coarser spacing).
"""

from __future__ import annotations

import time
import uuid

import numpy as np

from detection.runtime.sighting import MAX_TRACK_POINTS, FlightRecord, utc_iso_from_ns
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState


class FlightTrack:
    """Collects a flight's estimated track and makes its records (revision 0 at take-off, then one per call).

    Args:
        home: the tangent plane of the world ENU frame the states are in.
        area_enu_m: the survey polygon, (N, 2) east/north metres in that frame.
        drone_id: the vehicle's name in its records.
        flight_id: the flight's UUID (default: a new one).
        spacing_m: the least travel (m) between two kept track points.
        max_points: the most track points a record carries.
    """

    def __init__(
        self, home: LocalTangentPlane, area_enu_m, drone_id: str = "drone", flight_id: str | None = None,
        spacing_m: float = 2.0, max_points: int = MAX_TRACK_POINTS,
    ) -> None:  # fmt: skip
        self.home = home
        self.flight_id = flight_id or str(uuid.uuid4())
        self.drone_id = drone_id
        self.spacing_m = spacing_m
        self.max_points = max_points
        self.started_utc = utc_iso_from_ns(time.time_ns())
        self.area_latlon_deg = [self._latlon(east, north) for east, north in np.asarray(area_enu_m)[:, :2]]
        self._track_enu_m: list[np.ndarray] = []
        self._revision = -1

    def _latlon(self, east_m: float, north_m: float) -> list[float]:
        lat, lon, _ = self.home.to_wgs84(np.array([east_m, north_m, 0.0]))
        return [round(float(lat), 7), round(float(lon), 7)]  # 1 cm: finer than the estimate

    def add(self, state: NavState) -> None:
        """Keeps the state's position when it lies ``spacing_m`` from the last one kept (and is finite)."""
        position = np.asarray(state.position_world_m[:2], dtype=float)
        if not np.all(np.isfinite(position)):
            return
        if self._track_enu_m and np.linalg.norm(position - self._track_enu_m[-1]) < self.spacing_m:
            return
        self._track_enu_m.append(position)
        if len(self._track_enu_m) > self.max_points:
            self._track_enu_m = self._track_enu_m[::2]
            self.spacing_m *= 2.0

    def record(self, ended: bool = False) -> FlightRecord:
        """The flight's next revision: its area, the track so far, and its end time when ``ended``."""
        self._revision += 1
        return FlightRecord(
            record_id=str(uuid.uuid4()),
            flight_id=self.flight_id,
            drone_id=self.drone_id,
            revision=self._revision,
            started_utc=self.started_utc,
            ended_utc=utc_iso_from_ns(time.time_ns()) if ended else None,
            area_latlon_deg=self.area_latlon_deg,
            track_latlon_deg=[self._latlon(east, north) for east, north in self._track_enu_m],
        )

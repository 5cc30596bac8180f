"""The mission YAML (area, altitude, speed, catalogue, station, failsafe limits), checked before take-off.

Example::

    area:
      frame: enu            # or wgs84: vertices are [lat_deg, lon_deg]
      vertices: [[-20, -20], [20, -20], [20, 20], [-20, 20]]
    altitude_agl_m: 3.0     # low, under the canopies (see DEFAULT_ALTITUDE_AGL_M)
    speed_mps: 2.0
    overlap: 0.3
    catalogue: null         # species catalogue path (the simulated flight uses the detector's own)
    station: null           # base-station address, e.g. udp:10.0.0.2:14650 (simulated: embedded)
    failsafe: {max_duration_s: 900, battery_budget_s: 1200, estimator_lost_s: 3, link_lost_s: 5,
               action: return}

:func:`load_mission` validates the file (errors name the file and the dotted field); :func:`check_mission`
adds the checks that need the world: the polygon is simple and not empty, no waypoint lies inside a known
obstacle, the flight altitude clears the terrain. Every problem is listed in one
:class:`mapping.errors.MissionError` before take-off.

Loading goes through :mod:`mapping.config`, so a bad field reads ``FILE:LINE: field a.b: message (got v)``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field

from mapping.config import load_yaml_model, validate
from mapping.errors import ConfigError, MissionError
from mapping.frames import LocalTangentPlane
from mission.onboard.survey import PolygonError, validate_polygon, wgs84_polygon_to_enu

# Why 3 m: the forward stereo rig (0.12 m baseline) tracks ground texture well only within ~10-15 m, which
# at the 15 deg camera pitch means flying below ~4 m; the canopy bottoms sit at 1-5 m (trunk tops 3-6 m),
# so at 3 m the vehicle flies among trunks and under most canopies (those lower than 3 m + the mapper's
# 1.5 m ceiling are mapped as obstacles and flown round), above the bushes, rocks and specimens (<= 1.4 m).
DEFAULT_ALTITUDE_AGL_M = 3.0


class MissionFileError(ConfigError, MissionError):
    """A mission file or mapping that cannot be read or has invalid fields (one line per problem).

    A :class:`mapping.errors.ConfigError` (bad file contents) that is also a
    :class:`mapping.errors.MissionError` (the mission cannot be flown).
    """


class AreaConfig(BaseModel):
    """Survey polygon: ENU metres ([x, y]) or WGS84 degrees ([lat, lon])."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frame: Literal["enu", "wgs84"] = "enu"
    vertices: list[tuple[float, float]] = Field(min_length=1)

    @pydantic.field_validator("vertices")
    @classmethod
    def _simple(cls, value):
        try:
            validate_polygon(value, "polygon")
        except PolygonError as error:
            raise ValueError(str(error)) from None
        return value


class FailsafeConfig(BaseModel):
    """Limits that end the survey early (seconds); ``action`` after the hover: return home or land."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_duration_s: float = Field(900.0, gt=0.0)
    battery_budget_s: float = Field(1200.0, gt=0.0, description="flight time the battery allows")
    battery_reserve_fraction: float = Field(0.2, ge=0.0, lt=1.0)
    estimator_lost_s: float = Field(3.0, gt=0.0)
    link_lost_s: float = Field(5.0, gt=0.0)
    hover_s: float = Field(2.0, ge=0.0, description="hover before the action")
    action: Literal["return", "land"] = "return"
    # The vehicle's GUIDED timeout the mission needs (ArduCopter GUID_TIMEOUT, 0.1-5 s). The planner flies at
    # most sqrt(2 a (d - 0.3)) (a = 1.5 m/s^2, d the free distance ahead in the map grown by the 0.35 m
    # safety margin) and the vehicle's velocity loop is first order (0.5 s), so setpoints that stop for any
    # length of time (a stalled companion, a silent link) leave it at most v (T + 0.5 s) further along its
    # last setpoint: with T = 0.3 s that stays within d + 0.35 m for every d (0.17 m to spare at worst),
    # i.e. short of what the map holds, along a straight setpoint. ArduCopter's 3 s default flies up to 7 m
    # blind at 2 m/s, which no braking at 1.5 m/s^2 covers. The in-process vehicle applies it; a real
    # ArduCopter needs GUID_TIMEOUT set to it (the MAVLink link does not set parameters).
    guided_timeout_s: float = Field(0.3, ge=0.1, le=5.0, description="vehicle stops without setpoints")


class MissionConfig(BaseModel):
    """A survey mission."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    area: AreaConfig = AreaConfig(vertices=[(-20.0, -20.0), (20.0, -20.0), (20.0, 20.0), (-20.0, 20.0)])
    altitude_agl_m: float = Field(DEFAULT_ALTITUDE_AGL_M, gt=0.5, le=120.0)
    altitude_reference: Literal["terrain", "home"] = Field(
        "terrain", description="terrain: follow the ground the mapper sees; home: constant ENU altitude"
    )
    speed_mps: float = Field(2.0, gt=0.0, le=10.0)
    overlap: float = Field(0.3, ge=0.0, lt=1.0)
    line_spacing_m: float | None = Field(None, gt=0.0, description="overrides the footprint spacing")
    sweep_angle_deg: float | None = None
    inset_m: float = Field(2.0, ge=0.0)
    end: Literal["return", "land"] = Field(
        "return", description="after the last waypoint: fly home and land there, or land at the waypoint"
    )
    catalogue: Path | None = None
    station: str | None = None
    failsafe: FailsafeConfig = FailsafeConfig()

    def polygon_enu(self, home: LocalTangentPlane | None) -> np.ndarray:
        """The area as ENU metres (needs ``home`` for a WGS84 area)."""
        vertices = np.array(self.area.vertices, dtype=float)
        if self.area.frame == "enu":
            return vertices
        if home is None:
            raise MissionError("area: a wgs84 area needs the home position")
        return wgs84_polygon_to_enu(vertices, home)


def mission_from_dict(data, source: str = "mission", lines: dict[tuple, int] | None = None) -> MissionConfig:
    """Validates parsed mission data.

    Args:
        data: the mapping (None: the defaults).
        source: the file or name quoted in errors.
        lines: key path -> line in ``source``, when the data came from a file.

    Raises:
        MissionFileError: the top is not a mapping, or a field is invalid (one line each).
    """
    return validate(MissionConfig, data, source, lines, MissionFileError)


def load_mission(path: str | Path | None) -> MissionConfig:
    """Reads a mission YAML (the defaults when ``path`` is None).

    Raises:
        MissionFileError: the file is missing or not YAML, or a field is invalid (naming file, line, field).
    """
    if path is None:
        return MissionConfig()
    return load_yaml_model(path, MissionConfig, MissionFileError)


def check_mission(
    config: MissionConfig,
    waypoints_xy_m: np.ndarray,
    terrain_height_m: Callable[[float, float], float] | None = None,
    obstacles: list | None = None,
    obstacle_clearance_m: float = 0.3,
    home_ground_m: float = 0.0,
    obstacle_top_m: Callable[[object], float] | None = None,
    max_terrain_offset_m: float | None = None,
) -> None:
    """The pre-flight checks that need the world; raises MissionError listing every problem.

    Args:
        config: the mission.
        waypoints_xy_m: (N, 2) planned waypoints, ENU.
        terrain_height_m: terrain z at (x, y) when a terrain model is known.
        obstacles: known obstacles (objects with ``position_world_m``, ``radius_m``, ``height_m``) when a map
            is known; a waypoint within ``radius_m + obstacle_clearance_m`` of one that reaches the flight
            altitude is an error.
        home_ground_m: terrain z at home (the altitude reference).
        obstacle_top_m: top of an obstacle above its base (default ``height_m``).
        max_terrain_offset_m: with a known terrain and terrain following, the band about home's ground the
            terrain follower holds (:class:`mission.onboard.runner.RunnerConfig`): a tour from home through
            the waypoints (and home again) that crosses terrain beyond it is an error.
    """
    problems = []
    points = np.asarray(waypoints_xy_m, dtype=float).reshape(-1, 2)
    if len(points) == 0:
        problems.append("area: the survey has no waypoints (polygon smaller than the inset?)")
    if not np.all(np.isfinite(points)):
        problems.append("waypoints: non-finite coordinates")
    for k, (x, y) in enumerate(points):
        ground = terrain_height_m(x, y) if terrain_height_m is not None else home_ground_m
        if config.altitude_reference == "terrain":
            altitude = ground + config.altitude_agl_m
        else:
            altitude = home_ground_m + config.altitude_agl_m
        if terrain_height_m is not None and config.altitude_reference == "home":
            # Along the leg that ends here, not only at the waypoint: a hill between two waypoints counts.
            previous = points[k - 1] if k else points[k]
            for f in np.linspace(0.0, 1.0, max(2, int(np.hypot(*(points[k] - previous)) / 2.0) + 1)):
                px, py = previous + f * (points[k] - previous)
                under = terrain_height_m(px, py)
                if altitude - under < 0.5:
                    problems.append(
                        f"altitude_agl_m: the leg to waypoint {k} at ({px:.1f}, {py:.1f}) would fly "
                        f"{altitude - under:.2f} m above the terrain (terrain {under:.1f} m, "
                        f"flight altitude {altitude:.1f} m)"
                    )
                    break
        for obstacle in obstacles or ():
            top = obstacle_top_m(obstacle) if obstacle_top_m else obstacle.height_m
            base = obstacle.position_world_m
            if base[2] + top < altitude - 0.5:
                continue  # below the flight altitude
            distance = float(np.hypot(x - base[0], y - base[1]))
            if distance < obstacle.radius_m + obstacle_clearance_m:
                problems.append(
                    f"area: waypoint {k} at ({x:.1f}, {y:.1f}) lies inside a "
                    f"{getattr(obstacle, 'kind', 'obstacle')} ({distance:.1f} m from its centre, "
                    f"radius {obstacle.radius_m:.1f} m)"
                )
                break
    if (
        terrain_height_m is not None
        and max_terrain_offset_m is not None
        and config.altitude_reference == "terrain"
    ):
        problems += _terrain_band_problems(
            config, points, terrain_height_m, home_ground_m, max_terrain_offset_m
        )
    if problems:
        raise MissionError("\n".join(problems))


def _terrain_band_problems(config, points, terrain_height_m, home_ground_m, band_m) -> list[str]:
    """The first place (every 2 m along the tour from home) whose terrain lies beyond ``band_m`` of home's."""
    tour = np.vstack([[0.0, 0.0], points, [[0.0, 0.0]] if config.end == "return" else np.zeros((0, 2))])
    for k in range(1, len(tour)):
        a, b = tour[k - 1], tour[k]
        for f in np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 2.0) + 1)):
            px, py = a + f * (b - a)
            offset = terrain_height_m(px, py) - home_ground_m
            if abs(offset) > band_m:
                return [
                    f"area: the terrain at ({px:.1f}, {py:.1f}) lies {offset:+.1f} m from home's ground, "
                    f"beyond the altitude limits (terrain following within +-{band_m:.1f} m of it)"
                ]
    return []

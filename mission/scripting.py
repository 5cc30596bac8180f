"""Mission scripts: plan a survey or a route, fly it on a vehicle, read the report and the sightings.

Example::

    from mission.scripting import SimulatedVehicle, fly, plan_survey

    plan = plan_survey([(-8, -1), (-3, -1), (-3, 1), (-8, 1)], line_spacing_m=4.0, inset_m=0.5)
    vehicle = SimulatedVehicle(world="examples/small_forest.yaml")
    result = fly(plan, vehicle, "out/script", station=False)
    print(result.report.waypoints_reached, result.report.collisions, result.home_offset_m)

The surface is small: three ways to make a :class:`Plan` (:func:`plan_survey`, a lawnmower over a polygon;
:func:`plan_route`, waypoints one by one; :func:`load_qgc_plan`, a QGC WPL 110 file), two vehicles
(:class:`SimulatedVehicle`, the simulator in this process; :class:`MavlinkVehicle`, the vehicle that
``sylvan sim serve --camera ...`` serves over MAVLink and its camera stream) and :func:`fly`, which returns a
:class:`FlightResult`. :func:`fly` goes through :func:`mission.simulated.fly.fly_mission`, the composition
``sylvan fly`` runs, so a script and the command fly the same code.

Frames and units: positions are world ENU metres about home (x east, y north; home is the take-off point
and the origin) or WGS84 ``[lat_deg, lon_deg]``, as ``frame`` says. Altitudes are metres above the ground
under the vehicle (``altitude_reference="terrain"``, the runner follows the ground it maps) or above home
(``"home"``). The vehicle navigates on its own estimate and map only; the report compares them with the
simulator's truth, which is why the vehicle must be simulated: a MAVLink vehicle whose camera stream sends
no scenario (a real autopilot) is refused before take-off.

Errors: bad plan input raises :class:`mapping.errors.MissionError` (a field of the plan:
:class:`mission.onboard.mission_config.MissionFileError`, naming it); a bad world,
:class:`sim.scenario.ScenarioError`; every check runs before take-off.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from mapping.errors import MissionError
from mapping.messages import NavState, StereoFrame
from mission.onboard.mission_config import DEFAULT_ALTITUDE_AGL_M, MissionConfig, mission_from_dict
from mission.onboard.runner import RunnerConfig
from mission.onboard.survey import Route, read_qgc_wpl, wpl_route
from mission.simulated import fly as simulated_flight
from mission.simulated.report import FlightSummary
from mission.simulated.sightings_report import SightingRow, SightingsSummary
from sim.scenario import Scenario

__all__ = [
    "FlightResult",
    "MavlinkVehicle",
    "Plan",
    "SimulatedVehicle",
    "fly",
    "load_qgc_plan",
    "plan_route",
    "plan_survey",
]

Frame = Literal["enu", "wgs84"]
AltitudeReference = Literal["terrain", "home"]
METRES_PER_DEGREE_LAT = 111_320.0  # WGS84, near enough for the margin of a route's area
ROUTE_AREA_MARGIN_M = 2.0


# -------------------------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class Plan:
    """What to fly: the mission (area, altitude, speed, failsafes) and, for a route, its waypoints.

    Attributes:
        mission: the validated mission; without a route its area is covered by the lawnmower, whose line
            spacing comes from the mission or from the vehicle camera's footprint.
        route: waypoints flown in order instead of the lawnmower (the mission's area then only frames the
            report).
    """

    mission: MissionConfig
    route: Route | None = None


def plan_survey(
    polygon: Sequence[Sequence[float]],
    frame: Frame = "enu",
    *,
    altitude_agl_m: float = DEFAULT_ALTITUDE_AGL_M,
    altitude_reference: AltitudeReference = "terrain",
    speed_mps: float = 2.0,
    line_spacing_m: float | None = None,
    overlap: float = 0.3,
    sweep_angle_deg: float | None = None,
    inset_m: float = 2.0,
    failsafe: dict | None = None,
) -> Plan:
    """A lawnmower survey of a simple polygon.

    Args:
        polygon: (N, 2) vertices: ENU ``[x_m, y_m]`` or WGS84 ``[lat_deg, lon_deg]`` as ``frame`` says.
        frame: ``"enu"`` or ``"wgs84"``.
        altitude_agl_m: flight altitude (m) above the ``altitude_reference``.
        altitude_reference: ``"terrain"`` (the ground the vehicle maps) or ``"home"``.
        speed_mps: cruise speed (m/s).
        line_spacing_m: distance between lines; None: the camera's footprint less ``overlap``.
        overlap: share of the footprint neighbouring lines share, in [0, 1).
        sweep_angle_deg: direction of the lines (ENU, counter-clockwise from east); None: the longest edge.
        inset_m: the lines start and end this far inside the polygon.
        failsafe: :class:`mission.onboard.mission_config.FailsafeConfig` fields (seconds, ``action``).

    Raises:
        MissionFileError: a bad polygon (crossing, degenerate) or field, named as ``plan_survey: field ...``.
    """
    data = {
        "area": {"frame": frame, "vertices": [list(p) for p in polygon]},
        "altitude_agl_m": altitude_agl_m,
        "altitude_reference": altitude_reference,
        "speed_mps": speed_mps,
        "line_spacing_m": line_spacing_m,
        "overlap": overlap,
        "sweep_angle_deg": sweep_angle_deg,
        "inset_m": inset_m,
    }
    if failsafe is not None:
        data["failsafe"] = failsafe
    return Plan(mission_from_dict(data, "plan_survey"))


def plan_route(
    waypoints: Sequence[Sequence[float]],
    frame: Frame = "enu",
    *,
    altitude_agl_m: float = DEFAULT_ALTITUDE_AGL_M,
    altitude_reference: AltitudeReference = "terrain",
    speed_mps: float = 2.0,
    failsafe: dict | None = None,
) -> Plan:
    """Waypoints flown one by one at one altitude, then home and land.

    The mission's area (drawn in the report) is the waypoints' bounding box grown by 2 m.

    Args:
        waypoints: (N, 2), N >= 1: ENU ``[x_m, y_m]`` or WGS84 ``[lat_deg, lon_deg]`` as ``frame`` says.
        frame: ``"enu"`` or ``"wgs84"``.
        altitude_agl_m, altitude_reference, speed_mps, failsafe: as in :func:`plan_survey`.

    Raises:
        MissionError: no waypoints, or non-finite ones; MissionFileError: a bad field.
    """
    points = np.asarray(waypoints, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise MissionError(f"plan_route: expected a list of [x, y] waypoints, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise MissionError("plan_route: waypoints must be finite numbers")
    margin = np.full(2, ROUTE_AREA_MARGIN_M)
    if frame == "wgs84":
        lat = np.radians(np.mean(points[:, 0]))
        margin = margin / np.array([METRES_PER_DEGREE_LAT, METRES_PER_DEGREE_LAT * np.cos(lat)])
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    box = [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]
    data = {
        "area": {"frame": frame, "vertices": box},
        "altitude_agl_m": altitude_agl_m,
        "altitude_reference": altitude_reference,
        "speed_mps": speed_mps,
        "inset_m": 0.0,
    }
    if failsafe is not None:
        data["failsafe"] = failsafe
    route = Route(tuple((float(a), float(b)) for a, b in points), frame)
    return Plan(mission_from_dict(data, "plan_route"), route)


def load_qgc_plan(
    path: str | Path, *, speed_mps: float = 2.0, failsafe: dict | None = None, tolerance_m: float = 0.05
) -> Plan:
    """A QGC WPL 110 file (as QGroundControl saves a mission) as a route.

    Item 0 is home; every NAV_WAYPOINT (16) after it is a waypoint; other commands (take-off, land, return)
    are left out, the flight taking off and landing by itself. The waypoints are flown at their altitude
    above home (``altitude_reference="home"``), which must be one altitude for all of them.

    Args:
        path: the ``.waypoints`` file.
        speed_mps, failsafe: as in :func:`plan_survey`.
        tolerance_m: how far the waypoints' altitudes may differ and still count as one.

    Raises:
        WaypointFileError: the file is missing or malformed (naming the line), or holds no waypoint.
        MissionError: the waypoints' altitudes differ.
    """
    route, altitudes = wpl_route(read_qgc_wpl(path))
    if np.ptp(altitudes) > tolerance_m:
        raise MissionError(
            f"{path}: the waypoints fly at {altitudes.min():.2f} to {altitudes.max():.2f} m above home; "
            "the mission flies one altitude"
        )
    return plan_route(
        route.points,
        "wgs84",
        altitude_agl_m=float(np.mean(altitudes)),
        altitude_reference="home",
        speed_mps=speed_mps,
        failsafe=failsafe,
    )


# ----------------------------------------------------------------------------------------- vehicles
@dataclass(frozen=True)
class SimulatedVehicle:
    """The simulator, in this process.

    Attributes:
        world: scenario YAML or :class:`sim.scenario.Scenario`; None: the default world.
        seed: overrides the scenario's seed.
        camera_width_px: render width (aspect kept; 320 gives 320 x 240); None: the scenario's.
    """

    world: str | Path | Scenario | None = None
    seed: int | None = None
    camera_width_px: int | None = 320


@dataclass(frozen=True)
class MavlinkVehicle:
    """A simulated vehicle served over MAVLink: ``sylvan sim serve --listen VEHICLE --camera CAMERA``.

    Attributes:
        vehicle_url: its MAVLink address, e.g. ``tcp:127.0.0.1:5760``.
        camera_url: its camera stream, e.g. ``tcp:127.0.0.1:5770``.
        world, seed: the world and seed it was served with (checked against the served ones before
            take-off); the camera size is the server's.
    """

    vehicle_url: str
    camera_url: str
    world: str | Path | Scenario | None = None
    seed: int | None = None


# ------------------------------------------------------------------------------------------- flying
@dataclass(frozen=True)
class FlightResult:
    """What a flight did.

    Attributes:
        report: the report's figures (``report.json``): collisions, waypoints reached, path length against
            A* on the true map, ATE, coverage, duration, failsafe, ...
        sightings: each sighting the Spotter sent, with its position (ENU) and error against the true
            specimens; empty when flown without the station.
        sightings_summary: the sightings' figures (delivery, georeferencing); None without the station.
        waypoints_xy_m: (N, 2) waypoints flown, world ENU metres.
        waypoint_status: per waypoint ``"reached"``, ``"unreachable"`` or ``"pending"``.
        times_s: (M,) times of the estimates, seconds.
        estimated_positions_m: (M, 3) the estimated positions, world ENU metres.
        true_positions_m: (M, 3) the simulator's true positions at the same times.
        report_dir: where ``report.md`` and ``report.json`` are.
    """

    report: FlightSummary
    sightings: list[SightingRow]
    sightings_summary: SightingsSummary | None
    waypoints_xy_m: np.ndarray
    waypoint_status: tuple[str, ...]
    times_s: np.ndarray
    estimated_positions_m: np.ndarray
    true_positions_m: np.ndarray
    report_dir: Path

    @property
    def home_offset_m(self) -> float:
        """Horizontal distance (m) of the vehicle's last true position from home (after landing)."""
        return float(np.hypot(*self.true_positions_m[-1, :2])) if len(self.true_positions_m) else float("nan")

    @classmethod
    def _from_flight(cls, flight: simulated_flight.Flight) -> FlightResult:
        log = flight.log
        return cls(
            report=flight.summary,
            sightings=list(flight.sightings.items) if flight.sightings else [],
            sightings_summary=flight.sightings,
            waypoints_xy_m=np.asarray(flight.waypoints_xy_m, dtype=float).reshape(-1, 2),
            waypoint_status=tuple(flight.waypoint_status),
            times_s=np.array([s.t_ns * 1e-9 for s in log.estimated]),
            estimated_positions_m=np.array([s.position_world_m for s in log.estimated]).reshape(-1, 3),
            true_positions_m=np.array([s.position_world_m for s in log.truth]).reshape(-1, 3),
            report_dir=flight.report_dir,
        )


def fly(
    plan: Plan,
    vehicle: SimulatedVehicle | MavlinkVehicle,
    report_dir: str | Path,
    *,
    station: bool = True,
    station_http: str = "127.0.0.1:0",
    detect_every_n_frames: int = 1,
    known_map: bool = False,
    progress: bool = False,
    runner_config: RunnerConfig | None = None,
    on_frame: Callable[[StereoFrame, NavState], None] | None = None,
) -> FlightResult:
    """Flies ``plan`` on ``vehicle`` in closed loop: take off, the waypoints, home, land; writes the report.

    Args:
        plan: from :func:`plan_survey`, :func:`plan_route` or :func:`load_qgc_plan`.
        vehicle: a :class:`SimulatedVehicle` or a :class:`MavlinkVehicle`.
        report_dir: where ``report.md``, ``report.json`` and the images go.
        station: fly the species detector and a base station embedded in this process, which receives the
            sightings over the real link (the review page at ``station_http``); False: neither.
        station_http: the review page's ``HOST:PORT`` (port 0: a free one).
        detect_every_n_frames: run the detector on every n-th usable frame.
        known_map: check the waypoints against the world's obstacles before take-off.
        progress: a progress bar over the waypoints.
        runner_config: closed-loop settings (:class:`mission.onboard.runner.RunnerConfig`).
        on_frame: called with every stereo frame whose estimate is usable and that estimate (world ENU).

    Raises:
        MissionError: the plan cannot be flown in this world (waypoints inside known obstacles, below the
            terrain, none at all); ScenarioError: a bad world; ValueError: a bad ``station_http``, or a
            MAVLink vehicle serving another world or none. All before take-off.
        VehicleError, CameraStreamError: a MAVLink vehicle that does not answer.
    """
    if isinstance(vehicle, SimulatedVehicle):
        scenario = simulated_flight.flight_scenario(vehicle.world, vehicle.seed, vehicle.camera_width_px)
        urls = {}
    elif isinstance(vehicle, MavlinkVehicle):
        scenario = simulated_flight.flight_scenario(vehicle.world, vehicle.seed)
        urls = {"vehicle_url": vehicle.vehicle_url, "camera_url": vehicle.camera_url}
    else:
        kind = type(vehicle).__name__
        raise TypeError(f"vehicle must be a SimulatedVehicle or a MavlinkVehicle, got {kind}")
    flight = simulated_flight.fly_mission(
        report_dir,
        scenario,
        plan.mission,
        route=plan.route,
        known_map=known_map,
        progress=progress,
        runner_config=runner_config,
        station=station,
        station_http=station_http,
        detect_every_n_frames=detect_every_n_frames,
        frame_hook=on_frame,
        **urls,
    )
    return FlightResult._from_flight(flight)

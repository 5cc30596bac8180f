"""``sylvan fly``: a complete simulated survey flown on the estimate, ending in a report a person can open.

:func:`fly_mission` is the composition every simulated flight goes through (``sylvan fly``'s :func:`run` and
:func:`mission.scripting.fly`): it plans the lawnmower over the mission area (or takes a given
:class:`mission.onboard.survey.Route`), checks the mission before take-off, flies it in closed loop
(:class:`mission.onboard.runner.MissionRunner` on :class:`mission.simulated.sim_vehicle.SimVehicle`) and
writes ``report.json`` + ``report.md`` (see :mod:`mission.simulated.report`, figures from
:mod:`mission.simulated.flight_figures`). :func:`run` resolves the command's files first: the scenario (the
default world when no file is given) and the mission (the world's survey area when no mission file is given).

By default the flight carries the detector and an embedded base station: the runner's detector hook is a
:class:`mission.onboard.sightings_pipeline.SightingsPipeline` (Spotter -> outbox), and an
:class:`mission.simulated.embedded_station.EmbeddedStation` sends the outbox over the encrypted UDP link on
loopback into the station's store while its review page is served (``station_http``). After landing the open
tracks are flushed and the link drained (bounded wait) before the report is written. ``station=False`` flies
without them.

Speed: rendering dominates the simulator, so the camera is rendered at ``camera_width_px`` (320 x 240 by
default; the scenario's own size with ``camera_width_px=None``).

Through MAVLink: with ``vehicle_url`` and ``camera_url`` (``sylvan fly --vehicle tcp:127.0.0.1:5760 --camera
tcp:127.0.0.1:5770``) the same estimator, mapper, runner and report fly the vehicle served by ``sylvan sim
serve --camera`` in another process (:mod:`mission.simulated.served_flight`): sensors and commands go over
MAVLink and the camera stream, and the report's truth is the simulator's, attached to each streamed frame for
the report only. The served world and seed must be the ones given here; the camera size is the server's.
With ``pipeline`` (``sylvan fly --pipeline``) the flight starts that server itself in a child process, one
frame of latency ahead, so the simulator and the companion run side by side on two cores.

Faults: ``fault`` (a :class:`mission.simulated.faults.FaultSpec`) puts a
:class:`~mission.simulated.faults.FaultyVehicle` between the simulator and the runner, and the report gains
``fault`` and ``fault_reaction`` (:mod:`mission.simulated.fault_reaction`). The in-process vehicle stops
after the mission's ``failsafe.guided_timeout_s`` without a setpoint (ArduCopter's GUID_TIMEOUT).

Survey maps: ``save_map`` writes the flight's map keyframes (:class:`mapping.map_session.MapSession`, poses
in the estimate's world: local ENU at the simulated GPS origin, the map's home) after landing; ``load_map``
loads a map of the same rig and area before take-off and relocalises against it along the flight. The
relocalisation is measured, not flown on: :attr:`Flight.survey_map` holds its figures and each frame's
map-frame position error. A refused map (corrupt, another version, rig, area or vocabulary) is logged,
named there, and the flight goes on without it.

The command's arguments are parsed in :mod:`mission.simulated.fly_cli`.
"""

from __future__ import annotations

import logging
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from detection.runtime.spotter import SpotterConfig
from mapping.cli_args import parse_address
from mapping.estimator import Estimator, EstimatorConfig
from mapping.features import to_grey
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.map_file import RigFingerprint, load_map_or_none
from mapping.map_session import MapSession
from mapping.messages import NavState, StereoFrame
from mapping.obstacle_map import ObstacleMapper, ObstacleMapperConfig, fast_disparity
from mapping.occupancy import OccupancyConfig
from mission.onboard.flight_track import FlightTrack
from mission.onboard.mission_config import MissionConfig, check_mission, load_mission
from mission.onboard.runner import (
    DetectorHook,
    FlightLog,
    MissionRunner,
    RunnerConfig,
    no_detector,
)
from mission.onboard.sightings_pipeline import SightingsPipeline, load_spotter
from mission.onboard.survey import Route, footprint_width_m, lawnmower, line_spacing_m, lines_to_waypoints
from mission.simulated import served_flight
from mission.simulated.determinism import deterministic_numerics
from mission.simulated.embedded_station import EmbeddedStation
from mission.simulated.fault_reaction import fault_reaction
from mission.simulated.faults import FaultSpec, FaultyVehicle
from mission.simulated.flight_figures import heights_above_ground, summarise_flight
from mission.simulated.individuals_report import summarise_individuals
from mission.simulated.report import FlightSummary, write_report
from mission.simulated.sightings_report import SightingsSummary, summarise_sightings
from mission.simulated.sim_vehicle import SimVehicle
from sim.scenario import Scenario, load_scenario
from sim.simulator import Simulator

logger = logging.getLogger(__name__)

SAFETY_MARGIN_M = 0.35  # grown onto the vehicle radius in the planner's grid and the A* reference


def plan_waypoints(
    mission: MissionConfig, scenario: Scenario, polygon: np.ndarray, max_range_m: float
) -> tuple[np.ndarray, float]:
    """Lawnmower waypoints over the polygon and the line spacing used (m)."""
    spacing = mission.line_spacing_m or line_spacing_m(
        footprint_width_m(
            mission.altitude_agl_m, scenario.camera.hfov_deg, scenario.camera.pitch_down_deg, max_range_m
        ),
        mission.overlap,
    )
    angle = None if mission.sweep_angle_deg is None else np.radians(mission.sweep_angle_deg)
    lines = lawnmower(polygon, spacing, angle, mission.inset_m)
    return lines_to_waypoints(lines), spacing


def flight_scenario(
    world: str | Path | Scenario | None = None, seed: int | None = None, camera_width_px: int | None = 320
) -> Scenario:
    """The scenario a flight is flown in: the file (or Scenario; None: the default world), ``seed`` over its
    own, the camera rendered ``camera_width_px`` wide (aspect kept; None keeps the scenario's).

    Raises:
        ScenarioError: a missing or invalid scenario file.
    """
    if isinstance(world, Scenario):
        scenario = world if seed is None else world.model_copy(update={"seed": int(seed)})
    else:
        scenario = load_scenario(world, seed)
    if camera_width_px is None:
        return scenario
    camera = scenario.camera
    height = max(16, round(camera.height_px * camera_width_px / camera.width_px))
    return scenario.model_copy(
        update={"camera": camera.model_copy(update={"width_px": camera_width_px, "height_px": height})}
    )


def flight_mission(mission: str | Path | MissionConfig | None, scenario: Scenario) -> MissionConfig:
    """The mission flown: the file (or MissionConfig), or with None the scenario's survey area, defaults.

    Raises:
        MissionFileError: a missing or invalid mission file.
    """
    if isinstance(mission, MissionConfig):
        return mission
    if mission is not None:
        return load_mission(mission)
    area = scenario.world.survey_area
    vertices = [
        (area.xmin_m, area.ymin_m),
        (area.xmax_m, area.ymin_m),
        (area.xmax_m, area.ymax_m),
        (area.xmin_m, area.ymax_m),
    ]
    return MissionConfig(area={"frame": "enu", "vertices": vertices})


@dataclass
class Flight:
    """One simulated flight, as :func:`fly_mission` flew it.

    Attributes:
        summary: the report's figures (``report.json``).
        sightings: the sightings against the true specimens (None without the station).
        log: the runner's log: estimates (world ENU and odometry frame), truth, phases, setpoints.
        waypoints_xy_m: (N, 2) the waypoints flown, world ENU metres (home at the origin).
        waypoint_status: per waypoint "reached", "unreachable" or "pending".
        polygon_xy_m: (M, 2) the mission area, world ENU metres.
        report_dir: where ``report.json`` and ``report.md`` were written.
        records: what the drone queued for the station, with the mission time (ns) each was queued at:
            each individual's first record and its updates (empty without the station).
        survey_map: with ``save_map`` / ``load_map``: the map session's figures (keyframes, relocalisation
            counts, ``first_relocalised_t_ns``), ``saved`` (the file), ``refused`` (why the loaded map was
            refused, or None) and ``map_error_m`` (per estimated frame, the distance of the map-frame position
            from the truth, NaN before relocalising); empty without them.
        grid: the estimated occupancy grid (odometry frame) the flight ended with.
    """

    summary: FlightSummary
    sightings: SightingsSummary | None
    log: FlightLog
    waypoints_xy_m: np.ndarray
    waypoint_status: list[str]
    polygon_xy_m: np.ndarray
    report_dir: Path
    records: list = field(default_factory=list)
    survey_map: dict = field(default_factory=dict)
    grid: object = None


def run(
    report_dir: str | Path,
    world: str | Path | Scenario | None = None,
    seed: int | None = None,
    mission: str | Path | MissionConfig | None = None,
    camera_width_px: int | None = 320,
    **flight_options,
) -> FlightSummary:
    """Flies one simulated survey and writes the report (``sylvan fly``'s headless function).

    Args:
        report_dir: where report.json, report.md and the images go.
        world: scenario YAML (or a Scenario); None = the default world.
        seed: overrides the scenario's seed.
        mission: mission YAML (or a MissionConfig); None = the world's survey area with default settings.
        camera_width_px: render width (aspect kept); None keeps the scenario's.
        **flight_options: the keyword arguments of :func:`fly_mission` (``known_map``, ``parallel_render``,
            ``progress``,
            ``runner_config``, ``link_loss_s``, ``vehicle_url``, ``camera_url``, ``station``,
            ``station_http``, ``detect_every_n_frames``, ``drain_timeout_s``, ...).

    Raises:
        MissionError, ScenarioError: bad input, before take-off.
        ValueError: a bad ``station_http`` or ``detect_every_n_frames``.
    """
    scenario = flight_scenario(world, seed, camera_width_px)
    return fly_mission(report_dir, scenario, flight_mission(mission, scenario), **flight_options).summary


def _check_station_args(station: bool, station_http: str, detect_every_n_frames: int) -> None:
    if station:
        parse_address(station_http, ("http",), "127.0.0.1:8080")
        if detect_every_n_frames < 1:
            raise ValueError(f"detect_every_n_frames must be >= 1, got {detect_every_n_frames}")


@deterministic_numerics()
def fly_mission(
    report_dir: str | Path,
    scenario: Scenario,
    mission_config: MissionConfig,
    *,
    route: Route | None = None,
    known_map: bool = False,
    progress: bool = True,
    runner_config: RunnerConfig | None = None,
    link_loss_s: tuple[float, float] | None = None,
    vehicle_url: str | None = None,
    camera_url: str | None = None,
    pipeline: bool = False,
    parallel_render: bool = False,
    station: bool = True,
    station_http: str = "127.0.0.1:0",
    detect_every_n_frames: int = 1,
    drain_timeout_s: float = 60.0,
    frame_hook: DetectorHook | None = None,
    save_map: str | Path | None = None,
    load_map: str | Path | None = None,
    fault: FaultSpec | None = None,
    figures: bool = True,
) -> Flight:
    """Flies ``mission_config`` in ``scenario`` in closed loop and writes the report into ``report_dir``.

    Args:
        report_dir: where report.json, report.md and the images go.
        scenario: the world, vehicle and sensors (see :func:`flight_scenario`).
        mission_config: altitude, speed, failsafes, and the area the lawnmower covers.
        route: fly these waypoints instead of the lawnmower over the area (which the report still draws).
        frame_hook: called with every usable stereo frame and its estimate (world ENU), after the detector.
        save_map: write the flight's survey map there after landing.
        load_map: relocalise against this survey map (a refused one is logged and left out).
        fault: inject this fault (in-process simulator only); None flies without one.
        figures: draw the report's PNGs (False: report.json and report.md only, for benches).
        parallel_render: the in-process simulator renders the right image in a second process (one core
            more; the same images); a served simulator renders as it is.
        pipeline: fly through the vehicle served by a child process (:mod:`mission.simulated.sim_process`,
            its log in ``report_dir/served``) instead of the in-process simulator.
        known_map, progress, runner_config, link_loss_s, vehicle_url, camera_url, station, station_http,
            detect_every_n_frames, drain_timeout_s: as in :func:`run`.

    Raises:
        MissionError, ScenarioError: bad input, before take-off.
        ValueError: a bad ``station_http`` or ``detect_every_n_frames``, or ``link_loss_s`` or ``fault``
            with ``vehicle_url``.
    """
    _check_station_args(station, station_http, detect_every_n_frames)
    inflation = scenario.vehicle.radius_m + SAFETY_MARGIN_M
    # Obstacles up to 3 m above the vehicle are mapped with their heights; the planner's view
    # (mission.onboard.mapview.GridView) leaves out what lies more than the inflation above the vehicle's
    # current height and grows the rest by the sphere of the inflation round the flight level (as the A*
    # reference does), so canopy met on a climb is already in the map and canopy a descent passes under
    # does not close the way.
    # The pair matched about 320 px wide (mapping.obstacle_map.fast_disparity). Obstacle hits only from
    # points whose expected depth error is within 0.15 m (4.4 m): placed farther, stereo smears canopies
    # toward the camera and closes reachable waypoints (at 6.2 m, two of the first 19 suite worlds). Out to
    # 0.3 m of error (6.2 m) free space is resolved and an obstacle is seen, not placed: the speed limit
    # keeps the vehicle able to stop before it (mission.onboard.planning.seen_speed_limit).
    mapper_config = ObstacleMapperConfig(
        occupancy=OccupancyConfig(vehicle_radius_m=inflation),
        max_obstacle_above_vehicle_m=3.0,
        max_obstacle_depth_error_m=0.15,
        max_resolved_depth_error_m=0.3,
        flight_band_m=inflation,  # the A* reference's envelope round the vehicle
    )
    runner_config = runner_config or RunnerConfig()

    served = vehicle_url is not None or pipeline
    if parallel_render and not served:
        camera = scenario.camera.model_copy(update={"parallel_right_image": True})
        scenario = scenario.model_copy(update={"camera": camera})
    if served and link_loss_s is not None:
        raise ValueError("link_loss_s simulates an outage of the in-process vehicle; not with vehicle_url")
    if served and fault is not None:
        raise ValueError("fault is injected into the in-process vehicle; not with vehicle_url")
    pipeline_folder = Path(report_dir) / "served" if pipeline else None
    with served_flight.open_simulation(scenario, vehicle_url, camera_url, pipeline_folder) as sim:
        home = sim.tangent_plane
        polygon = mission_config.polygon_enu(home)
        waypoints, spacing = plan_waypoints(mission_config, scenario, polygon, mapper_config.max_range_m)
        if route is not None:
            waypoints = route.xy_enu_m(home)  # the lawnmower's spacing still sets the report's coverage
        obstacles = sim.world.obstacles()
        check_mission(
            mission_config,
            waypoints,
            terrain_height_m=sim.world.terrain_height_m,
            obstacles=obstacles if known_map else None,
            obstacle_clearance_m=inflation,
            home_ground_m=sim.world.terrain_height_m(0.0, 0.0),
            max_terrain_offset_m=runner_config.max_terrain_offset_m,
        )
        logger.info("%d waypoints%s", len(waypoints), "" if route else f", line spacing {spacing:.1f} m")
        rig = sim.camera.rig
        estimator = Estimator(rig, EUROC_IMU_NOISE, home, EstimatorConfig())
        matched = mapper_config.model_copy(update={"disparity": fast_disparity(rig.cam0.width_px)})
        mapper = ObstacleMapper(rig, matched)
        survey = _SurveyMap(estimator, home, load_map) if save_map or load_map else None
        if isinstance(sim, Simulator):
            vehicle = SimVehicle(sim, link_loss_s, mission_config.failsafe.guided_timeout_s)
            vehicle = FaultyVehicle(vehicle, fault) if fault is not None else vehicle
        else:
            vehicle = sim.link
        onboard = (
            _Onboard(report_dir, rig, home, polygon, station_http, detect_every_n_frames) if station else None
        )
        truth = sim.ground_truth
        if isinstance(vehicle, FaultyVehicle):
            # A stalled runner gets its frames late: each estimate's truth is the one of its frame.
            def truth():
                return vehicle.ground_truth_at(runner.state.t_ns)

        try:
            runner = MissionRunner(
                vehicle,
                estimator,
                mapper,
                mission_config,
                waypoints,
                (0.0, 0.0),
                runner_config,
                detector=_frame_hooks(onboard.pipeline if onboard else no_detector, frame_hook, survey),
                truth=truth,
            )
            log = _fly(runner, sim, len(waypoints), progress)
            sightings = onboard.finish(sim, drain_timeout_s, log.truth) if onboard else None
        finally:
            if onboard is not None:
                onboard.close()
        summary, true_view = summarise_flight(
            runner, log, sim, scenario, mission_config, polygon, waypoints, spacing, inflation
        )
        if fault is not None:
            summary.fault = fault.to_dict()
            summary.fault_reaction = fault_reaction(vehicle, runner, log, estimator, sim)
        status = [r.status for r in runner.machine.results]
        write_report(
            report_dir,
            summary,
            np.array([s.position_world_m for s in log.estimated]),
            np.array([s.position_world_m for s in log.truth]),
            np.array([s.t_ns * 1e-9 for s in log.estimated]),
            waypoints,
            polygon,
            [
                o
                for o in obstacles
                if o.kind == "tree" or o.height_m >= mission_config.altitude_agl_m - inflation
            ],
            mapper.grid,
            status,
            true_view,
            heights_above_ground(log, sim),
            sightings,
            np.array([s.position_world_m for s in log.odometry]),
            figures=figures,
        )
    logger.info("report written to %s", Path(report_dir) / "report.md")
    records = onboard.pipeline.queued if onboard else []
    survey_map = survey.finish(save_map, log) if survey is not None else {}
    return Flight(
        summary,
        sightings,
        log,
        waypoints,
        status,
        polygon,
        Path(report_dir),
        records,
        survey_map,
        mapper.grid,
    )


def _frame_hooks(detector: DetectorHook, *hooks: DetectorHook | None) -> DetectorHook:
    """The runner's one hook: the detector, then the other hooks given (``frame_hook``, the survey map)."""
    hooks = tuple(hook for hook in hooks if hook is not None)
    if not hooks:
        return detector

    def every(frame: StereoFrame, state: NavState) -> None:
        detector(frame, state)
        for hook in hooks:
            hook(frame, state)

    return every


class _SurveyMap:
    """The flight's map session as a frame hook: keyframes for ``save_map``, relocalising on ``load_map``."""

    def __init__(self, estimator: Estimator, home, load_map) -> None:
        self.home = home
        self.rectification = estimator.front_end.rectification
        rig = estimator.front_end.rig
        prior, self.refused = None, None
        if load_map is not None:
            prior, self.refused = load_map_or_none(load_map, rig=RigFingerprint.of_rig(rig), home=home)
        self.session = MapSession(rig, prior)
        self.map_xyz: dict[int, np.ndarray] = {}  # t_ns -> map-frame position, once relocalised

    def __call__(self, frame: StereoFrame, state: NavState) -> None:
        if self.session.wants_keyframe(state.T_world_body):
            left, right = self.rectification.rectify(to_grey(frame.image_left), to_grey(frame.image_right))
            self.session.observe(frame.t_ns, left, right, state.T_world_body)
        if self.session.relocalised:
            self.map_xyz[frame.t_ns] = self.session.to_map(state.T_world_body)[:3, 3]

    def finish(self, save_map, log: FlightLog) -> dict:
        """Saves the map (when asked) and returns the figures of :attr:`Flight.survey_map`."""
        saved = str(self.session.save(save_map, self.home, heading="enu")) if save_map is not None else None
        errors = [
            float(np.linalg.norm(self.map_xyz[e.t_ns] - t.position_world_m))
            if e.t_ns in self.map_xyz
            else np.nan
            for e, t in zip(log.estimated, log.truth, strict=False)  # no truth: no errors
        ]
        return {**self.session.summary(), "saved": saved, "refused": self.refused, "map_error_m": errors}


def _fly(runner: MissionRunner, sim, num_waypoints: int, progress: bool):
    """Runs the mission loop (with a tqdm bar over the waypoints); returns the flight log."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_waypoints, desc="waypoints", unit="wp")

    def on_cycle(phase) -> None:
        if bar is not None:
            done = runner.machine.index
            bar.set_postfix_str(f"{phase.value} t={sim.t_s:.0f}s", refresh=False)
            bar.update(max(0, done - bar.n))

    try:
        return runner.run(on_cycle)
    finally:
        if bar is not None:
            bar.close()


class _Onboard:
    """The detector hook and the embedded station of one flight."""

    def __init__(self, report_dir, rig, home, area_enu_m, station_http: str, every_n: int) -> None:
        self.home, self.rig = home, rig
        config = SpotterConfig(flight_id=str(uuid.uuid4()))  # its individuals name the flight that saw them
        flight = FlightTrack(home, area_enu_m, config.drone_id, config.flight_id)
        spotter, self.catalogue = load_spotter(rig, home, config)
        self.station = EmbeddedStation(report_dir, station_http, self.catalogue, spotter.catalogue)
        try:
            self.pipeline = SightingsPipeline(spotter, self.station.outbox, every_n, flight, background=True)
        except BaseException:
            self.station.close()
            raise

    def finish(self, sim, drain_timeout_s: float, truth: list[NavState]) -> SightingsSummary:
        """Flushes the open tracks, drains the link, stops the station; compares with the true specimens."""
        individuals = self.pipeline.finish()
        station_url, station_db = self.station.url, str(self.station.station_db)
        delivery = self.station.finish([s.sighting_id for s in individuals], drain_timeout_s)
        stats = self.pipeline.stats
        frames = max(stats.frames_detected, 1)
        specimens = [o for o in sim.world.objects if o.kind == "specimen"]
        catalogue_species = {e.species_id for e in self.catalogue}
        return summarise_sightings(
            individuals,
            delivery.delivered,
            specimens,
            self.home,
            catalogue_species,
            individuals=summarise_individuals(
                individuals, specimens, self.home, catalogue_species, truth, self.rig
            ),
            undelivered=delivery.undelivered,
            pending_parts=delivery.pending_parts,
            drain_wait_s=delivery.waited_s,
            station_url=station_url,
            station_db=station_db,
            station_login_file=str(self.station.login_file),
            detector={
                **asdict(stats),
                "wall_ms_per_frame": 1e3 * stats.wall_s / frames,
                "cpu_ms_per_frame": 1e3 * stats.cpu_s / frames,
                "every_n_frames": self.pipeline.every_n_frames,
                **_tracking_figures(self.pipeline.spotter),
            },
            link=delivery.link_stats,
        )

    def close(self) -> None:
        self.station.close()


def _tracking_figures(spotter) -> dict:
    """The report's figures of the tracking: its cost per frame (wall ms, detector excluded) and what the
    tracker confirmed, refused and re-identified."""
    track_ms = spotter.stats.track_ms
    return {
        "track_ms_median": float(np.median(track_ms)) if track_ms else None,
        "track_ms_p90": float(np.percentile(track_ms, 90)) if track_ms else None,
        "updates_relabelled": spotter.stats.relabelled,
        "tracker": asdict(spotter.tracker.stats),
    }

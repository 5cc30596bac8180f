"""``sylvan fly``: a complete simulated survey flown on the estimate, ending in a report a person can open.

``run(report_dir, world=None, seed=None, mission=None)`` builds the scenario (the default world when no file
is given), plans the lawnmower over the mission area (the world's survey area when no mission file is
given), checks the mission before take-off, flies it in closed loop (:class:`mission.onboard.runner.MissionRunner`
on :class:`mission.onboard.runner.SimVehicle`) and writes ``report.json`` + ``report.md`` (see
:mod:`mission.simulated.report`).

By default the flight carries the detector and an embedded base station: the runner's detector hook is a
:class:`mission.onboard.sightings_pipeline.SightingsPipeline` (Spotter -> outbox), and an
:class:`mission.simulated.embedded_station.EmbeddedStation` sends the outbox over the encrypted UDP link on loopback
into the station's store while its review page is served (``station_http``). After landing the open tracks
are flushed and the link drained (bounded wait) before the report is written. ``station=False`` flies
without them.

Speed: rendering dominates the simulator, so the camera is rendered at ``camera_width_px`` (320 x 240 by
default; the scenario's own size with ``camera_width_px=None``).

Through MAVLink: with ``vehicle_url`` and ``camera_url`` (``sylvan fly --vehicle tcp:127.0.0.1:5760 --camera
tcp:127.0.0.1:5770``) the same estimator, mapper, runner and report fly the vehicle served by ``sylvan sim
serve --camera`` in another process (:mod:`mission.simulated.served_flight`): sensors and commands go over MAVLink and
the camera stream, and the report's truth is the simulator's, attached to each streamed frame for the report
only. The served world and seed must be the ones given here; the camera size is the server's.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mapping.estimator import Estimator, EstimatorConfig
from mapping.evaluation import absolute_trajectory_error
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.obstacle_map import ObstacleMapper, ObstacleMapperConfig
from mapping.occupancy import OccupancyConfig
from mission.onboard.astar import flight_level_view, tour_length_m
from mission.onboard.mission_config import MissionConfig, check_mission, load_mission
from mission.onboard.runner import MissionRunner, RunnerConfig, SimVehicle, no_detector
from mission.onboard.sightings_pipeline import SightingsPipeline, load_spotter
from mission.onboard.survey import footprint_width_m, lawnmower, line_spacing_m, lines_to_waypoints
from mission.simulated import served_flight
from mission.simulated.embedded_station import EmbeddedStation
from mission.simulated.report import FlightSummary, coverage_fraction, write_report
from mission.simulated.sightings_report import SightingsSummary, summarise_sightings
from mission.station.cli import parse_http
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


def _scenario_for_flight(scenario: Scenario, camera_width_px: int | None) -> Scenario:
    if camera_width_px is None:
        return scenario
    camera = scenario.camera
    height = max(16, round(camera.height_px * camera_width_px / camera.width_px))
    return scenario.model_copy(
        update={"camera": camera.model_copy(update={"width_px": camera_width_px, "height_px": height})}
    )


def run(
    report_dir: str | Path,
    world: str | Path | Scenario | None = None,
    seed: int | None = None,
    mission: str | Path | MissionConfig | None = None,
    camera_width_px: int | None = 320,
    known_map: bool = False,
    progress: bool = True,
    runner_config: RunnerConfig | None = None,
    link_loss_s: tuple[float, float] | None = None,
    vehicle_url: str | None = None,
    camera_url: str | None = None,
    station: bool = True,
    station_http: str = "127.0.0.1:0",
    detect_every_n_frames: int = 1,
    drain_timeout_s: float = 60.0,
) -> FlightSummary:
    """Flies one simulated survey and writes the report.

    Args:
        report_dir: where report.json, report.md and the images go.
        world: scenario YAML (or a Scenario); None = the default world.
        seed: overrides the scenario's seed.
        mission: mission YAML (or a MissionConfig); None = the world's survey area with default settings.
        camera_width_px: render width (aspect kept); None keeps the scenario's.
        known_map: check the waypoints against the world's obstacles before take-off (as with a prior map).
        progress: a tqdm bar over the mission time.
        runner_config: loop settings.
        link_loss_s: (start, end) of a simulated vehicle-link outage, seconds (in-process only).
        vehicle_url: fly the vehicle served there over MAVLink (e.g. ``tcp:127.0.0.1:5760``), not in-process.
        camera_url: its camera stream (e.g. ``tcp:127.0.0.1:5770``); needed with ``vehicle_url``.
        station: fly the detector and the embedded base station (False: neither).
        station_http: the review page's ``HOST:PORT`` (port 0: a free one; the URL is logged and reported).
        detect_every_n_frames: run the Spotter on every n-th usable frame.
        drain_timeout_s: how long (wall s) to wait after landing for the link to deliver what is queued.

    Raises:
        MissionError, ScenarioError: bad input, before take-off.
        ValueError: a bad ``station_http`` or ``detect_every_n_frames``.
    """
    if station:
        parse_http(station_http)
        if detect_every_n_frames < 1:
            raise ValueError(f"detect_every_n_frames must be >= 1, got {detect_every_n_frames}")
    if isinstance(world, Scenario):
        scenario = world if seed is None else world.model_copy(update={"seed": int(seed)})
    else:
        scenario = load_scenario(world, seed)
    scenario = _scenario_for_flight(scenario, camera_width_px)
    if isinstance(mission, MissionConfig):
        mission_config = mission
    elif mission is not None:
        mission_config = load_mission(mission)
    else:
        area = scenario.world.survey_area
        vertices = [
            (area.xmin_m, area.ymin_m),
            (area.xmax_m, area.ymin_m),
            (area.xmax_m, area.ymax_m),
            (area.xmin_m, area.ymax_m),
        ]
        mission_config = MissionConfig(area={"frame": "enu", "vertices": vertices})
    inflation = scenario.vehicle.radius_m + SAFETY_MARGIN_M
    # Obstacles up to 3 m above the vehicle are mapped with their heights; the planner's view
    # (mission.onboard.mapview.GridView) leaves out what lies more than the inflation above the vehicle's current
    # height and grows the rest by the sphere of the inflation round the flight level (as the A* reference
    # does), so canopy met on a climb is already in the map and canopy a descent passes under does not
    # close the way.
    # Obstacle hits only from points whose expected depth error is within 0.3 m (4.4 m at 320x240,
    # 6.2 m at 640x480): farther, stereo smears canopies toward the camera and closes reachable waypoints.
    mapper_config = ObstacleMapperConfig(
        occupancy=OccupancyConfig(vehicle_radius_m=inflation),
        max_obstacle_above_vehicle_m=3.0,
        max_obstacle_depth_error_m=0.3,
        flight_band_m=inflation,  # the A* reference's envelope round the vehicle
    )
    runner_config = runner_config or RunnerConfig()

    if vehicle_url is not None and link_loss_s is not None:
        raise ValueError("link_loss_s simulates an outage of the in-process vehicle; not with vehicle_url")
    with served_flight.open_simulation(scenario, vehicle_url, camera_url) as sim:
        home = sim.tangent_plane
        polygon = mission_config.polygon_enu(home)
        waypoints, spacing = plan_waypoints(mission_config, scenario, polygon, mapper_config.max_range_m)
        obstacles = sim.world.obstacles()
        check_mission(
            mission_config,
            waypoints,
            terrain_height_m=sim.world.terrain_height_m,
            obstacles=obstacles if known_map else None,
            obstacle_clearance_m=inflation,
        )
        logger.info("survey: %d waypoints, line spacing %.1f m", len(waypoints), spacing)
        rig = sim.camera.rig
        estimator = Estimator(rig, EUROC_IMU_NOISE, home, EstimatorConfig())
        mapper = ObstacleMapper(rig, mapper_config)
        vehicle = SimVehicle(sim, link_loss_s) if isinstance(sim, Simulator) else sim.link
        onboard = (
            _Onboard(report_dir, rig, home, station_http, detect_every_n_frames, mapper) if station else None
        )
        try:
            runner = MissionRunner(
                vehicle,
                estimator,
                mapper,
                mission_config,
                waypoints,
                (0.0, 0.0),
                runner_config,
                detector=onboard.pipeline if onboard else no_detector,
                truth=sim.ground_truth,
            )
            log = _fly(runner, sim, len(waypoints), progress)
            sightings = onboard.finish(sim, drain_timeout_s) if onboard else None
        finally:
            if onboard is not None:
                onboard.close()
        summary, true_view = _summarise(
            runner, log, sim, scenario, mission_config, polygon, waypoints, spacing, inflation
        )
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
            [r.status for r in runner.machine.results],
            true_view,
            _heights(log, sim),
            sightings,
            np.array([s.position_world_m for s in log.odometry]),
        )
    logger.info("report written to %s", Path(report_dir) / "report.md")
    return summary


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

    def __init__(self, report_dir, rig, home, station_http: str, every_n: int, mapper) -> None:
        self.home = home
        spotter, self.catalogue = load_spotter(rig, home)
        self.station = EmbeddedStation(report_dir, station_http, self.catalogue)
        try:
            self.pipeline = SightingsPipeline(spotter, self.station.outbox, every_n, mapper=mapper)
        except BaseException:
            self.station.close()
            raise

    def finish(self, sim, drain_timeout_s: float) -> SightingsSummary:
        """Flushes the open tracks, drains the link, stops the station; compares with the true specimens."""
        sightings = self.pipeline.finish()
        station_url, station_db = self.station.url, str(self.station.station_db)
        delivery = self.station.finish([s.sighting_id for s in sightings], drain_timeout_s)
        stats = self.pipeline.stats
        frames = max(stats.frames_detected, 1)
        return summarise_sightings(
            sightings,
            delivery.delivered,
            [o for o in sim.world.objects if o.kind == "specimen"],
            self.home,
            {e.species_id for e in self.catalogue},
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
            },
            link=delivery.link_stats,
        )

    def close(self) -> None:
        self.station.close()


def _heights(log, sim):
    """(times, believed height above ground, true height above ground) at the estimate times."""
    if not log.ground_estimate or not log.truth:
        return None
    t_ground = np.array([t for t, _ in log.ground_estimate])
    ground = np.array([g for _, g in log.ground_estimate])
    t = np.array([s.t_ns * 1e-9 for s in log.estimated])
    est_z = np.array([s.position_world_m[2] for s in log.odometry])  # the frame the terrain is held in
    true = np.array([s.position_world_m for s in log.truth])
    believed = est_z - np.interp(t, t_ground, ground)
    actual = true[:, 2] - np.array([sim.world.terrain_height_m(x, y) for x, y in true[:, :2]])
    return t, believed, actual


def _summarise(runner, log, sim, scenario, mission, polygon, waypoints, spacing, inflation):
    truth = np.array([s.position_world_m for s in log.truth]).reshape(-1, 3)
    est = np.array([s.position_world_m for s in log.estimated]).reshape(-1, 3)
    airborne = (
        truth[truth[:, 2] - np.array([sim.world.terrain_height_m(x, y) for x, y in truth[:, :2]]) > 0.3]
        if len(truth)
        else truth
    )
    path_length = (
        float(np.sum(np.linalg.norm(np.diff(airborne[:, :2], axis=0), axis=1))) if len(airborne) > 1 else 0.0
    )
    margin = 10.0
    lo = np.minimum(polygon.min(axis=0), 0.0) - margin
    hi = np.maximum(polygon.max(axis=0), 0.0) + margin
    view = flight_level_view(sim.world, mission.altitude_agl_m, inflation, (lo[0], hi[0], lo[1], hi[1]))
    tour = np.vstack([[0.0, 0.0], waypoints, [0.0, 0.0]])
    astar_length, reachable = tour_length_m(view, tour)
    ate = float("nan")
    if len(est) and len(est) == len(truth):
        ate = float(absolute_trajectory_error(log.estimated, log.truth, alignment="none").translation_m.rmse)
    survey = np.array([p in ("transit", "survey") for p in log.phases])
    track = truth[: len(survey)][survey[: len(truth)]] if len(truth) else truth
    machine = runner.machine
    # The reference for the path ratio covers the same waypoints the vehicle actually reached.
    visited = [k for k, r in enumerate(machine.results) if r.status == "reached"]
    reference, _ = tour_length_m(view, np.vstack([[0.0, 0.0], waypoints[visited], [0.0, 0.0]]))
    summary = FlightSummary(
        collisions=len(sim.collisions),
        waypoints_total=len(waypoints),
        waypoints_reached=machine.waypoints_reached,
        path_length_m=path_length,
        astar_length_m=float(reference),
        ate_rmse_m=ate,
        duration_s=float(sim.t_s),
        waypoints_reachable=int(sum(reachable[1:-1])),
        waypoints_unreachable_reported=machine.waypoints_unreachable,
        path_ratio=path_length / reference if reference > 0 else None,
        astar_all_waypoints_m=float(astar_length),
        coverage_fraction=coverage_fraction(polygon, track[:, :2], spacing / 2) if len(track) else 0.0,
        failsafe=machine.failsafe_reason,
        completed=machine.phase.value == "done",
        crashed=bool(sim.crashed),
        seed=scenario.seed,
        altitude_agl_m=mission.altitude_agl_m,
        planner_ms_median=float(np.median(log.planner_ms)) if log.planner_ms else 0.0,
        cycle_ms_median=float(np.median(log.cycle_ms)) if log.cycle_ms else 0.0,
        collision_details=[
            {
                "t_s": c.t_ns * 1e-9,
                "kind": c.kind,
                "position_world_m": list(c.position_world_m),
                "speed_mps": c.speed_mps,
            }
            for c in sim.collisions
        ],
        unreachable=[list(u) for u in log.unreachable],
    )
    return summary, view


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``fly [--world SCENARIO.yaml] [--seed N] [--mission MISSION.yaml] --report DIR``."""
    parser = subparsers.add_parser("fly", help="fly a simulated survey mission and write a report")
    parser.add_argument("--world", type=Path, default=None, help="scenario YAML (default world when omitted)")
    parser.add_argument("--seed", type=int, default=None, help="overrides the scenario seed")
    parser.add_argument("--mission", type=Path, default=None, help="mission YAML (default: the world's area)")
    parser.add_argument("--report", type=Path, required=True, help="directory for report.md / report.json")
    parser.add_argument("--camera-width", type=int, default=320, help="render width in pixels (default 320)")
    parser.add_argument(
        "--known-map", action="store_true", help="check waypoints against the world's obstacles"
    )
    parser.add_argument(
        "--vehicle", default=None, help="fly over MAVLink the vehicle served there (e.g. tcp:127.0.0.1:5760)"
    )
    parser.add_argument(
        "--camera", default=None, help="with --vehicle: its camera stream (e.g. tcp:127.0.0.1:5770)"
    )
    parser.add_argument(
        "--no-station", action="store_true", help="fly without the detector and the embedded base station"
    )
    parser.add_argument(
        "--station-http",
        default="127.0.0.1:0",
        help="review page address HOST:PORT while flying (default: a free port on 127.0.0.1)",
    )
    parser.add_argument(
        "--detect-every", type=int, default=1, help="run the detector on every N-th frame (default 1)"
    )
    parser.set_defaults(func=_main)
    return parser


def _main(args) -> int:
    summary = run(
        args.report,
        args.world,
        args.seed,
        args.mission,
        camera_width_px=args.camera_width,
        known_map=args.known_map,
        vehicle_url=args.vehicle,
        camera_url=args.camera,
        station=not args.no_station,
        station_http=args.station_http,
        detect_every_n_frames=args.detect_every,
    )
    print(f"report: {args.report / 'report.md'}")  # noqa: T201 - the command's one line of output
    return 0 if summary.collisions == 0 else 1

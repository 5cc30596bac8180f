"""Simulated ~300 m survey at 5 m/s, LOW among the trees: VIO, VIO + GPS, VIO + GPS with 20 m jumps.

Targets (issue 3): VIO without GPS ATE (SE3-aligned) <= 0.5 % of the path length; VIO + GPS (sigma 1.5 m)
ATE <= 0.5 m (no alignment: ENU against ENU); with injected 20 m GPS jumps, no jump in the estimate larger
than 1 m. Also the front end's CPU and wall time per frame and the smoother's cost per keyframe (median;
``--profile`` prints what dominates).

The flight: a lawnmower over the default forest world (seed 7), routed by A* (``mission.simulated.astar``) on
the exact true map at the flight height (pybullet contact queries, obstacles grown by ``INFLATION_M``), cut at
the survey length, and flown on ground truth by the simulator's guided controller: a reference point runs
along the route at up to 5 m/s (slower into corners and over ground too steep for the climb and descent
limits), the vehicle faces along the route (yaw rate limited) and follows the terrain at ``--agl-m`` (3.3 m,
held within 2.5-4 m; the forward 0.12 m-baseline stereo sees no usable depth at survey heights of 16 m). This
bench measures the estimator, not the planner.

The front end is the real one (``mapping.odometry.StereoOdometry`` on rendered pairs, 640x480 by default, one
OpenCV thread) unless ``--synthetic-vo`` is given: VO results synthesised from ground truth plus noise
(``tests.mapping.vo_synthetic``), which benches the fusion without rendering. The front end runs once, as the
frames are rendered; its results are replayed into the three estimator configurations.

    .venv/bin/python bench/vio_sim.py [--synthetic-vo] [--seed 7] [--length-m 300] [--width 640 --height 480]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import logging
import platform
import pstats
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mapping.estimator import Estimator, EstimatorConfig
from mapping.evaluation import absolute_trajectory_error, path_length_m
from mapping.frames import rpy_from_rotation, wrap_angle
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.messages import (
    GpsFix,
    ImuSample,
    Message,
    NavState,
    StereoFrame,
    VelocitySetpoint,
    merge_by_time,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the test helpers
from mission.simulated.astar import flight_level_view, shortest_path
from sim.scenario import load_scenario
from sim.simulator import Simulator
from tests.mapping.vo_synthetic import SyntheticVo  # noqa: E402

logger = logging.getLogger(__name__)

SPEED_MPS = 5.0
AGL_M = 3.3
# Lawnmower corners, 40 + 20 + 80 + 40 + 80 + 40 = 300 m before A* detours; the route is cut at the length.
ROUTE_XY = [(0.0, 0.0), (40.0, 0.0), (40.0, 20.0), (-40.0, 20.0), (-40.0, -20.0), (40.0, -20.0), (0.0, -20.0)]
BOUNDS_XY_M = (-50.0, 50.0, -50.0, 50.0)
INFLATION_M = 1.2  # vehicle radius 0.25 m plus margin for the following error
STATIC_S = 10.0  # on the ground before take-off, as an autopilot waits for its EKF before arming
JUMP_EVERY = 10  # every 10th fix jumps by 20 m
JUMP_M = 20.0
CORNER_ACCEL_MPS2 = 1.5  # the reference slows into corners and speeds up out of them at this rate
MIN_CORNER_SPEED_MPS = 1.0
# Terrain following at 5 m/s over slopes up to 0.42 needs ~2.1 m/s of descent: the scenario's controller
# descent limit is raised from 1.5 to DESCENT_LIMIT_MPS; the reference slows where even that is not enough.
DESCENT_LIMIT_MPS = 2.5
MAX_TERRAIN_RATE_MPS = 1.8  # climb or descent the terrain may ask for at the reference speed
YAW_RATE_RADPS = np.radians(45.0)
POSITION_GAIN = 1.5  # 1/s, on the error to the reference point
CLIMB_GAIN = 3.0  # 1/s, on the height error above the terrain
MAX_CLIMB_MPS = 2.5  # the guided controller's limits
MAX_DESCENT_MPS = DESCENT_LIMIT_MPS


@dataclass
class Recording:
    rig: object = None
    home: object = None
    route_xy: np.ndarray | None = None
    vo: dict = field(default_factory=dict)  # t_ns -> VoResult
    frame_times_ns: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    gps: list = field(default_factory=list)
    truth: dict = field(default_factory=dict)  # t_ns -> NavState at frame times
    heights_agl_m: list = field(default_factory=list)  # at frame times, on the route (after the climb)
    speeds_mps: list = field(default_factory=list)  # horizontal, at frame times, on the route
    front_end_wall_s: list = field(default_factory=list)
    front_end_cpu_s: list = field(default_factory=list)
    collisions: list = field(default_factory=list)
    completed: bool = False


# ------------------------------------------------------------------------------------------------ route
def _nearest_free(view, xy: np.ndarray) -> np.ndarray:
    """The centre of the free cell nearest to ``xy`` (the point itself when it is free)."""
    free_rows, free_cols = np.nonzero(~view.mask)
    centres = view.corner_xy_m + (np.column_stack([free_cols, free_rows]) + 0.5) * view.resolution_m
    if not view.blocked(*xy):
        return np.asarray(xy, float)
    return centres[np.argmin(np.linalg.norm(centres - xy, axis=1))]


def cut_polyline(points: np.ndarray, length_m: float) -> np.ndarray:
    """The first ``length_m`` of a polyline (the whole of it when shorter)."""
    out = [points[0]]
    remaining = length_m
    for a, b in zip(points[:-1], points[1:], strict=True):
        step = float(np.linalg.norm(b - a))
        if step >= remaining:
            out.append(a + (b - a) * (remaining / max(step, 1e-9)))
            return np.array(out)
        out.append(b)
        remaining -= step
    return np.array(out)


def plan_route(world, length_m: float, agl_m: float = AGL_M, corners_xy=ROUTE_XY) -> np.ndarray:
    """A* (with string pulling) through ``corners_xy`` on the true map at ``agl_m``, cut at ``length_m``.

    Returns:
        (K, 2) ENU x, y of the route's vertices, metres.

    Raises:
        RuntimeError: a corner cannot be reached.
    """
    view = flight_level_view(world, agl_m, INFLATION_M, BOUNDS_XY_M, resolution_m=0.25)
    corners = [_nearest_free(view, np.asarray(c, float)) for c in corners_xy]
    route = [corners[0]]
    for goal in corners[1:]:
        leg = shortest_path(view, route[-1], goal)
        if leg is None:
            raise RuntimeError(f"no collision-free path to {goal} at {agl_m} m above ground")
        route.extend(leg[1:])
    return cut_polyline(np.array(route), length_m)


class RouteReference:
    """A point running along the route: its speed is limited into corners, where the terrain is too steep
    for the climb and descent limits at cruise speed, and at the start (it ends at speed: the recording
    stops there), with acceleration ramps between.

    Args:
        route_xy: (K, 2) vertices, metres.
        speed_mps: cruise speed.
        terrain_height_m: ``f(x, y) -> z`` of the ground (None: flat).
    """

    def __init__(self, route_xy: np.ndarray, speed_mps: float, terrain_height_m=None) -> None:
        self.route = np.asarray(route_xy, float)
        steps = np.diff(self.route, axis=0)
        self.lengths = np.linalg.norm(steps, axis=1)
        self.directions = steps / np.maximum(self.lengths, 1e-9)[:, None]
        self.s_vertices = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.total_m = float(self.s_vertices[-1])
        self.s_m = 0.0
        ds = 0.25
        self.s_grid = np.linspace(0.0, self.total_m, max(2, round(self.total_m / ds) + 1))
        limit = np.full(len(self.s_grid), speed_mps)
        if terrain_height_m is not None:
            xy = np.array([self.point(s)[0] for s in self.s_grid])
            slope = np.abs(np.gradient(np.asarray(terrain_height_m(xy[:, 0], xy[:, 1]), float), self.s_grid))
            window = max(1, round(3.0 / ds))  # the steepest ground within 3 m either side
            padded = np.pad(slope, window, mode="edge")
            steepest = np.lib.stride_tricks.sliding_window_view(padded, 2 * window + 1).max(axis=1)
            limit = np.minimum(limit, MAX_TERRAIN_RATE_MPS / np.maximum(steepest, 1e-6))
        for k in range(1, len(self.lengths)):  # corners, from the turn angle
            turn = np.arccos(np.clip(self.directions[k - 1] @ self.directions[k], -1.0, 1.0))
            index = int(np.argmin(np.abs(self.s_grid - self.s_vertices[k])))
            limit[index] = min(limit[index], speed_mps * np.cos(turn / 2.0) ** 2)
        limit = np.maximum(limit, MIN_CORNER_SPEED_MPS)
        limit[0] = 0.0  # from rest; the recording ends as the vehicle passes the end at speed
        step = np.diff(self.s_grid)
        for i in range(1, len(limit)):  # speeding up, then slowing down, at CORNER_ACCEL_MPS2
            limit[i] = min(limit[i], np.sqrt(limit[i - 1] ** 2 + 2.0 * CORNER_ACCEL_MPS2 * step[i - 1]))
        for i in range(len(limit) - 2, -1, -1):
            limit[i] = min(limit[i], np.sqrt(limit[i + 1] ** 2 + 2.0 * CORNER_ACCEL_MPS2 * step[i]))
        self.speed_grid = limit

    def speed_at(self, s_m: float) -> float:
        return float(np.interp(s_m, self.s_grid, self.speed_grid))

    def point(self, s_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, y, unit direction) at arc length ``s_m``."""
        k = int(np.clip(np.searchsorted(self.s_vertices, s_m, side="right") - 1, 0, len(self.lengths) - 1))
        return self.route[k] + self.directions[k] * (s_m - self.s_vertices[k]), self.directions[k]

    def advance(self, dt_s: float, vehicle_xy: np.ndarray, max_lead_m: float = 2.0) -> None:
        """Moves the point on, unless the vehicle has fallen ``max_lead_m`` behind it (along the route)."""
        xy, direction = self.point(self.s_m)
        if float((xy - vehicle_xy) @ direction) < max_lead_m:
            speed = max(self.speed_at(self.s_m), 0.3)
            self.s_m = min(self.total_m, self.s_m + speed * dt_s)

    @property
    def done(self) -> bool:
        return self.s_m >= self.total_m - 1e-6


def terrain_following_climb_mps(world, xy: np.ndarray, z_m: float, velocity_xy: np.ndarray, agl_m: float):
    """Vertical speed command: P on the height above the terrain plus the slope along the velocity."""
    ground = float(world.terrain_height_m(*xy))
    step = 0.5
    gradient = np.array(
        [
            world.terrain_height_m(xy[0] + step, xy[1]) - world.terrain_height_m(xy[0] - step, xy[1]),
            world.terrain_height_m(xy[0], xy[1] + step) - world.terrain_height_m(xy[0], xy[1] - step),
        ]
    ) / (2.0 * step)
    command = CLIMB_GAIN * (ground + agl_m - z_m) + float(gradient @ velocity_xy)
    return float(np.clip(command, -MAX_DESCENT_MPS, MAX_CLIMB_MPS))


# ----------------------------------------------------------------------------------------------- flight
def fly_route(
    sim,
    reference: RouteReference,
    yaw_target_rad: float,
    agl_m: float = AGL_M,
    static_s: float = STATIC_S,
    progress_desc: str = "survey m",
) -> Iterator[tuple[str, NavState, list[Message]]]:
    """Flies ``reference`` on ground truth with the guided controller, one IMU period a tick.

    Phases: ``"static"`` (zero velocity on the ground until ``static_s``), ``"climb"`` (terrain-following
    climb to ``agl_m`` above the ground while turning to the route's heading at most ``YAW_RATE_RADPS``), then
    ``"route"`` (following ``reference`` at its speed profile, ``agl_m`` above the terrain, yaw rate-limited).
    The flight stops at the route's end, on a collision or at a deadline (``static_s + 10 s`` plus three
    times the route's duration at ``SPEED_MPS``); a tqdm bar shows the route's metres flown.

    Args:
        sim: the simulator (a :class:`sim.simulator.Simulator`), on the ground at the route's start.
        reference: the route to follow; advanced in place (``reference.done`` tells whether it was flown).
        yaw_target_rad: the initial yaw target, ENU rad (the vehicle's yaw on the ground).
        agl_m: flight height above the terrain, metres.
        static_s: simulated seconds on the ground before take-off.
        progress_desc: the progress bar's label.

    Yields:
        ``(phase, truth, messages)`` each tick: the phase flown in it, the ground truth at its start (the pose
        its camera frame is rendered at; ``truth.t_ns`` is the tick's start) and the messages of
        ``sim.step()``, stepped before the yield.
    """
    yaw_target = yaw_target_rad
    phase = "static"
    deadline_s = static_s + 10.0 + 3.0 * reference.total_m / SPEED_MPS
    progress = tqdm(total=round(reference.total_m), desc=progress_desc, disable=None)
    try:
        while sim.t_s < deadline_s and not sim.collisions:
            state = sim.state
            position, velocity = state.position_world_m, state.velocity_world_mps
            _, direction = reference.point(reference.s_m)
            heading = float(np.arctan2(direction[1], direction[0]))
            if phase == "static":
                sim.set_setpoint(VelocitySetpoint(np.zeros(3)))
                if sim.t_s >= static_s:
                    phase = "climb"
            elif phase == "climb":
                climb = terrain_following_climb_mps(sim.world, position[:2], position[2], np.zeros(2), agl_m)
                yaw_target += np.clip(wrap_angle(heading - yaw_target), -1.0, 1.0) * YAW_RATE_RADPS * sim.dt_s
                sim.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, max(climb, 0.5)]), yaw_rad=yaw_target))
                if (
                    sim.height_above_ground_m() >= agl_m - 0.3
                    and abs(wrap_angle(heading - yaw_target)) < 0.05
                ):
                    phase = "route"
            else:
                before = reference.s_m
                reference.advance(sim.dt_s, position[:2])
                progress.update(round(reference.s_m) - round(before))
                if reference.done and float((position[:2] - reference.route[-1]) @ direction) > -0.5:
                    break
                xy, direction = reference.point(reference.s_m)
                command_xy = reference.speed_at(reference.s_m) * direction + POSITION_GAIN * (
                    xy - position[:2]
                )
                climb = terrain_following_climb_mps(sim.world, position[:2], position[2], velocity[:2], agl_m)
                step = np.clip(wrap_angle(heading - yaw_target), -1.0, 1.0)
                yaw_target = wrap_angle(yaw_target + step * YAW_RATE_RADPS * sim.dt_s)
                sim.set_setpoint(VelocitySetpoint(np.array([*command_xy, climb]), yaw_rad=yaw_target))
            truth = sim.ground_truth()  # the frame is rendered at this pose
            yield phase, truth, sim.step()
    finally:
        progress.close()


def fly_survey(
    seed: int = 7,
    synthetic_vo: bool = False,
    gps_sigma_m: float = 1.5,
    length_m: float = 300.0,
    width_px: int = 640,
    height_px: int = 480,
    agl_m: float = AGL_M,
    static_s: float = STATIC_S,
    corners_xy=ROUTE_XY,
) -> Recording:
    """Flies the route on ground truth; runs the front end on each frame as it is rendered (images are not
    kept). The flight stops at the route's end, on a collision or at a deadline."""
    scenario = load_scenario(seed=seed)
    scenario = scenario.model_copy(
        update={
            "gps": scenario.gps.model_copy(
                update={"horizontal_sigma_m": gps_sigma_m, "vertical_sigma_m": 2.0 * gps_sigma_m}
            ),
            "camera": scenario.camera.model_copy(update={"width_px": width_px, "height_px": height_px}),
            "controller": scenario.controller.model_copy(update={"max_speed_down_mps": DESCENT_LIMIT_MPS}),
        }
    )
    rec = Recording()
    with Simulator(scenario, render_stereo=not synthetic_vo) as sim:
        from sim.camera import rig_from_config

        rec.rig = sim.camera.rig if sim.camera is not None else rig_from_config(scenario.camera)
        rec.home = sim.tangent_plane
        rec.route_xy = plan_route(sim.world, length_m, agl_m, corners_xy)
        reference = RouteReference(rec.route_xy, SPEED_MPS, sim.world.terrain_height_m)
        if synthetic_vo:
            front_end = SyntheticVo(rec.rig, lambda t: rec.truth[t].T_world_body, np.random.default_rng(seed))
        else:
            from mapping.odometry import StereoOdometry

            front_end = StereoOdometry(rec.rig)
        frame_period_ns = round(1e9 / scenario.camera.rate_hz)
        ticks = fly_route(sim, reference, float(sim.state.yaw_rad), agl_m, static_s, "survey m")
        for phase, truth, messages in ticks:
            for message in messages:
                if isinstance(message, ImuSample):
                    rec.imu.append(message)
                elif isinstance(message, GpsFix):
                    rec.gps.append(message)
                elif isinstance(message, StereoFrame):
                    _record_frame(rec, message.t_ns, truth, front_end, message, sim, phase == "route")
            if synthetic_vo and sim.t_ns % frame_period_ns == 0:
                _record_frame(
                    rec, sim.t_ns, sim.ground_truth(), front_end, _Tick(sim.t_ns), sim, phase == "route"
                )
        rec.collisions = list(sim.collisions)
        rec.completed = reference.done and not rec.collisions
        if rec.collisions:
            logger.warning("collisions during the survey: %s", rec.collisions)
        if not rec.completed:
            logger.warning("the survey stopped at %.0f of %.0f m", reference.s_m, reference.total_m)
    return rec


def _record_frame(rec: Recording, t_ns: int, truth: NavState, front_end, frame, sim, in_route: bool) -> None:
    rec.truth[t_ns] = truth
    rec.frame_times_ns.append(t_ns)
    if in_route:
        rec.heights_agl_m.append(sim.height_above_ground_m())
        rec.speeds_mps.append(float(np.linalg.norm(truth.velocity_world_mps[:2])))
    wall, cpu = time.perf_counter(), time.process_time()
    rec.vo[t_ns] = front_end.process(frame)
    rec.front_end_cpu_s.append(time.process_time() - cpu)
    rec.front_end_wall_s.append(time.perf_counter() - wall)


@dataclass
class _Tick:
    t_ns: int


class _Replay:
    """A front end that returns the recorded result of each frame."""

    def __init__(self, results: dict) -> None:
        self.results = results

    def process(self, frame):
        return self.results[frame.t_ns]


def with_jumps(fixes: list[GpsFix], home, rng: np.random.Generator) -> list[GpsFix]:
    out = []
    for index, fix in enumerate(fixes):
        if index % JUMP_EVERY == JUMP_EVERY - 1:
            angle = rng.uniform(0, 2 * np.pi)
            enu = home.to_enu(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)
            enu[:2] += JUMP_M * np.array([np.cos(angle), np.sin(angle)])
            lat, lon, alt = home.to_wgs84(enu)
            fix = GpsFix(fix.t_ns, lat, lon, alt, fix.horizontal_accuracy_m, fix.vertical_accuracy_m,
                         fix.velocity_enu_mps, fix.num_satellites)  # fmt: skip
        out.append(fix)
    return out


# ------------------------------------------------------------------------------------------- estimation
def run_estimator(rec: Recording, gps: list[GpsFix], use_gps: bool, profile: bool = False):
    """(estimator, NavStates, smoother seconds per keyframe node, profiler or None) over the recording."""
    first = rec.truth[rec.frame_times_ns[0]]
    yaw0 = rpy_from_rotation(first.T_world_body[:3, :3])[2]  # the compass heading at take-off
    config = EstimatorConfig(use_gps=use_gps, initial_yaw_enu_rad=yaw0)
    estimator = Estimator(rec.rig, EUROC_IMU_NOISE, rec.home, config, front_end=_Replay(rec.vo))
    image = np.zeros((2, 2), np.uint8)
    frames = [StereoFrame(t, image, image) for t in rec.frame_times_ns]
    states: list[NavState] = []
    update_s = []
    profiler = cProfile.Profile() if profile else None
    for message in merge_by_time(frames, rec.imu, gps if use_gps else []):
        nodes = estimator.smoother.counters.nodes
        if profiler is not None and isinstance(message, StereoFrame):
            profiler.enable()
        state = estimator.process(message)
        if profiler is not None:
            profiler.disable()
        if estimator.smoother.counters.nodes > nodes:
            update_s.append(estimator.smoother.last_update_s)
        if state is not None:
            states.append(state)
    return estimator, states, update_s, profiler


@dataclass
class Score:
    """Figures of one estimator run, scored from take-off."""

    ate_m: float  # RMSE: SE3-aligned without GPS, unaligned (ENU against ENU) with GPS
    ate_first_m: float  # RMSE aligned by the first pose
    ate_max_m: float
    largest_extra_step_m: float  # per frame, the estimate's horizontal step beyond the true one
    statuses: dict
    states: list


def score(rec: Recording, states: list[NavState], use_gps: bool, static_s: float = STATIC_S) -> Score:
    states = [s for s in states if s.t_ns >= static_s * 1e9]
    reference = [rec.truth[s.t_ns] for s in states]
    ate = absolute_trajectory_error(states, reference, alignment="none" if use_gps else "se3")
    first = absolute_trajectory_error(states, reference, alignment="first")
    est_xy = np.array([s.position_world_m[:2] for s in states])
    ref_xy = np.array([r.position_world_m[:2] for r in reference])
    jumps = np.linalg.norm(np.diff(est_xy, axis=0) - np.diff(ref_xy, axis=0), axis=1)
    statuses = [s.status.value for s in states]
    return Score(
        float(ate.translation_m.rmse),
        float(first.translation_m.rmse),
        float(ate.translation_m.max),
        float(jumps.max()),
        {k: statuses.count(k) for k in ("ok", "degraded", "lost")},
        states,
    )


def survey_length_m(rec: Recording, static_s: float = STATIC_S) -> float:
    return float(path_length_m([rec.truth[t] for t in rec.frame_times_ns if t >= static_s * 1e9]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic-vo", action="store_true")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--gps-sigma-m", type=float, default=1.5)
    parser.add_argument("--length-m", type=float, default=300.0)
    parser.add_argument("--agl-m", type=float, default=AGL_M)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cv2.setNumThreads(1)
    tic = time.perf_counter()
    rec = fly_survey(
        args.seed, args.synthetic_vo, args.gps_sigma_m, args.length_m, args.width, args.height, args.agl_m
    )
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()} "
        f"(shared with other jobs: wall times are inflated, CPU times less so)"
    )
    length = survey_length_m(rec)
    kind = (
        "synthetic VO (ground truth + noise)"
        if args.synthetic_vo
        else f"real front end (StereoOdometry, {args.width}x{args.height})"
    )
    heights = np.array(rec.heights_agl_m)
    print(
        f"survey: {length:.0f} m flown (route {path_length_m_xy(rec.route_xy):.0f} m, A* on the true map) in "
        f"{rec.frame_times_ns[-1] * 1e-9 - STATIC_S:.0f} s after {STATIC_S:.0f} s on the ground, "
        f"{heights.min():.2f}-{heights.max():.2f} m above ground (median {np.median(heights):.2f}) on the "
        f"route, "
        f"horizontal speed median {np.median(rec.speeds_mps):.1f} m/s (>= 4.5 m/s "
        f"{100 * np.mean(np.array(rec.speeds_mps) >= 4.5):.0f} % of the time), "
        f"{len(rec.frame_times_ns)} frames, {kind}; collisions {len(rec.collisions)}, "
        f"completed {rec.completed}; flown and front end in {time.perf_counter() - tic:.0f} s"
    )
    if not args.synthetic_vo:
        statuses = [r.status.name for r in rec.vo.values()]
        print(
            f"  front end: CPU {1e3 * statistics.median(rec.front_end_cpu_s):.1f} ms per frame median "
            f"(p90 {1e3 * np.percentile(rec.front_end_cpu_s, 90):.1f}), wall "
            f"{1e3 * statistics.median(rec.front_end_wall_s):.1f} ms; status OK {statuses.count('OK')}, "
            f"FEW_FEATURES {statuses.count('FEW_FEATURES')}, LOST {statuses.count('LOST')}"
        )
    rng = np.random.default_rng(args.seed)
    cases = (
        ("VIO only", rec.gps, False),
        (f"VIO + GPS (sigma {args.gps_sigma_m} m)", rec.gps, True),
        (f"VIO + GPS, 20 m jump every {JUMP_EVERY}th fix", with_jumps(rec.gps, rec.home, rng), True),
    )
    for name, gps, use_gps in cases:
        estimator, states, update_s, profiler = run_estimator(rec, gps, use_gps, args.profile and not use_gps)
        result = score(rec, states, use_gps)
        counts = estimator.counters()
        if use_gps:
            figure = f"ATE RMSE {result.ate_m:.3f} m (no alignment)"
        else:
            figure = (
                f"ATE RMSE {result.ate_m:.3f} m = {100 * result.ate_m / length:.2f} % of path (SE3-aligned), "
                f"{result.ate_first_m:.3f} m = {100 * result.ate_first_m / length:.2f} % (first-pose aligned)"
            )
        line = (
            f"  {name:40s}: {figure}, max {result.ate_max_m:.2f} m; largest extra step "
            f"{result.largest_extra_step_m:.2f} m; status {result.statuses}"
        )
        if use_gps:
            line += f"; GPS accepted {counts['gps_accepted']}, gated {counts['gps_outliers']}"
        print(line)
        if not use_gps:
            print(
                f"    smoother: {1e3 * statistics.median(update_s):.2f} ms per keyframe node (median of "
                f"{len(update_s)}), p90 {1e3 * float(np.percentile(update_s, 90)):.2f} ms"
            )
        if profiler is not None:
            stream = io.StringIO()
            pstats.Stats(profiler, stream=stream).sort_stats("tottime").print_stats(8)
            print("    profile of Estimator.process on frames (tottime):")
            print("\n".join("      " + row for row in stream.getvalue().splitlines()[6:20] if row.strip()))


def path_length_m_xy(points_xy: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points_xy, axis=0), axis=1)))


if __name__ == "__main__":
    main()

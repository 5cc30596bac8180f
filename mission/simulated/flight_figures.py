"""The figures of a simulated flight, from the runner's log against the simulator's truth (report only).

:func:`summarise_flight` fills :class:`mission.simulated.report.FlightSummary`: collisions, waypoints
(total, reachable on the true map, reached), the true horizontal path flown while airborne against the A*
tour on the true map over the waypoints reached, ATE (estimate vs truth, world ENU, no alignment), coverage
of the polygon by the true survey track. :func:`heights_above_ground` gives the believed and the true height
above the terrain over the flight. ``sim`` is anything with the simulator's report attributes (``world``,
``collisions``, ``crashed``, ``t_s``): the in-process :class:`sim.simulator.Simulator` or a
:class:`mission.simulated.served_flight.ServedFlight`.
"""

from __future__ import annotations

import numpy as np

from mapping.evaluation import absolute_trajectory_error
from mission.onboard.mission_config import MissionConfig
from mission.onboard.runner import FlightLog, MissionRunner
from mission.simulated.astar import flight_level_view, tour_length_m
from mission.simulated.report import FlightSummary, coverage_fraction
from sim.scenario import Scenario

AIRBORNE_ABOVE_GROUND_M = 0.3  # true height above the terrain from which the path length counts
VIEW_MARGIN_M = 10.0  # the true map's view extends this far beyond the polygon and home


def heights_above_ground(log: FlightLog, sim) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(times s, believed height above ground m, true height above ground m) at the estimate times.

    The believed height is the odometry-frame altitude (the frame the terrain estimate is held in) less the
    runner's terrain estimate; None without a terrain estimate or truth.
    """
    if not log.ground_estimate or not log.truth:
        return None
    t_ground = np.array([t for t, _ in log.ground_estimate])
    ground = np.array([g for _, g in log.ground_estimate])
    t = np.array([s.t_ns * 1e-9 for s in log.estimated])
    est_z = np.array([s.position_world_m[2] for s in log.odometry])
    true = np.array([s.position_world_m for s in log.truth])
    believed = est_z - np.interp(t, t_ground, ground)
    actual = true[:, 2] - np.array([sim.world.terrain_height_m(x, y) for x, y in true[:, :2]])
    return t, believed, actual


def summarise_flight(
    runner: MissionRunner,
    log: FlightLog,
    sim,
    scenario: Scenario,
    mission: MissionConfig,
    polygon: np.ndarray,
    waypoints: np.ndarray,
    spacing_m: float,
    inflation_m: float,
):
    """The flight's :class:`FlightSummary` and the true map's flight-level view it was measured on.

    Args:
        runner: the runner after the flight (its state machine's waypoint results).
        log: the runner's log, with truth.
        sim: the simulator or served flight (see the module docstring).
        scenario: the scenario flown (its seed is reported).
        mission: the mission flown (its altitude sets the flight level).
        polygon: (N, 2) survey polygon, world ENU metres.
        waypoints: (M, 2) waypoints flown, world ENU metres.
        spacing_m: line spacing; coverage counts the polygon within half of it of the survey track.
        inflation_m: the vehicle radius plus the safety margin, grown onto the true obstacles for A*.
    """
    truth = np.array([s.position_world_m for s in log.truth]).reshape(-1, 3)
    est = np.array([s.position_world_m for s in log.estimated]).reshape(-1, 3)
    airborne = (
        truth[
            truth[:, 2] - np.array([sim.world.terrain_height_m(x, y) for x, y in truth[:, :2]])
            > AIRBORNE_ABOVE_GROUND_M
        ]
        if len(truth)
        else truth
    )
    path_length = (
        float(np.sum(np.linalg.norm(np.diff(airborne[:, :2], axis=0), axis=1))) if len(airborne) > 1 else 0.0
    )
    lo = np.minimum(polygon.min(axis=0), 0.0) - VIEW_MARGIN_M
    hi = np.maximum(polygon.max(axis=0), 0.0) + VIEW_MARGIN_M
    view = flight_level_view(sim.world, mission.altitude_agl_m, inflation_m, (lo[0], hi[0], lo[1], hi[1]))
    back_home = [[0.0, 0.0]] if mission.end == "return" else np.zeros((0, 2))
    tour = np.vstack([[0.0, 0.0], waypoints, back_home])
    astar_length, reachable = tour_length_m(view, tour)
    ate = float("nan")
    if len(est) and len(est) == len(truth):
        ate = float(absolute_trajectory_error(log.estimated, log.truth, alignment="none").translation_m.rmse)
    survey = np.array([p in ("transit", "survey") for p in log.phases])
    track = truth[: len(survey)][survey[: len(truth)]] if len(truth) else truth
    velocities = np.array([s.velocity_world_mps for s in log.truth]).reshape(-1, 3)[: len(survey)]
    surveying = np.linalg.norm(velocities[survey[: len(velocities)], :2], axis=1)
    limits = np.array(log.speed_limits, dtype=float).reshape(-1, 3)
    slowed = float(np.mean(limits[:, 2] < limits[:, 1] - 0.05)) if len(limits) else 0.0
    machine = runner.machine
    # The reference for the path ratio covers the same waypoints the vehicle actually reached.
    visited = [k for k, r in enumerate(machine.results) if r.status == "reached"]
    reference, _ = tour_length_m(view, np.vstack([[0.0, 0.0], waypoints[visited], back_home]))
    summary = FlightSummary(
        collisions=len(sim.collisions),
        waypoints_total=len(waypoints),
        waypoints_reached=machine.waypoints_reached,
        path_length_m=path_length,
        astar_length_m=float(reference),
        ate_rmse_m=ate,
        duration_s=float(sim.t_s),
        waypoints_reachable=int(sum(reachable[1 : 1 + len(waypoints)])),
        waypoints_unreachable_reported=machine.waypoints_unreachable,
        path_ratio=path_length / reference if reference > 0 else None,
        astar_all_waypoints_m=float(astar_length),
        coverage_fraction=coverage_fraction(polygon, track[:, :2], spacing_m / 2) if len(track) else 0.0,
        failsafe=machine.failsafe_reason,
        completed=machine.phase.value == "done",
        crashed=bool(sim.crashed),
        seed=scenario.seed,
        altitude_agl_m=mission.altitude_agl_m,
        planner_ms_median=float(np.median(log.planner_ms)) if log.planner_ms else 0.0,
        cycle_ms_median=float(np.median(log.cycle_ms)) if log.cycle_ms else 0.0,
        mission_speed_mps=mission.speed_mps,
        mean_speed_mps=float(np.mean(surveying)) if len(surveying) else 0.0,
        slowed_by_unseen_fraction=slowed,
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

"""The scripted (open-loop) survey behind ``sylvan record-survey``: take off, fly a lawnmower over the
survey area above the canopy, return, land, recording what the sensors saw.

It flies fixed position setpoints on the simulator's ground truth (no estimator, no obstacle avoidance: the
route clears the tallest object), so the recording is a clean dataset for the estimator and mapper. The
lines are planned by :mod:`mission.onboard.survey` (see :func:`survey_waypoints`).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.messages import VelocitySetpoint
from mission.onboard.survey import lawnmower_rectangle, lines_to_waypoints
from sim.controller import PositionSetpoint
from sim.picture import write_world_picture
from sim.recorder import Recorder
from sim.scenario import Scenario
from sim.simulator import Simulator
from sim.world_config import SurveyAreaConfig

log = logging.getLogger(__name__)

WAYPOINT_REACHED_M = 1.0
LANDING_FLARE_M = 2.0
TRACK_PERIOD_NS = 200_000_000  # the drawn trajectory is sampled at 5 Hz
LANDING_DESCENT_MPS = 0.5
CANOPY_CLEARANCE_M = 4.0


@dataclass
class SurveySummary:
    """What a scripted survey did (written as summary.json)."""

    duration_s: float
    distance_flown_m: float
    altitude_agl_m: float
    waypoints: int
    waypoints_reached: int
    frames: int
    imu_samples: int
    gps_fixes: int
    collisions: list[dict] = field(default_factory=list)
    landed: bool = False
    dataset_dir: str = ""
    picture: str = ""


def survey_waypoints(area: SurveyAreaConfig, spacing_m: float) -> np.ndarray:
    """Lawnmower waypoints (N, 2), world ENU metres, over the survey rectangle: lines along x from
    ``xmin_m`` to ``xmax_m``, ``spacing_m`` apart, the first on ``ymin_m``
    (:func:`mission.onboard.survey.lawnmower_rectangle`)."""
    lines = lawnmower_rectangle(area.xmin_m, area.xmax_m, area.ymin_m, area.ymax_m, spacing_m)
    return lines_to_waypoints(lines)


def survey_altitude_m(simulator: Simulator) -> float:
    """Flying height (world z) that clears the tallest object by ``CANOPY_CLEARANCE_M``."""
    tops = [obj.position_world_m[2] + obj.height_m for obj in simulator.world.obstacles()]
    return float(max(tops, default=simulator.world.terrain_height_m(0.0, 0.0)) + CANOPY_CLEARANCE_M)


def _fly_to(
    simulator: Simulator, target: np.ndarray, yaw_rad: float | None, timeout_s: float, on_step
) -> bool:
    simulator.set_setpoint(PositionSetpoint(target, yaw_rad))
    for _ in range(round(timeout_s / simulator.dt_s)):
        on_step()
        if simulator.crashed:
            return False
        if np.linalg.norm(simulator.state.position_world_m - target) < WAYPOINT_REACHED_M:
            return True
    log.warning("waypoint %s not reached within %.0f s", np.round(target, 1), timeout_s)
    return False


def _land(simulator: Simulator, on_step, timeout_s: float = 30.0) -> bool:
    """Descends slowly until the simulator reports touchdown, then idles two seconds on the ground."""
    simulator.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, -LANDING_DESCENT_MPS])))
    for _ in range(round(timeout_s / simulator.dt_s)):
        on_step()
        if simulator.landed or simulator.crashed:
            break
    for _ in range(round(2.0 / simulator.dt_s)):
        on_step()
    return simulator.landed and not simulator.crashed


def run_scripted_survey(
    scenario: Scenario,
    out_dir: str | Path,
    line_spacing_m: float = 20.0,
    speed_hint_mps: float = 5.0,
    progress: bool = True,
    parallel_render: bool | None = None,
) -> SurveySummary:
    """Flies the scripted survey of ``scenario`` and writes the recording, a picture and a summary.

    Args:
        scenario: the world, vehicle and sensors.
        out_dir: output folder: ``dataset/`` (EuRoC layout), ``world.png``, ``summary.json``.
        line_spacing_m: distance between survey lines, metres.
        speed_hint_mps: used only to size per-waypoint timeouts.
        progress: show a progress bar of simulated time.
        parallel_render: render the right image on a second core (default: when the machine has two).

    Returns:
        The summary, also written as ``summary.json``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if parallel_render is None:
        parallel_render = (os.cpu_count() or 1) >= 2
    camera = scenario.camera.model_copy(update={"parallel_right_image": parallel_render})
    scenario = scenario.model_copy(update={"camera": camera})
    with Simulator(scenario) as simulator, Recorder(simulator, out_dir / "dataset") as recorder:
        area = scenario.world.survey_area
        altitude_m = survey_altitude_m(simulator)
        xy = survey_waypoints(area, line_spacing_m)
        home = simulator.state.position_world_m.copy()
        route = [np.array([home[0], home[1], altitude_m])]
        route += [np.array([x, y, altitude_m]) for x, y in xy]
        route += [np.array([home[0], home[1], altitude_m])]
        bar = tqdm(desc="simulated survey", unit="sim s", disable=not progress, total=None)
        travelled = [0.0]
        last = [home.copy()]
        track = [home.copy()]

        def on_step() -> None:
            recorder.write_ground_truth()
            recorder.write(simulator.step())
            position = simulator.state.position_world_m
            travelled[0] += float(np.linalg.norm(position - last[0]))
            last[0] = position.copy()
            if simulator.t_ns % TRACK_PERIOD_NS == 0:
                track.append(position.copy())
            if simulator.t_ns % 1_000_000_000 == 0:
                bar.update(1)

        reached = 0
        previous = home
        for target in route:
            direction = target[:2] - previous[:2]
            yaw = float(np.arctan2(direction[1], direction[0])) if np.linalg.norm(direction) > 1.0 else None
            timeout_s = 20.0 + 3.0 * np.linalg.norm(target - previous) / speed_hint_mps
            if _fly_to(simulator, target, yaw, timeout_s, on_step):
                reached += 1
            if simulator.crashed:
                break
            previous = target
        if not simulator.crashed:
            _fly_to(simulator, home + [0.0, 0.0, LANDING_FLARE_M], None, 60.0, on_step)
            _land(simulator, on_step)
        bar.close()
        picture = write_world_picture(
            simulator.world,
            out_dir / "world.png",
            camera=simulator.camera,
            trajectory_world_m=np.array(track),
        )
        summary = SurveySummary(
            duration_s=simulator.t_s,
            distance_flown_m=travelled[0],
            altitude_agl_m=altitude_m - float(home[2]),
            waypoints=len(route),
            waypoints_reached=reached,
            frames=recorder.counts["frames"],
            imu_samples=recorder.counts["imu"],
            gps_fixes=recorder.counts["gps"],
            collisions=[asdict(c) for c in simulator.collisions],
            landed=simulator.landed and not simulator.crashed,
            dataset_dir=str(out_dir / "dataset"),
            picture=str(picture),
        )
    (out_dir / "summary.json").write_text(json.dumps(asdict(summary), indent=2))
    return summary

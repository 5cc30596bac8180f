"""Simulated 300 m survey at 5 m/s over the default forest world: VIO, VIO + GPS, VIO + GPS with 20 m jumps.

Targets (issue 3): VIO without GPS ATE (SE3-aligned) <= 0.5 % of the path length; VIO + GPS (sigma 1.5 m)
ATE <= 0.5 m (no alignment: ENU against ENU); with injected 20 m GPS jumps, no jump in the estimate larger
than 1 m. Also the smoother's cost per keyframe (median; ``--profile`` prints what dominates).

The front end is the real one (``mapping.odometry.StereoOdometry`` on rendered 640x480 pairs) unless
``--synthetic-vo`` is given: VO results synthesised from ground truth plus noise (``mapping.vo_synthetic``),
which benches the fusion without rendering. The front end runs once; its results are replayed into the three
estimator configurations.

    .venv/bin/python bench/vio_sim.py [--synthetic-vo] [--seed 7] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import logging
import platform
import pstats
import statistics
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from mapping.estimator import Estimator, EstimatorConfig
from mapping.evaluation import absolute_trajectory_error, path_length_m
from mapping.frames import rpy_from_rotation
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame, merge_by_time
from mapping.vo_synthetic import SyntheticVo
from sim.controller import VelocitySetpoint
from sim.scenario import load_scenario
from sim.scripted_survey import survey_altitude_m
from sim.simulator import Simulator

SPEED_MPS = 5.0
# 40 + 20 + 80 + 40 + 80 + 40 = 300 m at survey height, starting above home.
ROUTE_XY = [(0.0, 0.0), (40.0, 0.0), (40.0, 20.0), (-40.0, 20.0), (-40.0, -20.0), (40.0, -20.0), (0.0, -20.0)]
STATIC_S = 10.0  # on the ground before take-off, as an autopilot waits for its EKF before arming
JUMP_EVERY = 10  # every 10th fix jumps by 20 m
JUMP_M = 20.0


@dataclass
class Recording:
    rig: object = None
    home: object = None
    vo: dict = field(default_factory=dict)  # t_ns -> VoResult
    frame_times_ns: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    gps: list = field(default_factory=list)
    truth: dict = field(default_factory=dict)  # t_ns -> NavState at frame times
    front_end_s: list = field(default_factory=list)


def fly_survey(seed: int, synthetic_vo: bool, gps_sigma_m: float) -> Recording:
    """Flies the route; runs the front end on each frame as it is rendered (images are not kept)."""
    scenario = load_scenario(seed=seed)
    scenario = scenario.model_copy(
        update={
            "gps": scenario.gps.model_copy(
                update={"horizontal_sigma_m": gps_sigma_m, "vertical_sigma_m": 2.0 * gps_sigma_m}
            )
        }
    )
    rec = Recording()
    with Simulator(scenario, render_stereo=not synthetic_vo) as sim:
        from sim.camera import rig_from_config

        rec.rig = sim.camera.rig if sim.camera is not None else rig_from_config(scenario.camera)
        rec.home = sim.tangent_plane
        if synthetic_vo:
            front_end = SyntheticVo(rec.rig, lambda t: rec.truth[t].T_world_body, np.random.default_rng(seed))
        else:
            from mapping.odometry import StereoOdometry

            front_end = StereoOdometry(rec.rig)
        altitude = survey_altitude_m(sim)
        frame_period_ns = round(1e9 / scenario.camera.rate_hz)
        waypoints = [np.array([x, y, altitude]) for x, y in ROUTE_XY]
        phase, target_index = "static", 0
        progress = tqdm(total=len(waypoints), desc="survey legs", disable=None)
        deadline_s = 200.0
        while sim.t_s < deadline_s:
            position = sim.state.position_world_m
            if phase == "static":
                sim.set_setpoint(VelocitySetpoint(np.zeros(3)))
                if sim.t_s >= STATIC_S:
                    phase = "climb"
            if phase == "climb":
                sim.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, 2.0])))
                if position[2] >= altitude - 0.5:
                    phase = "route"
            if phase == "route":
                target = waypoints[target_index]
                error = target - position
                if np.linalg.norm(error[:2]) < 1.0:
                    target_index += 1
                    progress.update(1)
                    if target_index == len(waypoints):
                        break
                    continue
                horizontal = error[:2] / max(np.linalg.norm(error[:2]), 1e-6) * SPEED_MPS
                sim.set_setpoint(VelocitySetpoint(np.array([*horizontal, 1.0 * error[2]])))
            truth = sim.ground_truth()
            for message in sim.step():
                if isinstance(message, ImuSample):
                    rec.imu.append(message)
                elif isinstance(message, GpsFix):
                    rec.gps.append(message)
                elif isinstance(message, StereoFrame):
                    rec.truth[message.t_ns] = truth
                    rec.frame_times_ns.append(message.t_ns)
                    tic = time.perf_counter()
                    rec.vo[message.t_ns] = front_end.process(message)
                    rec.front_end_s.append(time.perf_counter() - tic)
            if synthetic_vo and sim.t_ns % frame_period_ns == 0:
                rec.truth[sim.t_ns] = sim.ground_truth()
                rec.frame_times_ns.append(sim.t_ns)
                rec.vo[sim.t_ns] = front_end.process(_Tick(sim.t_ns))
        progress.close()
        if sim.collisions:
            logging.warning("collisions during the survey: %s", sim.collisions)
    return rec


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


def run_estimator(rec: Recording, gps: list[GpsFix], use_gps: bool, profile: bool = False):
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic-vo", action="store_true")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--gps-sigma-m", type=float, default=1.5)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    tic = time.perf_counter()
    rec = fly_survey(args.seed, args.synthetic_vo, args.gps_sigma_m)
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    truth = [rec.truth[t] for t in rec.frame_times_ns if t >= STATIC_S * 1e9]
    length = path_length_m(truth)
    kind = "synthetic VO (ground truth + noise)" if args.synthetic_vo else "real front end (StereoOdometry)"
    print(
        f"survey: {length:.0f} m in {rec.frame_times_ns[-1] * 1e-9 - STATIC_S:.0f} s "
        f"(after {STATIC_S:.0f} s on the ground), "
        f"{len(rec.frame_times_ns)} frames, {kind}; flown and front end in {time.perf_counter() - tic:.0f} s"
    )
    if rec.front_end_s and not args.synthetic_vo:
        statuses = [r.status.name for r in rec.vo.values()]
        print(
            f"  front end: {1e3 * statistics.median(rec.front_end_s):.1f} ms per frame (median), "
            f"OK {statuses.count('OK')}, FEW {statuses.count('FEW_FEATURES')}, LOST {statuses.count('LOST')}"
        )
    rng = np.random.default_rng(args.seed)
    cases = (
        ("VIO only", rec.gps, False),
        (f"VIO + GPS (sigma {args.gps_sigma_m} m)", rec.gps, True),
        (f"VIO + GPS, 20 m jump every {JUMP_EVERY}th fix", with_jumps(rec.gps, rec.home, rng), True),
    )
    for name, gps, use_gps in cases:
        estimator, states, update_s, profiler = run_estimator(rec, gps, use_gps, args.profile and not use_gps)
        states = [s for s in states if s.t_ns >= STATIC_S * 1e9]  # scored from take-off
        reference = [rec.truth[s.t_ns] for s in states]
        if use_gps:
            ate = absolute_trajectory_error(states, reference, alignment="none")
        else:
            ate = absolute_trajectory_error(states, reference, alignment="se3")
        est_xy = np.array([s.position_world_m[:2] for s in states])
        ref_xy = np.array([r.position_world_m[:2] for r in reference])
        jumps = np.linalg.norm(np.diff(est_xy, axis=0) - np.diff(ref_xy, axis=0), axis=1)
        settled = np.ones(len(states) - 1, dtype=bool)
        counts = estimator.counters()
        statuses = [s.status.value for s in states]
        line = (
            f"  {name:40s}: ATE RMSE {ate.translation_m.rmse:.3f} m "
            f"({100 * ate.translation_m.rmse / length:.2f} % "
            f"of path, {'no' if use_gps else 'SE3'} alignment), max {ate.translation_m.max:.2f} m; "
            f"largest extra step {jumps[settled].max():.2f} m; "
            f"status ok {statuses.count('ok')} / degraded {statuses.count('degraded')} / "
            f"lost {statuses.count('lost')}"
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


if __name__ == "__main__":
    main()

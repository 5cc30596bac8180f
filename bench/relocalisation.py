"""Relocalisation against a saved survey map: two simulated flights over one forest, and one over another.

Target (issue 18): >= 95 % of a second flight's frames over the same area localise within 0.5 m (map frame);
no wrong relocalisation; and a flight over ANOTHER seed's world with the first's map never relocalises (a
forest repeats itself).

The flights are bench/vio_sim.py's: a lawnmower routed by A* on the true map at 3.3 m above the ground among
the trees (the forward 0.12 m stereo sees no depth at survey heights), flown at up to 5 m/s on ground truth
by the guided controller; GPS off. The estimator is the real one (StereoOdometry on rendered 640x480 pairs ->
visual-inertial smoother, no GPS, the compass heading at take-off), with a
:class:`mapping.map_session.MapSession` beside it, as ``sylvan replay --save-map / --load-map`` runs it:

1. flight A over world ``--seed`` (vio_sim's route from the origin) -> its map, saved with
   :func:`mapping.map_file.save_map` and loaded back with :func:`mapping.map_file.load_map` (the file's round
   trip is part of the figure);
2. flight B over the same world on another track (lines 3 m inside A's) from the same home (a second flight
   of a survey takes off from the drone's base), parked 0.3 rad off A's heading, with a compass 0.1 rad wrong
   (so B's own frame is not A's: 5 m apart 50 m out), with A's map: the fraction of B's frames from take-off
   whose map-frame position is within 0.5 m of the ground truth moved into A's map frame (by the SE3
   alignment of A's estimate to its ground truth), the time from take-off to the first relocalisation,
   relocalisations refused (verified matches waiting for a consensus, matches refused by the jump gate),
   wrong relocalisations (accepted ones after which the position is more than 0.5 m off), and the same
   fraction for B's estimate without the map;
3. flight B' (``--other-take-off``): as B but taking off 5.8 m from A's home, 0.5 rad off its heading, with a
   true compass: the map frame must come from the relocalisation alone, and it waits until B' sees what A saw;
4. flight C over world ``--other-seed`` on B's track with A's map: relocalisations accepted (target 0) and
   single matches that passed the geometric verification (the consensus refused them).

    .venv/bin/python bench/relocalisation.py [--seed 7] [--other-seed 8] [--length-m 300] [--other-take-off]
        [--skip-other]
"""

from __future__ import annotations

import argparse
import logging
import platform
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for bench.vio_sim

from bench.vio_sim import (  # noqa: E402
    AGL_M,
    DESCENT_LIMIT_MPS,
    ROUTE_XY,
    SPEED_MPS,
    STATIC_S,
    RouteReference,
    fly_route,
    plan_route,
)
from mapping.estimator import Estimator, EstimatorConfig  # noqa: E402
from mapping.evaluation import umeyama_alignment  # noqa: E402
from mapping.features import to_grey  # noqa: E402
from mapping.imu_preintegration import EUROC_IMU_NOISE  # noqa: E402
from mapping.map_file import RigFingerprint, load_map, save_map  # noqa: E402
from mapping.map_session import MapSession  # noqa: E402
from mapping.messages import GpsFix, StereoFrame  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.simulator import Simulator  # noqa: E402

logger = logging.getLogger(__name__)

WITHIN_M = 0.5
# B's track: from A's home (0, 0), lines 3 m inside A's; B' takes off 5.8 m from A's home, behind.
SAME_HOME_TRACK_XY = [(0.0, 0.0), (37.0, 3.0), (37.0, 17.0), (-37.0, 17.0), (-37.0, -17.0), (37.0, -17.0)]
OTHER_TRACK_XY = [(-5.0, 3.0), *SAME_HOME_TRACK_XY[1:]]
SAME_HOME_YAW_RAD = 0.3
COMPASS_ERROR_RAD = 0.1
OTHER_START_YAW_RAD = 0.5


@dataclass
class FlightRun:
    """One flight's estimate (odometry and map frame) and truth at each estimated frame."""

    t_ns: list = field(default_factory=list)
    odom_xyz: list = field(default_factory=list)
    map_xyz: list = field(default_factory=list)
    truth_xyz: list = field(default_factory=list)
    relocalised: list = field(default_factory=list)  # per frame: the map session had relocalised
    events: list = field(default_factory=list)  # (frame index, RelocalisationResult) of accepted queries
    queries: list = field(default_factory=list)  # (t_ns, RelocalisationResult) of every query
    take_off_ns: int = 0
    session: MapSession | None = None
    completed: bool = False
    collisions: int = 0
    wall_s: float = 0.0


def fly(
    seed: int,
    corners_xy,
    start_yaw_rad: float,
    prior_map,
    length_m: float,
    width_px: int,
    height_px: int,
    compass_error_rad: float = 0.0,
) -> FlightRun:
    """Flies one survey on ground truth with the real estimator (GPS off) and a map session beside it."""
    scenario = load_scenario(seed=seed)
    scenario = scenario.model_copy(
        update={
            "camera": scenario.camera.model_copy(update={"width_px": width_px, "height_px": height_px}),
            "controller": scenario.controller.model_copy(update={"max_speed_down_mps": DESCENT_LIMIT_MPS}),
        }
    )
    run = FlightRun()
    tic = time.perf_counter()
    with Simulator(scenario) as sim:
        route = plan_route(sim.world, length_m, AGL_M, corners_xy)
        sim.reset_on_ground(float(route[0, 0]), float(route[0, 1]), start_yaw_rad)
        reference = RouteReference(route, SPEED_MPS, sim.world.terrain_height_m)
        # The compass at take-off, ``compass_error_rad`` off.
        config = EstimatorConfig(use_gps=False, initial_yaw_enu_rad=start_yaw_rad + compass_error_rad)
        estimator = Estimator(sim.camera.rig, EUROC_IMU_NOISE, sim.tangent_plane, config)
        rectification = estimator.front_end.rectification
        session = MapSession(estimator.front_end.rig, prior_map)
        run.session = session
        for phase, truth, messages in fly_route(
            sim, reference, start_yaw_rad, AGL_M, STATIC_S, f"flight seed {seed}"
        ):
            if phase != "static" and not run.take_off_ns:
                run.take_off_ns = truth.t_ns
            for message in messages:
                if isinstance(message, GpsFix):
                    continue  # GPS off
                state = estimator.process(message)
                if state is None or not isinstance(message, StereoFrame):
                    continue
                result = None
                if session.wants_keyframe(state.T_world_body):
                    left, right = rectification.rectify(
                        to_grey(message.image_left), to_grey(message.image_right)
                    )
                    result = session.observe(message.t_ns, left, right, state.T_world_body)
                if result is not None:
                    run.queries.append((message.t_ns, result))
                if result is not None and result.accepted:
                    run.events.append((len(run.t_ns), result))
                run.t_ns.append(message.t_ns)
                run.odom_xyz.append(state.position_world_m.copy())
                run.map_xyz.append(session.to_map(state.T_world_body)[:3, 3])
                run.truth_xyz.append(truth.position_world_m.copy())
                run.relocalised.append(session.relocalised)
        run.collisions = len(sim.collisions)
        run.completed = reference.done and not sim.collisions
    run.wall_s = time.perf_counter() - tic
    return run


def truth_into_map(run_a: FlightRun) -> np.ndarray:
    """T_map_truth: the SE3 alignment of flight A's estimate (the map frame) to its truth, inverted."""
    return np.linalg.inv(umeyama_alignment(np.array(run_a.odom_xyz), np.array(run_a.truth_xyz)))


def score(run: FlightRun, T_map_truth: np.ndarray) -> dict:
    """Figures of a flight with a loaded map, from take-off."""
    t_ns = np.array(run.t_ns)
    truth = np.array(run.truth_xyz) @ T_map_truth[:3, :3].T + T_map_truth[:3, 3]
    errors_m = np.linalg.norm(np.array(run.map_xyz) - truth, axis=1)
    flying = t_ns >= run.take_off_ns
    wrong = [index for index, _ in run.events if errors_m[index] > WITHIN_M]
    odom_errors_m = np.linalg.norm(np.array(run.odom_xyz) - truth, axis=1)
    counts = run.session.summary()
    first_ns = counts.get("first_relocalised_t_ns")
    relocalised = np.array(run.relocalised)
    return {
        "frames": int(flying.sum()),
        "within": float(np.mean(errors_m[flying] <= WITHIN_M)),
        "within_relocalised": float(np.mean(errors_m[flying & relocalised] <= WITHIN_M))
        if (flying & relocalised).any()
        else float("nan"),
        "error_median_m": float(np.median(errors_m[flying & relocalised]))
        if (flying & relocalised).any()
        else None,
        "error_p95_m": float(np.percentile(errors_m[flying & relocalised], 95))
        if (flying & relocalised).any()
        else None,
        "within_without_map": float(np.mean(odom_errors_m[flying] <= WITHIN_M)),
        "first_s": None if first_ns is None else (first_ns - run.take_off_ns) * 1e-9,
        "wrong": len(wrong),
        "counts": counts,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--other-seed", type=int, default=8)
    parser.add_argument("--length-m", type=float, default=300.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--skip-other", action="store_true", help="no flight over the other world")
    parser.add_argument("--other-take-off", action="store_true", help="also fly B' (another take-off spot)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cv2.setNumThreads(1)
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()} (shared)"
    )
    size = (args.width, args.height)
    run_a = fly(args.seed, ROUTE_XY, 0.0, None, args.length_m, *size)
    with tempfile.TemporaryDirectory() as folder:
        path = save_map(Path(folder) / "a.map", run_a.session.keyframe_map(), home=None, heading="enu")
        map_bytes = path.stat().st_size
        prior = load_map(path, rig=RigFingerprint.of_map(run_a.session.keyframe_map()), home=None)
    print(
        f"flight A (seed {args.seed}, map): {len(run_a.t_ns)} frames, "
        f"{run_a.session.num_keyframes} keyframes, "
        f"map file {map_bytes / 1e6:.1f} MB; completed {run_a.completed}, collisions {run_a.collisions}, "
        f"{run_a.wall_s:.0f} s"
    )
    T_map_truth = truth_into_map(run_a)
    flights = [("B", "same home, other track, compass 0.1 rad off", SAME_HOME_TRACK_XY, SAME_HOME_YAW_RAD,
                COMPASS_ERROR_RAD)]  # fmt: skip
    if args.other_take_off:
        flights.append(("B'", "take-off 5.8 m away, other track", OTHER_TRACK_XY, OTHER_START_YAW_RAD, 0.0))
    for name, words, corners, yaw, compass in flights:
        run = fly(args.seed, corners, yaw, prior, args.length_m, *size, compass_error_rad=compass)
        b = score(run, T_map_truth)
        print(
            f"flight {name} (seed {args.seed}, {words}, A's map): {b['frames']} frames from take-off; within "
            f"{WITHIN_M} m of truth in the map frame: {100 * b['within']:.1f} % (target >= 95 %; without the "
            f"map {100 * b['within_without_map']:.1f} %; after the first relocalisation "
            f"{100 * b['within_relocalised']:.1f} %, error median {_m(b['error_median_m'])}, p95 "
            f"{_m(b['error_p95_m'])}); first relocalisation {_s(b['first_s'])} after take-off; wrong "
            f"relocalisations {b['wrong']}; completed {run.completed}, collisions {run.collisions}, "
            f"{run.wall_s:.0f} s"
        )
        print(f"  map session: {b['counts']}")
    if args.skip_other:
        return
    run_c = fly(args.other_seed, SAME_HOME_TRACK_XY, SAME_HOME_YAW_RAD, prior, args.length_m, *size,
                compass_error_rad=COMPASS_ERROR_RAD)  # fmt: skip
    c = run_c.session.summary()
    print(
        f"flight C (seed {args.other_seed}, another forest, B's track, A's map): relocalisations accepted "
        f"{c.get('relocalisations', 0)} (target 0), verified single matches left waiting for a consensus "
        f"{c.get('awaiting_consensus', 0)} of {c.get('queries', 0)} queries; {len(run_c.t_ns)} frames, "
        f"{run_c.wall_s:.0f} s"
    )
    print(f"  map session: {c}")


def _m(value) -> str:
    return "n/a" if value is None else f"{value:.3f} m"


def _s(value) -> str:
    return "never" if value is None else f"{value:.1f} s"


if __name__ == "__main__":
    main()

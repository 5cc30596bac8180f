"""Simulated survey with GPS off and a return home: VIO alone against VIO with loop closure; false loops.

Targets (issue 18): ATE after loop closure <= 1/3 of VIO alone; zero false loops accepted on 20 seeded worlds.

The flight is :func:`bench.vio_sim.fly_survey` (LOW among the trees, 3.3 m AGL, 5 m/s, flown on ground truth
by the simulator's guided controller, A* on the true map) over a closed route that ends by flying over its
start in the start's heading: ``(0, 0) -> (40, 0) -> (40, 20) -> (-20, 20) -> (-20, 0) -> (15, 0)`` (the
forward camera sees the start's view again). The real front end (``StereoOdometry``, 640x480) runs as the
frames are rendered; the stereo pairs of its keyframes are kept. The recording is then replayed twice into
the estimator with GPS off: loop closure off (VIO alone) and on (``threaded=False``, so the run is
repeatable; on a vehicle the same work runs on the loop-closure thread).

Figures:

* ATE of the keyframe trajectory: VIO alone (the odometry at the keyframes) against the final loop-closed
  keyframe map (re-anchored poses), SE3-aligned and first-pose aligned, plus the end-point error; and the ATE
  of the online output (every frame, corrected at a bounded rate once loops land).
* False loops: accepted loops whose verified relative pose disagrees with the ground truth by more than
  0.5 m or 3 degrees. The sweep flies ``--worlds`` worlds (seeds 101..., a flight stopped by a collision
  is left out and the next seed flown) over the closed route scaled down (``--sweep-scale``, 0.4: ~70 m);
  the matches the gates refused that ground truth calls wrong are counted too.

    .venv/bin/python bench/loop_closure_sim.py [--seed 7] [--scale 1] [--worlds 20] [--sweep-scale 0.4]
        [--sweep-static-s 10] [--skip-main] [--cache DIR]
"""

from __future__ import annotations

import argparse
import logging
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for bench/ and tests/
from bench.vio_sim import STATIC_S, Recording, fly_survey  # noqa: E402
from mapping.estimator import Estimator, EstimatorConfig  # noqa: E402
from mapping.evaluation import absolute_trajectory_error, path_length_m  # noqa: E402
from mapping.features import to_grey  # noqa: E402
from mapping.frames import invert_transform, rpy_from_rotation, so3_log  # noqa: E402
from mapping.imu_preintegration import EUROC_IMU_NOISE  # noqa: E402
from mapping.loop_closure import LoopClosureConfig  # noqa: E402
from mapping.messages import StereoFrame, merge_by_time  # noqa: E402

logger = logging.getLogger(__name__)

RETURN_HOME_XY = [(0.0, 0.0), (40.0, 0.0), (40.0, 20.0), (-20.0, 20.0), (-20.0, 0.0), (15.0, 0.0)]
FALSE_LOOP_M = 0.5
FALSE_LOOP_DEG = 3.0


class _Replay:
    def __init__(self, results: dict, rig) -> None:
        self.results = results
        self.rig = rig

    def process(self, frame):
        return self.results[frame.t_ns]


@dataclass
class Run:
    states: list = field(default_factory=list)  # the output at every frame
    odometry: dict = field(default_factory=dict)  # t_ns -> odometry state
    estimator: Estimator | None = None
    wall_s: float = 0.0


def replay(rec: Recording, pairs: dict, loop_closure: bool) -> Run:
    first = rec.truth[rec.frame_times_ns[0]]
    yaw0 = rpy_from_rotation(first.T_world_body[:3, :3])[2]
    config = EstimatorConfig(
        use_gps=False,
        initial_yaw_enu_rad=yaw0,
        loop_closure=LoopClosureConfig(enabled=loop_closure, threaded=False),
    )
    estimator = Estimator(rec.rig, EUROC_IMU_NOISE, rec.home, config, front_end=_Replay(rec.vo, rec.rig))
    blank = np.zeros((2, 2), np.uint8)
    frames = [StereoFrame(t, *pairs.get(t, (blank, blank))) for t in rec.frame_times_ns]
    run = Run(estimator=estimator)
    tic = time.perf_counter()
    for message in merge_by_time(frames, rec.imu, []):
        state = estimator.process(message)
        if state is not None:
            run.states.append(state)
            run.odometry[state.t_ns] = estimator.odometry_state
    run.wall_s = time.perf_counter() - tic
    return run


def _pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    E = invert_transform(T_a) @ T_b
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def loop_truth(rec: Recording, run: Run) -> dict:
    """Accepted / refused matches of the run, each judged against the ground-truth relative pose."""
    closer = run.estimator.loop_closer
    counts = dict(accepted=0, false_accepted=0, refused=0, wrong_refused=0, worst_accepted=(0.0, 0.0))
    for event in closer.events:
        if event.relocalisation:
            continue
        t_candidate = closer.map.get(event.candidate_id).t_ns
        t_query = closer.map.get(event.query_id).t_ns
        truth = invert_transform(rec.truth[t_candidate].T_world_body) @ rec.truth[t_query].T_world_body
        error_m, error_deg = _pose_error(truth, event.T_candidate_query)
        wrong = error_m > FALSE_LOOP_M or error_deg > FALSE_LOOP_DEG
        if event.accepted:
            counts["accepted"] += 1
            counts["false_accepted"] += int(wrong)
            if wrong:
                print(
                    f"    FALSE loop {event.query_id} -> {event.candidate_id} (t {t_query * 1e-9:.1f} -> "
                    f"{t_candidate * 1e-9:.1f} s): off the truth by {error_m:.2f} m / {error_deg:.2f} deg; "
                    f"true distance {np.linalg.norm(truth[:3, 3]):.2f} m",
                    flush=True,
                )
            worst = counts["worst_accepted"]
            counts["worst_accepted"] = (max(worst[0], error_m), max(worst[1], error_deg))
        else:
            counts["refused"] += 1
            counts["wrong_refused"] += int(wrong)
    return counts


def keyframe_ate(rec: Recording, vio: Run, closed: Run) -> dict:
    """ATE of the keyframes: VIO alone's odometry against the loop-closed map, after take-off."""
    keyframes = [k for k in closed.estimator.keyframe_map if k.t_ns >= STATIC_S * 1e9]
    truth = np.array([rec.truth[k.t_ns].T_world_body for k in keyframes])
    closed_T = np.array([k.T_map_body for k in keyframes])
    vio_T = np.array([vio.odometry[k.t_ns].T_world_body for k in keyframes])
    out = {"keyframes": len(keyframes)}
    for name, T in (("vio", vio_T), ("closed", closed_T)):
        for alignment in ("se3", "first"):
            ate = absolute_trajectory_error(T, truth, alignment=alignment)
            out[f"{name}_{alignment}"] = float(ate.translation_m.rmse)
        out[f"{name}_end"] = float(np.linalg.norm(T[-1, :3, 3] - truth[-1, :3, 3]))
    return out


def online_ate(rec: Recording, run: Run) -> tuple[float, float]:
    """(SE3-aligned ATE, largest per-frame step beyond the true one) of the output after take-off."""
    states = [s for s in run.states if s.t_ns >= STATIC_S * 1e9]
    truth = [rec.truth[s.t_ns] for s in states]
    ate = absolute_trajectory_error(states, truth, alignment="se3")
    est = np.array([s.position_world_m for s in states])
    ref = np.array([r.position_world_m for r in truth])
    extra = np.linalg.norm(np.diff(est, axis=0) - np.diff(ref, axis=0), axis=1)
    return float(ate.translation_m.rmse), float(extra.max())


def fly(
    seed: int, length_m: float, static_s: float, scale: float = 1.0, cache: Path | None = None
) -> tuple[Recording, dict]:
    """The closed route flown by ``fly_survey``; returns the recording and the grey pairs of its VO keyframes
    by time. ``fly_survey`` builds its front end from ``mapping.odometry.StereoOdometry``: the keeping proxy
    stands in for it during the flight. With ``cache`` the flight is kept there (pickled) and read back
    when asked again with the same arguments (rendering is most of the time)."""
    import pickle

    import mapping.odometry as odometry

    path = (
        None
        if cache is None
        else cache / f"seed{seed}_scale{scale}_len{length_m:.0f}_static{static_s:.0f}.pkl"
    )
    if path is not None and path.exists():
        with path.open("rb") as file:
            return pickle.load(file)

    out: dict = {}
    original = odometry.StereoOdometry
    odometry.StereoOdometry = _KeeperFactory(original, out)
    try:
        corners = [(scale * x, scale * y) for x, y in RETURN_HOME_XY]
        rec = fly_survey(seed=seed, length_m=length_m, static_s=static_s, corners_xy=corners)
    finally:
        odometry.StereoOdometry = original
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as file:
            pickle.dump((rec, out["pairs"]), file)
    return rec, out["pairs"]


class _KeeperFactory:
    """Stands in for ``StereoOdometry`` while ``fly_survey`` builds its front end."""

    def __init__(self, original, out: dict) -> None:
        self.original = original
        self.out = out

    def __call__(self, rig):
        front_end = self.original(rig)
        pairs: dict = {}
        self.out["pairs"] = pairs
        return _KeepingProxy(front_end, pairs)


class _KeepingProxy:
    def __init__(self, inner, pairs: dict) -> None:
        self.inner = inner
        self.rig = inner.rig
        self.pairs = pairs

    def process(self, frame):
        result = self.inner.process(frame)
        if result.is_keyframe:
            self.pairs[frame.t_ns] = (to_grey(frame.image_left), to_grey(frame.image_right))
        return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--length-m", type=float, default=400.0, help="the main route is cut here")
    parser.add_argument("--worlds", type=int, default=20)
    parser.add_argument("--first-world-seed", type=int, default=101)
    parser.add_argument("--scale", type=float, default=1.0, help="the main route's size (1: 175 m)")
    parser.add_argument("--sweep-scale", type=float, default=0.4, help="the sweep's route size (0.4: ~70 m)")
    parser.add_argument("--sweep-length-m", type=float, default=400.0)
    parser.add_argument("--sweep-static-s", type=float, default=STATIC_S)
    parser.add_argument("--skip-main", action="store_true")
    parser.add_argument("--cache", type=Path, default=None, help="keep / reuse the flights (pickles) here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cv2.setNumThreads(1)
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()} "
        f"(shared with other jobs: times are upper bounds)",
        flush=True,
    )
    if not args.skip_main:
        tic = time.perf_counter()
        rec, pairs = fly(args.seed, args.length_m, STATIC_S, args.scale, args.cache)
        length = float(path_length_m([rec.truth[t] for t in rec.frame_times_ns if t >= STATIC_S * 1e9]))
        print(
            f"main survey, seed {args.seed}: {length:.0f} m, {len(rec.frame_times_ns)} frames, "
            f"{len(pairs)} VO keyframes, completed {rec.completed}, collisions {len(rec.collisions)} "
            f"({time.perf_counter() - tic:.0f} s)",
            flush=True,
        )
        vio = replay(rec, pairs, loop_closure=False)
        closed = replay(rec, pairs, loop_closure=True)
        ate = keyframe_ate(rec, vio, closed)
        loops = loop_truth(rec, closed)
        vio_online, vio_step = online_ate(rec, vio)
        closed_online, closed_step = online_ate(rec, closed)
        counts = closed.estimator.counters()
        print(
            f"  keyframes {ate['keyframes']}: ATE SE3-aligned VIO {ate['vio_se3']:.3f} m -> loop-closed "
            f"{ate['closed_se3']:.3f} m (ratio {ate['closed_se3'] / ate['vio_se3']:.2f}); first-pose aligned "
            f"{ate['vio_first']:.3f} -> {ate['closed_first']:.3f} m "
            f"(ratio {ate['closed_first'] / ate['vio_first']:.2f}); end point {ate['vio_end']:.3f} -> "
            f"{ate['closed_end']:.3f} m"
        )
        print(
            f"  online output (every frame): ATE SE3 {vio_online:.3f} -> {closed_online:.3f} m; largest "
            f"per-frame step beyond the true one {vio_step:.3f} -> {closed_step:.3f} m"
        )
        print(
            f"  loops: {loops['accepted']} accepted, {loops['false_accepted']} false (worst accepted "
            f"{loops['worst_accepted'][0]:.2f} m / {loops['worst_accepted'][1]:.2f} deg); verified matches "
            f"refused by the gates {loops['refused']} ({loops['wrong_refused']} wrong by ground truth); "
            f"counters { {k: v for k, v in counts.items() if k.startswith('loop_closure')} }; replay "
            f"{vio.wall_s:.0f} s VIO, {closed.wall_s:.0f} s with loop closure",
            flush=True,
        )
    total = dict(worlds=0, incomplete=0, accepted=0, false_accepted=0, refused=0, wrong_refused=0, ratios=[])
    # Worlds whose flight ends in a collision are left out and the next seed is flown, up to 10 more.
    for seed in range(args.first_world_seed, args.first_world_seed + args.worlds + 10):
        if total["worlds"] >= args.worlds:
            break
        tic = time.perf_counter()
        try:
            rec, pairs = fly(seed, args.sweep_length_m, args.sweep_static_s, args.sweep_scale, args.cache)
        except RuntimeError as error:
            print(f"  world {seed}: not flown ({error})", flush=True)
            continue
        if not rec.completed:
            # A collision ends the flight before the return home: no loop to close, nothing to count.
            print(
                f"  world {seed}: flight not completed (collisions {len(rec.collisions)}); left out",
                flush=True,
            )
            total["incomplete"] += 1
            continue
        vio = replay(rec, pairs, loop_closure=False)
        closed = replay(rec, pairs, loop_closure=True)
        loops = loop_truth(rec, closed)
        ate = keyframe_ate(rec, vio, closed)
        total["worlds"] += 1
        for key in ("accepted", "false_accepted", "refused", "wrong_refused"):
            total[key] += loops[key]
        total["ratios"].append(ate["closed_first"] / ate["vio_first"])
        print(
            f"  world {seed}: {path_length_m([rec.truth[t] for t in rec.frame_times_ns]):.0f} m, completed "
            f"{rec.completed}; loops {loops['accepted']} accepted, {loops['false_accepted']} false; gates "
            f"refused {loops['refused']} ({loops['wrong_refused']} wrong); keyframe ATE (first-pose) "
            f"{ate['vio_first']:.3f} -> {ate['closed_first']:.3f} m, SE3 {ate['vio_se3']:.3f} -> "
            f"{ate['closed_se3']:.3f} m ({time.perf_counter() - tic:.0f} s)",
            flush=True,
        )
    if total["worlds"]:
        print(
            f"sweep: {total['worlds']} worlds flown to the end ({total['incomplete']} stopped by a "
            f"collision), "
            f"{total['accepted']} loops accepted, "
            f"**{total['false_accepted']} false**; gates refused {total['refused']} verified matches "
            f"({total['wrong_refused']} wrong by ground truth); first-pose ATE ratio median "
            f"{np.median(total['ratios']):.2f}"
        )


if __name__ == "__main__":
    main()

"""KITTI seq1 VO drift through the replay path: ``sylvan replay kitti-seq1 --output x.txt`` + evaluation.

Prints end-point drift (% of distance), path length ratio, ATE (SE3-aligned and first-pose-aligned), RPE,
and the front end's median time per frame on one core (OpenCV and OpenBLAS on one thread): wall (through the
replay) and CPU (``time.process_time`` of :meth:`StereoOdometry.process` alone; a shared machine inflates
both). With ``--profile``, a cProfile of one pass (CPU time, so time spent descheduled on a loaded machine is
not charged to whatever ran last), by own time. With ``--local-map``, the local map's effect instead: VO ATE
on KITTI seq1 and the EuRoC MH_01 clip, each from three starting frames (one run's ATE on 51 frames moves by
millimetres with any change of rounding), with the default front end and with every keyframe held (the
current pose refined alone), with the window held, and without the re-found tracks.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: numpy's BLAS too (before numpy loads)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mapping.datasets import open_dataset, read_tum  # noqa: E402
from mapping.evaluation import evaluate, path_length_m  # noqa: E402
from mapping.frames import invert_transform  # noqa: E402
from mapping.odometry import StereoOdometry, VoConfig  # noqa: E402
from mapping.paths import shared_data_dir  # noqa: E402
from mapping.replay import run  # noqa: E402


def end_point_error_parts(estimate: np.ndarray, reference: np.ndarray) -> tuple[float, float, float]:
    """End-point error of first-pose-aligned cam0 poses (N, 4, 4), metres: (along the reference's start-to-end
    direction, then the rest on the first camera's x (right) and y (down) axes)."""
    T = reference[0] @ invert_transform(estimate[0])
    error = T[:3, :3] @ estimate[-1, :3, 3] + T[:3, 3] - reference[-1, :3, 3]
    # In the first reference camera's frame.
    error = reference[0, :3, :3].T @ error
    direction = reference[0, :3, :3].T @ (reference[-1, :3, 3] - reference[0, :3, 3])
    direction /= np.linalg.norm(direction)
    along = float(error @ direction)
    rest = error - along * direction
    return along, float(rest[0]), float(rest[1])


LOCAL_MAP_VARIANTS = {
    "default (joint window of 4 keyframes, re-found tracks)": VoConfig(),
    "each keyframe held, current pose alone (window 2)": VoConfig(
        ba_joint=False, anchor_tracks=False, ba_window_keyframes=2
    ),
    "window of 4 held, current pose alone, re-found tracks": VoConfig(ba_joint=False),
    "joint window of 4, chained tracks (not re-found)": VoConfig(anchor_tracks=False),
}


def local_map_ablation(starts: tuple[int, ...] = (0, 2, 4)) -> None:
    """Prints VO ATE (SE3 alignment of body positions, rmse, as ``sylvan replay`` scores it) per variant."""
    from mapping.evaluation import evaluate
    from mapping.messages import NavState

    data = shared_data_dir()
    clip = data / "euroc-mh01-7s"
    sets = {
        "KITTI seq1": open_dataset(data / "kitti-seq1"),
        "EuRoC MH_01 clip": open_dataset(clip, ground_truth_tum=clip / "groundtruth_tum.txt"),
    }
    for name, dataset in sets.items():
        frames, truth = list(dataset.stereo_frames()), dataset.ground_truth()
        for label, config in LOCAL_MAP_VARIANTS.items():
            ates_mm = []
            for start in starts:
                odometry = StereoOdometry(dataset.rig, config)
                T_body_cam0 = odometry.rig.cam0.T_body_cam
                odometry.set_initial_pose(T_body_cam0)  # world = the first body pose, as the replay
                states = []
                for frame in frames[start:]:
                    odometry.process(frame)
                    T_world_body = odometry.T_world_cam0 @ invert_transform(T_body_cam0)
                    states.append(NavState(t_ns=frame.t_ns, T_world_body=T_world_body,
                                           velocity_world_mps=np.zeros(3)))  # fmt: skip
                ates_mm.append(1000.0 * evaluate(states, truth).ate_se3.translation_m.rmse)
            each = ", ".join(f"{a:.2f}" for a in ates_mm)
            print(f"{name}, {label}: ATE mean {np.mean(ates_mm):.2f} mm (starts {starts}: {each})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=shared_data_dir() / "kitti-seq1")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of one pass (CPU time)")
    parser.add_argument("--local-map", action="store_true", help="only the local map's ATE ablation")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.local_map:
        local_map_ablation()
        return
    timings = []
    with tempfile.TemporaryDirectory() as folder:
        output = Path(folder) / "kitti_vo.txt"
        for _ in range(args.runs):
            summary = run(args.dataset, output, use_imu=False, progress=False)
            timings.append(summary.ms_per_frame_median)
        estimate = read_tum(output).to_nav_states()
    dataset = open_dataset(args.dataset)
    result = evaluate(estimate, dataset.ground_truth())
    # The split and the path ratio of the same replayed trajectory as the drift (its cam0 poses; the
    # replay's world is the first body frame, which the first-pose alignment removes).
    T_body_cam0 = StereoOdometry(dataset.rig).rig.cam0.T_body_cam
    poses = np.array([state.T_world_body @ T_body_cam0 for state in estimate])
    frames = list(dataset.stereo_frames())
    cpu_ms = []
    for _ in range(args.runs):
        odometry = StereoOdometry(dataset.rig)
        for frame in frames:
            start = time.process_time()
            odometry.process(frame)
            cpu_ms.append(1000.0 * (time.process_time() - start))
    reference = np.array(dataset.poses_T_world_cam0())
    length_ratio = path_length_m(poses) / path_length_m(reference)
    along_m, lateral_m, vertical_m = end_point_error_parts(poses, reference)
    print(f"dataset: {args.dataset} ({result.matched} frames, {result.path_length_m:.1f} m)")
    print(f"end-point drift: {result.drift_percent:.3f} % of distance (target <= 0.4 %)")
    print(f"path length: {length_ratio:.4f} x ground truth")
    print(
        f"end-point error: along-track {along_m:+.3f} m, lateral (first camera x) {lateral_m:+.3f} m, "
        f"vertical (first camera y, down) {vertical_m:+.3f} m"
    )
    se3, first = result.ate_se3.translation_m, result.ate_first.translation_m
    rpe = result.rpe
    print(f"ATE SE3-aligned: rmse {se3.rmse:.3f} m, max {se3.max:.3f} m")
    print(f"ATE first-pose:  rmse {first.rmse:.3f} m, max {first.max:.3f} m")
    print(
        f"RPE (1 frame):   rmse {rpe.translation_m.rmse:.4f} m, {np.degrees(rpe.rotation_rad.rmse):.4f} deg"
    )
    print(
        f"front end: {np.median(timings):.1f} ms/frame (median of {args.runs} runs' medians: "
        f"{', '.join(f'{t:.1f}' for t in timings)}), one core; target <= 20 ms"
    )
    print(f"front end CPU: {np.median(cpu_ms):.1f} ms/frame median (p90 {np.percentile(cpu_ms, 90):.1f})")
    if args.profile:
        import cProfile
        import pstats

        odometry = StereoOdometry(dataset.rig)
        profiler = cProfile.Profile(time.process_time)
        profiler.enable()
        for frame in frames:
            odometry.process(frame)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()

"""Sylvan and ORB-SLAM3 side by side on the same real frames, in one run (issue 18's peers).

For each dataset — KITTI seq1 (stereo) and the EuRoC MH_01 clip (stereo, and with its IMU) — runs Sylvan's
``replay`` (VO, and VO + IMU where there is one) and ORB-SLAM3 (PyPI ``orbslam3-python`` 2.0.0, stereo and
stereo-inertial, through ``bench/orbslam3_peer.py`` in the dev-only ``.venv-peers``: GPLv3, never a
dependency), ``--runs`` times each, and prints the ATE of each (SE3 alignment of positions, rmse, body frame)
and the median time per frame; on EuRoC also the ATE with the ground truth's clock shifted to fit best
(:func:`mapping.evaluation.time_offset_ate`, +-20 ms: the clip's ground-truth positions lag its camera and
IMU by a few milliseconds, ``bench/ground_truth_clock.py``). ORB-SLAM3's settings are made from the dataset's
own calibration (as Sylvan reads it); its vocabulary is the one trained here on non-test images
(``../shared/data/orb-vocabulary``), because the official ORBvoc.txt cannot be fetched. With ``--evo``, evo
(dev-only) recomputes every ATE from the same files as a cross-check.

    make bench-slam            # sets up .venv-peers, then runs this
    .venv/bin/python bench/slam_peers.py [--runs 3] [--peer-python .venv-peers/bin/python] [--evo]
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from mapping.datasets import open_dataset, read_tum_states, write_tum
from mapping.evaluation import evaluate, time_offset_ate
from mapping.frames import invert_transform
from mapping.messages import NavState
from mapping.paths import shared_data_dir
from mapping.replay import run as replay

ROOT = Path(__file__).resolve().parents[1]
_VIEWER = {  # ORB-SLAM3 reads these even without its viewer
    "Viewer.KeyFrameSize": 0.05, "Viewer.KeyFrameLineWidth": 1.0, "Viewer.GraphLineWidth": 0.9,
    "Viewer.PointSize": 2.0, "Viewer.CameraSize": 0.08, "Viewer.CameraLineWidth": 3.0,
    "Viewer.ViewpointX": 0.0, "Viewer.ViewpointY": -0.7, "Viewer.ViewpointZ": -1.8,
    "Viewer.ViewpointF": 500.0,
}  # fmt: skip


def _matrix(name: str, T: np.ndarray) -> str:
    data = ", ".join(f"{v:.12g}" for v in np.asarray(T, dtype=float).reshape(-1))
    return f"{name}: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: f\n  data: [{data}]\n"


def orbslam_settings(dataset, rectified: bool) -> str:
    """ORB-SLAM3 (settings file version 1.0) of the dataset's rig, IMU noise and rate."""
    rig = dataset.rig
    cams = [rig.cam0, rig.cam1]
    lines = {"File.version": '"1.0"', "Camera.type": '"Rectified"' if rectified else '"PinHole"'}
    for k, cam in enumerate(cams[:1] if rectified else cams, start=1):
        lines.update({f"Camera{k}.fx": cam.fx_px, f"Camera{k}.fy": cam.fy_px, f"Camera{k}.cx": cam.cx_px,
                      f"Camera{k}.cy": cam.cy_px})  # fmt: skip
        if not rectified:
            k1, k2, p1, p2 = (list(cam.distortion) + [0.0] * 4)[:4]
            lines.update({f"Camera{k}.k1": k1, f"Camera{k}.k2": k2, f"Camera{k}.p1": p1, f"Camera{k}.p2": p2})
    lines.update({"Camera.width": rig.cam0.width_px, "Camera.height": rig.cam0.height_px,
                  "Camera.fps": round(rig.rate_hz), "Camera.RGB": 0})  # fmt: skip
    T_cam0_cam1 = invert_transform(rig.cam0.T_body_cam) @ rig.cam1.T_body_cam
    if rectified:
        lines["Stereo.b"] = float(np.linalg.norm(T_cam0_cam1[:3, 3]))
    # 40 baselines, as ORB-SLAM3's KITTI settings; 60 as its EuRoC ones.
    lines["Stereo.ThDepth"] = 40.0 if rectified else 60.0
    lines.update({
        "ORBextractor.nFeatures": 2000 if rectified else 1200, "ORBextractor.scaleFactor": 1.2,
        "ORBextractor.nLevels": 8, "ORBextractor.iniThFAST": 20, "ORBextractor.minThFAST": 7,
    })  # fmt: skip
    noise = getattr(dataset, "imu_noise", None)
    if noise is not None:
        lines.update({
            "IMU.NoiseGyro": noise.gyroscope_noise_density, "IMU.NoiseAcc": noise.accelerometer_noise_density,
            "IMU.GyroWalk": noise.gyroscope_random_walk, "IMU.AccWalk": noise.accelerometer_random_walk,
            "IMU.Frequency": noise.rate_hz,
        })  # fmt: skip
    lines.update(_VIEWER)
    text = "%YAML:1.0\n" + "".join(f"{k}: {v}\n" for k, v in lines.items())
    if not rectified:
        text += _matrix("Stereo.T_c1_c2", T_cam0_cam1)
    if noise is not None:
        # The body of an EuRoC dataset is its IMU frame (T_BS of imu0 is the identity).
        text += _matrix("IMU.T_b_c1", rig.cam0.T_body_cam)
    return text


def frame_list(path: Path, dataset) -> list[dict]:
    """The stereo frames (times, image paths) and the IMU samples before each, for the peer."""
    mav0 = path / "mav0"
    if mav0.is_dir():  # EuRoC layout

        def rows(name):
            with open(mav0 / name / "data.csv") as f:
                return [r for r in csv.reader(f) if r and not r[0].startswith("#")]

        right = {int(r[0]): r[1] for r in rows("cam1")}
        imu_t_ns, gyro, accel = dataset.imu_arrays()  # the samples after the previous frame up to this one
        rows_imu = np.column_stack([imu_t_ns * 1e-9, gyro, accel]).tolist()
        frames, start = [], 0
        for t_ns, name in ((int(r[0]), r[1]) for r in rows("cam0")):
            if t_ns in right:
                end = int(np.searchsorted(imu_t_ns, t_ns, side="right"))
                frames.append({"t_s": t_ns * 1e-9, "left": str(mav0 / "cam0" / "data" / name),
                               "right": str(mav0 / "cam1" / "data" / right[t_ns]),
                               "imu": rows_imu[start:end]})  # fmt: skip
                start = end
        return frames
    times = dataset.frame_times_ns  # KITTI: the replay's times
    return [
        {"t_s": t * 1e-9, "left": str(path / "image_l" / f"{i:06d}.png"),
         "right": str(path / "image_r" / f"{i:06d}.png"), "imu": []}
        for i, t in enumerate(times)
    ]  # fmt: skip


def peer_trajectory(peer_python: str, frames, settings: str, vocabulary: Path, sensor: str, work: Path,
                    T_body_cam0: np.ndarray) -> tuple[list[NavState], float]:  # fmt: skip
    """ORB-SLAM3's trajectory as body poses (its left-camera poses moved by the rig), and its ms per frame."""
    (work / "frames.json").write_text(json.dumps(frames))
    (work / "settings.yaml").write_text(settings)
    out = work / f"orbslam3-{sensor}.txt"
    subprocess.run(
        [peer_python, str(ROOT / "bench" / "orbslam3_peer.py"), "--frames", str(work / "frames.json"),
         "--settings", str(work / "settings.yaml"), "--vocabulary", str(vocabulary), "--sensor", sensor,
         "--output", str(out)],
        check=True, capture_output=True, timeout=1800,
    )  # fmt: skip
    ms = float(out.read_text().rsplit("# ms_per_frame", 1)[1])
    T_cam0_body = invert_transform(T_body_cam0)
    states = [NavState(s.t_ns, s.T_world_body @ T_cam0_body, np.zeros(3)) for s in read_tum_states(out)]
    return states, ms


def vocabulary_file(work: Path) -> Path:
    target = work / "ORBvoc.txt"
    with (
        gzip.open(shared_data_dir() / "orb-vocabulary" / "ORBvoc_generic.txt.gz") as src,
        open(target, "wb") as dst,
    ):
        shutil.copyfileobj(src, dst)
    return target


def evo_ate(estimate: Path, reference: Path) -> float:
    """evo's ATE rmse (m) of two TUM files, SE3 alignment: the cross-check."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(reference))
    est = file_interface.read_tum_trajectory_file(str(estimate))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref, correct_scale=False)
    metric = metrics.APE(metrics.PoseRelation.translation_part)
    metric.process_data((ref, est))
    return float(metric.get_statistic(metrics.StatisticsType.rmse))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    parser.add_argument("--evo", action="store_true", help="cross-check every ATE with evo")
    args = parser.parse_args()
    data = shared_data_dir()
    # (folder, rectified, IMU modes, real clock: KITTI's frame times are a 10 Hz count, not stamps)
    datasets = [("kitti-seq1", True, [False], False), ("euroc-mh01-7s", False, [False, True], True)]
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        vocabulary = vocabulary_file(work)
        for name, rectified, imu_modes, clock in datasets:
            path = data / name
            tum = path / "groundtruth_tum.txt"  # the EuRoC clip's ground truth is a TUM file beside mav0/
            dataset = open_dataset(path, ground_truth_tum=tum) if tum.exists() else open_dataset(path)
            truth = dataset.ground_truth()
            truth_file = work / f"{name}-truth.txt"
            write_tum(truth_file, truth)
            frames = frame_list(path, dataset)
            settings = orbslam_settings(dataset, rectified)
            for use_imu in imu_modes:
                for run in range(args.runs):
                    out = work / f"{name}-sylvan-{use_imu}-{run}.txt"
                    summary = replay(path, out, use_imu=use_imu, progress=False)
                    states = read_tum_states(out)
                    ate = evaluate(states, truth).ate_se3.translation_m.rmse
                    check = evo_ate(out, truth_file) if args.evo else None
                    system = "Sylvan VO + IMU" if use_imu else "Sylvan VO"
                    fitted = time_offset_ate(states, truth) if clock else None
                    rows.append((name, system, run, ate, fitted, summary.ms_per_frame_median, check))
                    sensor = "stereo-inertial" if use_imu else "stereo"
                    states, ms = peer_trajectory(
                        args.peer_python,
                        frames,
                        settings,
                        vocabulary,
                        sensor,
                        work,
                        dataset.rig.cam0.T_body_cam,
                    )
                    result = evaluate(states, truth)
                    peer_file = work / f"{name}-orb-{sensor}-{run}.txt"
                    write_tum(peer_file, states)
                    check = evo_ate(peer_file, truth_file) if args.evo else None
                    rows.append((name, f"ORB-SLAM3 {sensor}", run, result.ate_se3.translation_m.rmse,
                                 time_offset_ate(states, truth) if clock else None, ms, check))  # fmt: skip
                    print(f"{name} run {run}: done", flush=True)
    evo_column = " evo ATE (m) |" if args.evo else ""
    fitted_column = "ATE, truth's clock fitted (m, at ms)"
    print(f"\n| dataset | system | run | ATE rmse (m) | {fitted_column} | ms / frame |{evo_column}")
    print(f"|---|---|---|---|---|---|{'---|' if args.evo else ''}")
    for name, system, run, ate, fitted, ms, check in rows:
        extra = f" {check:.4f} |" if check is not None else ""
        shifted = f"{fitted.translation_m.rmse:.4f} at {1e3 * fitted.offset_s:+.1f}" if fitted else "–"
        print(f"| {name} | {system} | {run} | {ate:.4f} | {shifted} | {ms:.1f} |{extra}")


if __name__ == "__main__":
    main()

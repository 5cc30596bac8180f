"""ORB-SLAM3 over a list of stereo frames (and IMU samples), its camera trajectory out as TUM rows.

Runs in the dev-only ``.venv-peers`` (``make bench-slam``): ORB-SLAM3 is GPLv3 and its PyPI binding
(``orbslam3-python`` 2.0.0) needs the full ``opencv-python``, which cannot share Sylvan's venv with
``opencv-python-headless``. It imports nothing of Sylvan: :mod:`bench.slam_peers` writes the frame list and
the settings, and reads the trajectory back.

    .venv-peers/bin/python bench/orbslam3_peer.py --frames F.json --settings S.yaml \
        --vocabulary ORBvoc.txt --sensor stereo|stereo-inertial --output T.txt

``F.json``: ``[{"t_s": ..., "left": PATH, "right": PATH, "imu": [[t_s, gx, gy, gz, ax, ay, az], ...]}]``,
the IMU samples after the previous frame up to this one. Output: ``t_s x y z qx qy qz qw`` of the left
camera in ORB-SLAM3's world (its first camera frame, or gravity-aligned with the IMU), one row per frame
ORB-SLAM3 kept, then a line ``# ms_per_frame <median>``.
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
from orbslam3 import orbslam3_enhanced as orbslam3
from scipy.spatial.transform import Rotation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", required=True)
    parser.add_argument("--settings", required=True)
    parser.add_argument("--vocabulary", required=True)
    parser.add_argument("--sensor", choices=("stereo", "stereo-inertial"), default="stereo")
    parser.add_argument("--output", required=True)
    args = parser.parse_args()
    frames = json.loads(open(args.frames).read())
    inertial = args.sensor == "stereo-inertial"
    sensor = orbslam3.Sensor.IMU_STEREO if inertial else orbslam3.Sensor.STEREO
    system = orbslam3.System(args.vocabulary, args.settings, sensor)
    system.set_use_viewer(False)
    if not system.initialize():
        raise SystemExit("ORB-SLAM3 did not initialise")
    times_ms = []
    for frame in frames:
        left = cv2.imread(frame["left"], cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(frame["right"], cv2.IMREAD_GRAYSCALE)
        start = time.perf_counter()
        if inertial:
            # The binding takes (ax, ay, az, gx, gy, gz, t_s) per sample.
            imu = [(ax, ay, az, gx, gy, gz, t) for t, gx, gy, gz, ax, ay, az in frame["imu"]]
            system.process_stereo_inertial_enhanced(left, right, frame["t_s"], imu)
        else:
            system.process_stereo_enhanced(left, right, frame["t_s"])
        times_ms.append(1e3 * (time.perf_counter() - start))
    trajectory = system.get_trajectory_points()
    system.shutdown()
    with open(args.output, "w") as out:
        for t_s, T_cam_world in trajectory:
            # The binding gives each frame's T_cw (world in the camera), as ORB-SLAM3 tracks it.
            pose = np.linalg.inv(np.asarray(T_cam_world, dtype=float))
            qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
            x, y, z = pose[:3, 3]
            out.write(f"{t_s:.9f} {x:.9f} {y:.9f} {z:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}\n")
        out.write(f"# ms_per_frame {np.median(times_ms):.2f}\n")


if __name__ == "__main__":
    main()

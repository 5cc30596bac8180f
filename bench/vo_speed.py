"""Front-end time per 640x480 stereo frame (median), with a pyinstrument profile of what dominates.

Frames: the EuRoC V1_01 micro pairs (752x480 raw, rectified inside) resized to 640x480, cycled to make a
sequence; and a simulated 640x480 flight when ``--sim`` is given. OpenCV runs on one thread.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from mapping.calibration import StereoRig
from mapping.datasets import open_dataset
from mapping.messages import StereoFrame
from mapping.odometry import StereoOdometry
from mapping.paths import shared_data_dir


def simulated_frames(seconds: float = 4.0) -> tuple[StereoRig, list[StereoFrame], np.ndarray]:
    from sim.controller import PositionSetpoint, VelocitySetpoint
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario(seed=3)
    frames, truth = [], []
    with Simulator(scenario) as simulator:
        start = simulator.state.position_world_m.copy()
        simulator.set_setpoint(PositionSetpoint(start + [0.0, 0.0, 6.0], 0.0))
        simulator.run(4.0)
        simulator.set_setpoint(VelocitySetpoint(np.array([3.0, 0.5, 0.0])))
        for _ in range(round(seconds / simulator.dt_s)):
            T_world_body = simulator.ground_truth().T_world_body  # the frame is rendered at this pose
            for message in simulator.step():
                if isinstance(message, StereoFrame):
                    frames.append(message)
                    truth.append(T_world_body)
        return simulator.camera.rig, frames, np.array(truth)


def simulated_ate(rig: StereoRig, frames: list[StereoFrame], truth: np.ndarray) -> tuple[float, float]:
    """(ATE first-pose-aligned rmse m, path length m) of the body trajectory of VO on the flight."""
    from mapping.evaluation import absolute_trajectory_error, path_length_m
    from mapping.frames import invert_transform

    odometry = StereoOdometry(rig)
    T_body_cam0 = rig.cam0.T_body_cam
    odometry.set_initial_pose(truth[0] @ T_body_cam0)
    estimate = []
    for frame in frames:
        odometry.process(frame)
        estimate.append(odometry.T_world_cam0 @ invert_transform(T_body_cam0))
    ate = absolute_trajectory_error(np.array(estimate), truth, "first").translation_m.rmse
    return float(ate), float(path_length_m(truth))


def time_frames(rig: StereoRig, frames: list[StereoFrame], repeats: int) -> list[float]:
    timings = []
    for _ in range(repeats):
        odometry = StereoOdometry(rig)
        for frame in frames:
            start = time.perf_counter()
            odometry.process(frame)
            timings.append(time.perf_counter() - start)
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sim", action="store_true", help="also time a simulated 640x480 flight")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    sets = {}
    kitti = open_dataset(shared_data_dir() / "kitti-seq1")
    # KITTI at 640x480: the central 640x370 crop padded to 480 rows keeps real texture and real motion.
    frames = []
    for frame in kitti.stereo_frames():
        pad = lambda image: cv2.copyMakeBorder(image[:, 293:933], 55, 55, 0, 0, cv2.BORDER_REFLECT)  # noqa: E731
        frames.append(StereoFrame(frame.t_ns, pad(frame.image_left), pad(frame.image_right)))
    rig = kitti.rig
    cam0, cam1 = rig.cam0, rig.cam1
    from mapping.calibration import PinholeCamera

    cams = [PinholeCamera(640, 480, c.fx_px, c.fy_px, c.cx_px - 293, c.cy_px + 55, c.distortion, c.T_body_cam)
            for c in (cam0, cam1)]  # fmt: skip
    sets["kitti crop 640x480"] = (StereoRig(cams[0], cams[1], rig.rate_hz), frames)
    if args.sim:
        rig_sim, frames_sim, truth = simulated_frames()
        sets["sim 640x480"] = (rig_sim, frames_sim)
        ate_m, length_m = simulated_ate(rig_sim, frames_sim, truth)
        print(f"sim 640x480 flight: ATE (first-pose aligned) {ate_m:.3f} m over {length_m:.1f} m "
              f"({100 * ate_m / length_m:.2f} %)")  # fmt: skip
    for name, (rig, frames) in sets.items():
        timings = np.array(time_frames(rig, frames, args.repeats)) * 1000.0
        print(f"{name}: {np.median(timings):.1f} ms/frame median, p90 {np.percentile(timings, 90):.1f} ms "
              f"({len(timings)} frames), target <= 15 ms")  # fmt: skip
    try:
        from pyinstrument import Profiler
    except ImportError:
        return
    rig, frames = next(iter(sets.values()))
    profiler = Profiler(interval=0.0005)
    profiler.start()
    time_frames(rig, frames, 1)
    profiler.stop()
    print(profiler.output_text(unicode=False, color=False, show_all=False))


if __name__ == "__main__":
    main()

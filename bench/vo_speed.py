"""Front-end time per 640x480 stereo frame (wall and CPU medians), with a pyinstrument profile.

Frames: the central 640x370 crop of KITTI seq1 padded to 480 rows (real texture, real driving motion: every
frame is a keyframe); with ``--sim``, simulated flights (hover, then a velocity command: the take-off pitch)
at 6 m and, low among the trees, at 3 m above the take-off point, at 640x480 and 320x240, each with its VO
status counts and ATE (first-pose aligned) against ground truth. OpenCV and OpenBLAS run on one thread; CPU
time is ``time.process_time`` (the machine may be shared: wall medians are then inflated).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: numpy's BLAS too (before numpy loads)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mapping.calibration import PinholeCamera, StereoRig  # noqa: E402
from mapping.datasets import open_dataset  # noqa: E402
from mapping.messages import StereoFrame  # noqa: E402
from mapping.odometry import StereoOdometry, VoConfig  # noqa: E402
from mapping.paths import shared_data_dir  # noqa: E402


def simulated_frames(
    seconds: float = 4.0,
    climb_m: float = 6.0,
    width_px: int = 640,
    height_px: int = 480,
    hold_agl_m: float | None = None,
) -> tuple[StereoRig, list[StereoFrame], np.ndarray, tuple[float, float]]:
    """(rig, frames, T_world_body per frame, (lowest, highest) height above ground m) of a hover-then-forward
    flight; with ``hold_agl_m`` the forward leg follows the terrain at that height (the low survey)."""
    from mapping.messages import VelocitySetpoint
    from sim.controller import PositionSetpoint
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario(seed=3)
    camera = scenario.camera.model_copy(update={"width_px": width_px, "height_px": height_px})
    scenario = scenario.model_copy(update={"camera": camera})
    frames, truth, heights = [], [], []
    with Simulator(scenario) as simulator:
        start = simulator.state.position_world_m.copy()
        simulator.set_setpoint(PositionSetpoint(start + [0.0, 0.0, climb_m], 0.0))
        simulator.run(4.0)
        simulator.set_setpoint(VelocitySetpoint(np.array([3.0, 0.5, 0.0])))
        for _ in range(round(seconds / simulator.dt_s)):
            if hold_agl_m is not None:
                climb_mps = np.clip(1.5 * (hold_agl_m - simulator.height_above_ground_m()), -1.5, 1.5)
                simulator.set_setpoint(VelocitySetpoint(np.array([3.0, 0.5, climb_mps])))
            T_world_body = simulator.ground_truth().T_world_body  # the frame is rendered at this pose
            for message in simulator.step():
                if isinstance(message, StereoFrame):
                    frames.append(message)
                    truth.append(T_world_body)
                    heights.append(simulator.height_above_ground_m())
        return simulator.camera.rig, frames, np.array(truth), (float(min(heights)), float(max(heights)))


def simulated_ate(
    rig: StereoRig, frames: list[StereoFrame], truth: np.ndarray, config: VoConfig | None = None
) -> tuple[float, float, dict]:
    """(ATE first-pose-aligned rmse m, path length m, status counts) of VO's body trajectory."""
    from mapping.evaluation import absolute_trajectory_error, path_length_m
    from mapping.frames import invert_transform

    odometry = StereoOdometry(rig, config)
    T_body_cam0 = rig.cam0.T_body_cam
    odometry.set_initial_pose(truth[0] @ T_body_cam0)
    estimate = []
    for frame in frames:
        odometry.process(frame)
        estimate.append(odometry.T_world_cam0 @ invert_transform(T_body_cam0))
    ate = absolute_trajectory_error(np.array(estimate), truth, "first").translation_m.rmse
    counts = {status.value: n for status, n in odometry.counts.items()}
    counts["recoveries"] = odometry.recoveries
    return float(ate), float(path_length_m(truth)), counts


def time_frames(rig, frames, repeats: int, config: VoConfig | None = None) -> tuple[list[float], list[float]]:
    """Per-frame (wall s, CPU s) over ``repeats`` passes."""
    wall, cpu = [], []
    for _ in range(repeats):
        odometry = StereoOdometry(rig, config)
        for frame in frames:
            start, start_cpu = time.perf_counter(), time.process_time()
            odometry.process(frame)
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    return wall, cpu


def kitti_crop() -> tuple[StereoRig, list[StereoFrame]]:
    kitti = open_dataset(shared_data_dir() / "kitti-seq1")

    def pad(image):
        return cv2.copyMakeBorder(image[:, 293:933], 55, 55, 0, 0, cv2.BORDER_REFLECT)

    frames = [StereoFrame(f.t_ns, pad(f.image_left), pad(f.image_right)) for f in kitti.stereo_frames()]
    cams = [
        PinholeCamera(640, 480, c.fx_px, c.fy_px, c.cx_px - 293, c.cy_px + 55, c.distortion, c.T_body_cam)
        for c in (kitti.rig.cam0, kitti.rig.cam1)
    ]
    return StereoRig(cams[0], cams[1], kitti.rig.rate_hz), frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sim", action="store_true", help="also fly and time the simulated flights")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--config", default="{}", help="VoConfig fields as JSON")
    parser.add_argument("--profile", action="store_true", help="pyinstrument profile of the first set")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    config = VoConfig(**json.loads(args.config))
    sets = {"kitti crop 640x480": kitti_crop()}
    if args.sim:
        flights = {
            "take-off to 6 m": dict(climb_m=6.0),
            "low, 3 m AGL": dict(climb_m=3.0, hold_agl_m=3.0, seconds=8.0),
        }
        for label, flight_args in flights.items():
            for width, height in ((640, 480), (320, 240)):
                flight = simulated_frames(width_px=width, height_px=height, **flight_args)
                rig, frames, truth, (lowest_m, highest_m) = flight
                name = f"sim {width}x{height} {label}"
                ate_m, length_m, counts = simulated_ate(rig, frames, truth, config)
                print(
                    f"{name}: {lowest_m:.1f}-{highest_m:.1f} m above ground; status {counts}; ATE "
                    f"(first-pose aligned) {ate_m:.3f} m over {length_m:.1f} m "
                    f"({100 * ate_m / length_m:.2f} %)"
                )
                if width == 640:
                    sets[name] = (rig, frames)
    for name, (rig, frames) in sets.items():
        wall, cpu = (np.array(t) * 1000.0 for t in time_frames(rig, frames, args.repeats, config))
        print(
            f"{name}: CPU {np.median(cpu):.1f} ms/frame median (p90 {np.percentile(cpu, 90):.1f}), wall "
            f"{np.median(wall):.1f} ms ({len(wall)} frames), target <= 15 ms"
        )
    if not args.profile:
        return
    from pyinstrument import Profiler

    rig, frames = next(iter(sets.values()))
    profiler = Profiler(interval=0.0005)
    profiler.start()
    time_frames(rig, frames, 1, config)
    profiler.stop()
    print(profiler.output_text(unicode=False, color=False, show_all=False))


if __name__ == "__main__":
    main()

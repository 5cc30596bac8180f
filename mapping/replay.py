"""``sylvan replay DATASET --output FILE``: run the estimator over a recorded dataset, write a TUM trajectory.

The dataset is a EuRoC-layout folder (real EuRoC or a Sylvan recording) or a KITTI odometry sequence,
detected from its contents. The output has one row per stereo frame: the body pose in the world
(``t x y z qx qy qz qw``, seconds). Without the fused estimator (``use_imu=False``) the trajectory is stereo
VO alone, with the world at the first frame's body pose.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.datasets import Dataset, open_dataset, write_tum
from mapping.frames import invert_transform
from mapping.messages import NavState, NavStatus
from mapping.odometry import StereoOdometry, VoConfig, VoStatus

logger = logging.getLogger(__name__)

NAV_STATUS = {
    VoStatus.OK: NavStatus.OK,
    VoStatus.FEW_FEATURES: NavStatus.DEGRADED,
    VoStatus.LOST: NavStatus.LOST,
}


@dataclass
class ReplaySummary:
    """What a replay did.

    Attributes:
        dataset: the folder replayed.
        output: the TUM file written.
        frames: stereo frames processed (= rows written).
        status_counts: frames per status value (``ok`` / ``degraded`` / ``lost``).
        ms_per_frame_median: median front-end time per frame, milliseconds.
        estimator: ``"vo"`` or ``"vio"``.
    """

    dataset: str
    output: str
    frames: int
    status_counts: dict[str, int] = field(default_factory=dict)
    ms_per_frame_median: float = float("nan")
    estimator: str = "vo"
    states: list[NavState] = field(default_factory=list, repr=False)


def vo_trajectory(
    dataset: Dataset,
    config: VoConfig | None = None,
    progress: bool = False,
    timings_s: list[float] | None = None,
) -> list[NavState]:
    """Stereo VO over every frame of ``dataset``: one body-pose NavState per frame.

    The world is the first frame's body pose (``T_world_body(0) = I``), as in KITTI's ground truth.
    Velocity is the finite difference of positions (NaN for the first frame); covariance is None.

    Args:
        dataset: an opened dataset with a stereo rig.
        config: front-end settings.
        progress: show a progress bar.
        timings_s: when given, the front end's time per frame (seconds) is appended to it.
    """
    if dataset.rig is None:
        raise ValueError(f"{dataset.path}: the dataset has no stereo cameras")
    odometry = StereoOdometry(dataset.rig, config)
    T_body_cam0 = odometry.rig.cam0.T_body_cam
    T_cam0_body = invert_transform(T_body_cam0)
    odometry.set_initial_pose(T_body_cam0)  # world = body at the first frame
    states: list[NavState] = []
    frames = tqdm(dataset.stereo_frames(), total=dataset.num_frames, desc="replay", disable=not progress)
    for frame in frames:
        start = time.perf_counter()
        result = odometry.process(frame)
        if timings_s is not None:
            timings_s.append(time.perf_counter() - start)
        T_world_body = odometry.T_world_cam0 @ T_cam0_body
        velocity = np.full(3, np.nan)
        if states and frame.t_ns > states[-1].t_ns:
            velocity = (T_world_body[:3, 3] - states[-1].position_world_m) / (
                (frame.t_ns - states[-1].t_ns) * 1e-9
            )
        states.append(
            NavState(t_ns=frame.t_ns, T_world_body=T_world_body, velocity_world_mps=velocity,
                     status=NAV_STATUS[result.status])
        )  # fmt: skip
    return states


def fused_trajectory(
    dataset: Dataset,
    config: VoConfig | None = None,
    progress: bool = False,
    timings_s: list[float] | None = None,
) -> list[NavState]:
    """The visual-inertial (+ GPS when the dataset has it) estimate, one state per stereo frame.

    The world is local ENU at the first GPS fix when there is GPS, else the start pose levelled by gravity.
    """
    from mapping.estimator import Estimator  # gtsam is imported only when fusing

    imu_noise = getattr(dataset, "imu_noise", None)
    if dataset.rig is None or imu_noise is None:
        raise ValueError(f"{dataset.path}: --imu needs stereo calibration, IMU data and IMU noise figures")
    estimator = Estimator(dataset.rig, imu_noise, None, front_end=StereoOdometry(dataset.rig, config))
    states: list[NavState] = []
    bar = tqdm(total=dataset.num_frames, desc="replay (vio)", unit="frame", disable=not progress)
    for message in dataset.messages():
        start = time.perf_counter()
        state = estimator.process(message)
        if state is not None:
            if timings_s is not None:
                timings_s.append(time.perf_counter() - start)
            states.append(state)
            bar.update(1)
    bar.close()
    return states


def run(
    dataset_path: Path | str,
    output_path: Path | str,
    use_imu: bool = False,
    config: VoConfig | None = None,
    progress: bool = True,
) -> ReplaySummary:
    """Replays a dataset through the estimator and writes the body trajectory as TUM.

    Args:
        dataset_path: EuRoC-layout or KITTI odometry folder.
        output_path: the TUM file to write.
        use_imu: fuse the IMU (and GPS) with the fused estimator; False runs stereo VO only.
        config: front-end settings.
        progress: show a progress bar.

    Raises:
        DatasetFormatError: when the folder is not a readable dataset.
        ValueError: ``use_imu=True`` on a dataset without IMU data or IMU noise figures (KITTI odometry).
    """
    dataset = open_dataset(dataset_path)
    timings: list[float] = []
    if use_imu:
        states = fused_trajectory(dataset, config, progress=progress, timings_s=timings)
    else:
        states = vo_trajectory(dataset, config, progress=progress, timings_s=timings)
    write_tum(output_path, states)
    counts = {status.value: 0 for status in NavStatus}
    for state in states:
        counts[state.status.value] += 1
    summary = ReplaySummary(
        dataset=str(dataset_path), output=str(output_path), frames=len(states), status_counts=counts,
        ms_per_frame_median=1000.0 * float(np.median(timings)) if timings else float("nan"),
        estimator="vio+gps" if use_imu else "vo",
        states=states,
    )  # fmt: skip
    logger.info(
        "replayed %d frames of %s (%s) -> %s, %.1f ms/frame median, status %s", summary.frames, dataset_path,
        summary.estimator, output_path, summary.ms_per_frame_median, counts,
    )  # fmt: skip
    return summary


def _command(args: argparse.Namespace) -> int:
    summary = run(args.dataset, args.output, use_imu=args.imu, progress=not args.no_progress)
    return 0 if summary.frames else 1


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``replay DATASET --output FILE [--imu] [--no-progress]``."""
    parser = subparsers.add_parser("replay", help="run the estimator over a EuRoC/KITTI folder, write TUM")
    parser.add_argument("dataset", type=Path, help="EuRoC-layout (mav0/) or KITTI odometry folder")
    parser.add_argument("--output", type=Path, required=True, help="TUM trajectory file to write")
    parser.add_argument("--imu", action="store_true", help="fuse IMU/GPS (visual-inertial estimator)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_command)
    return parser

"""``sylvan replay DATASET --output FILE``: run the estimator over a recorded dataset, write a TUM trajectory.

The dataset is a EuRoC-layout folder (real EuRoC or a Sylvan recording) or a KITTI odometry sequence,
detected from its contents. The output has one row per stereo frame: the body pose in the world
(``t x y z qx qy qz qw``, seconds). Without the fused estimator (``use_imu=False``) the trajectory is stereo
VO alone, with the world at the first frame's body pose.

Survey maps (:mod:`mapping.map_session`, :mod:`mapping.map_file`): ``--save-map PATH`` writes the replay's map
keyframes after it, in the replay's world frame (the map frame of a later ``--load-map``). ``--load-map PATH``
loads a map of the same rig and area and relocalises against it: the rows are in this replay's own world frame
until the first relocalisation, and in the map's frame from that row on (the row of the relocalisation
included); :attr:`ReplaySummary.relocalised_t_ns` says where. A map that is refused (corrupt, another version,
rig, area or vocabulary) is logged, named in :attr:`ReplaySummary.map_refused`, and the replay goes on
without it. Home (the map's area) is the first GPS fix with ``--imu`` on a recording with GPS, else none.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.calibration_io import rectify_rig
from mapping.datasets import Dataset, open_dataset, write_tum
from mapping.features import to_grey
from mapping.frames import LocalTangentPlane, invert_transform
from mapping.map_file import RigFingerprint, load_map_or_none
from mapping.map_session import MapSession, MapSessionConfig
from mapping.messages import GpsFix, NavState, NavStatus, StereoFrame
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
        map_saved: the map file written (``save_map``), or None.
        map_refused: why the ``load_map`` file was refused (the replay went on without it), or None.
        relocalised_t_ns: time of the first row in the loaded map's frame, None when never relocalised.
        map: the map session's figures (keyframes, relocalisation counts), empty without a map flag.
    """

    dataset: str
    output: str
    frames: int
    status_counts: dict[str, int] = field(default_factory=dict)
    ms_per_frame_median: float = float("nan")
    estimator: str = "vo"
    map_saved: str | None = None
    map_refused: str | None = None
    relocalised_t_ns: int | None = None
    map: dict = field(default_factory=dict)
    states: list[NavState] = field(default_factory=list, repr=False)


def _in_map(state: NavState, session: MapSession | None) -> NavState:
    """The state with its pose (and velocity) moved into the map frame; unchanged before relocalisation."""
    if session is None or not session.relocalised:
        return state
    T_map_odom = session.T_map_odom
    velocity = state.velocity_world_mps
    if velocity is not None:
        velocity = T_map_odom[:3, :3] @ velocity
    return replace(state, T_world_body=T_map_odom @ state.T_world_body, velocity_world_mps=velocity)


def _observe(session: MapSession | None, rectification, frame: StereoFrame, T_odom_body: np.ndarray) -> None:
    """Gives a frame to the map session, rectified only when it will be a keyframe."""
    if session is not None and session.wants_keyframe(T_odom_body):
        left, right = rectification.rectify(to_grey(frame.image_left), to_grey(frame.image_right))
        session.observe(frame.t_ns, left, right, T_odom_body)


def vo_trajectory(
    dataset: Dataset,
    config: VoConfig | None = None,
    progress: bool = False,
    timings_s: list[float] | None = None,
    session: MapSession | None = None,
) -> list[NavState]:
    """Stereo VO over every frame of ``dataset``: one body-pose NavState per frame.

    The world is the first frame's body pose (``T_world_body(0) = I``), as in KITTI's ground truth.
    Velocity is the finite difference of positions (NaN for the first frame); covariance is None.

    Args:
        dataset: an opened dataset with a stereo rig.
        config: front-end settings.
        progress: show a progress bar.
        timings_s: when given, the front end's time per frame (seconds) is appended to it.
        session: the survey map session, given every frame (the rows are moved into its map frame once it
            has relocalised).
    """
    if dataset.rig is None:
        raise ValueError(f"{dataset.path}: the dataset has no stereo cameras")
    odometry = StereoOdometry(dataset.rig, config)
    T_body_cam0 = odometry.rig.cam0.T_body_cam
    T_cam0_body = invert_transform(T_body_cam0)
    odometry.set_initial_pose(T_body_cam0)  # world = body at the first frame
    states: list[NavState] = []
    previous: NavState | None = None  # in the odometry world
    frames = tqdm(dataset.stereo_frames(), total=dataset.num_frames, desc="replay", disable=not progress)
    for frame in frames:
        start = time.perf_counter()
        result = odometry.process(frame)
        if timings_s is not None:
            timings_s.append(time.perf_counter() - start)
        T_world_body = odometry.T_world_cam0 @ T_cam0_body
        velocity = np.full(3, np.nan)
        if previous is not None and frame.t_ns > previous.t_ns:
            velocity = (T_world_body[:3, 3] - previous.position_world_m) / (
                (frame.t_ns - previous.t_ns) * 1e-9
            )
        previous = NavState(t_ns=frame.t_ns, T_world_body=T_world_body, velocity_world_mps=velocity,
                            status=NAV_STATUS[result.status])  # fmt: skip
        _observe(session, odometry.rectification, frame, T_world_body)
        states.append(_in_map(previous, session))
    return states


def fused_trajectory(
    dataset: Dataset,
    config: VoConfig | None = None,
    progress: bool = False,
    timings_s: list[float] | None = None,
    session: MapSession | None = None,
) -> list[NavState]:
    """The visual-inertial (+ GPS when the dataset has it) estimate, one state per stereo frame.

    The world is local ENU at the first GPS fix when there is GPS, else the start pose levelled by gravity.
    ``session`` as in :func:`vo_trajectory` (its odometry frame is that world).
    """
    from mapping.estimator import Estimator  # gtsam is imported only when fusing

    imu_noise = getattr(dataset, "imu_noise", None)
    if dataset.rig is None or imu_noise is None:
        raise ValueError(f"{dataset.path}: --imu needs stereo calibration, IMU data and IMU noise figures")
    front_end = StereoOdometry(dataset.rig, config)
    estimator = Estimator(dataset.rig, imu_noise, None, front_end=front_end)
    states: list[NavState] = []
    bar = tqdm(total=dataset.num_frames, desc="replay (vio)", unit="frame", disable=not progress)
    for message in dataset.messages():
        start = time.perf_counter()
        state = estimator.process(message)
        if state is not None:
            if timings_s is not None:
                timings_s.append(time.perf_counter() - start)
            _observe(session, front_end.rectification, message, state.T_world_body)
            states.append(_in_map(state, session))
            bar.update(1)
    bar.close()
    return states


def run(
    dataset_path: Path | str,
    output_path: Path | str,
    use_imu: bool = False,
    config: VoConfig | None = None,
    progress: bool = True,
    save_map: Path | str | None = None,
    load_map: Path | str | None = None,
    map_config: MapSessionConfig | None = None,
) -> ReplaySummary:
    """Replays a dataset through the estimator and writes the body trajectory as TUM.

    Args:
        dataset_path: EuRoC-layout or KITTI odometry folder.
        output_path: the TUM file to write.
        use_imu: fuse the IMU (and GPS) with the fused estimator; False runs stereo VO only.
        config: front-end settings.
        progress: show a progress bar.
        save_map: write the replay's survey map there afterwards (see the module's docstring).
        load_map: relocalise against this survey map (refused maps are logged and left out).
        map_config: map keyframe and relocalisation settings (with either map flag); defaults when None.

    Raises:
        DatasetFormatError: when the folder is not a readable dataset.
        ValueError: ``use_imu=True`` on a dataset without IMU data or IMU noise figures (KITTI odometry).
    """
    dataset = open_dataset(dataset_path)
    timings: list[float] = []
    home = _first_gps_home(dataset) if use_imu else None
    session, refused = _map_session(dataset, use_imu, home, save_map, load_map, map_config)
    if use_imu:
        states = fused_trajectory(dataset, config, progress=progress, timings_s=timings, session=session)
    else:
        states = vo_trajectory(dataset, config, progress=progress, timings_s=timings, session=session)
    write_tum(output_path, states)
    saved = None
    if save_map is not None and session is not None:
        # The VIO world's x axis is the start heading (the estimator is given none) unless GPS set ENU.
        saved = str(session.save(save_map, home, heading="enu" if home is not None else "start"))
    counts = {status.value: 0 for status in NavStatus}
    for state in states:
        counts[state.status.value] += 1
    summary = ReplaySummary(
        dataset=str(dataset_path), output=str(output_path), frames=len(states), status_counts=counts,
        ms_per_frame_median=1000.0 * float(np.median(timings)) if timings else float("nan"),
        estimator="vio+gps" if use_imu else "vo",
        map_saved=saved, map_refused=refused,
        relocalised_t_ns=session.relocalised_t_ns if session is not None else None,
        map=session.summary() if session is not None else {},
        states=states,
    )  # fmt: skip
    logger.info(
        "replayed %d frames of %s (%s) -> %s, %.1f ms/frame median, status %s", summary.frames, dataset_path,
        summary.estimator, output_path, summary.ms_per_frame_median, counts,
    )  # fmt: skip
    return summary


def _first_gps_home(dataset: Dataset) -> LocalTangentPlane | None:
    """The first GPS fix of a recording as its home (None without GPS): the area a map is checked by."""
    for fix in getattr(dataset, "gps_fixes", lambda: iter(()))():
        if (
            isinstance(fix, GpsFix)
            and np.isfinite([fix.latitude_deg, fix.longitude_deg, fix.altitude_m]).all()
        ):
            try:
                return LocalTangentPlane(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)
            except ValueError:
                continue
    return None


def _map_session(
    dataset: Dataset,
    use_imu: bool,
    home: LocalTangentPlane | None,
    save_map: Path | str | None,
    load_map: Path | str | None,
    config: MapSessionConfig | None,
) -> tuple[MapSession | None, str | None]:
    """(the map session, why the loaded map was refused) for the map flags given; (None, None) without."""
    if save_map is None and load_map is None:
        return None, None
    if dataset.rig is None:
        raise ValueError(f"{dataset.path}: survey maps need stereo cameras")
    rectified = rectify_rig(dataset.rig).rig
    prior, refused = None, None
    if load_map is not None:
        prior, refused = load_map_or_none(load_map, rig=RigFingerprint.of_rig(rectified), home=home)
    config = config or MapSessionConfig()
    # VO's world is the first body pose, not levelled: relocalise in all six degrees of freedom then.
    relocalisation = replace(config.relocalisation, gravity_aligned=use_imu)
    return MapSession(rectified, prior, replace(config, relocalisation=relocalisation)), refused


def _command(args: argparse.Namespace) -> int:
    summary = run(
        args.dataset, args.output, use_imu=args.imu, progress=not args.no_progress,
        save_map=args.save_map, load_map=args.load_map,
    )  # fmt: skip
    return 0 if summary.frames else 1


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``replay DATASET --output FILE [--imu] [--save-map PATH] [--load-map PATH]
    [--no-progress]``."""
    parser = subparsers.add_parser("replay", help="run the estimator over a EuRoC/KITTI folder, write TUM")
    parser.add_argument("dataset", type=Path, help="EuRoC-layout (mav0/) or KITTI odometry folder")
    parser.add_argument("--output", type=Path, required=True, help="TUM trajectory file to write")
    parser.add_argument("--imu", action="store_true", help="fuse IMU/GPS (visual-inertial estimator)")
    parser.add_argument("--save-map", type=Path, default=None, help="write the survey map there afterwards")
    parser.add_argument(
        "--load-map",
        type=Path,
        default=None,
        help="relocalise against this survey map (refused ones are skipped)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_command)
    return parser

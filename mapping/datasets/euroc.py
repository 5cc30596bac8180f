"""EuRoC MAV layout: the reader, with Sylvan's extensions for simulator recordings.

The writer is :class:`mapping.datasets.euroc_writer.EurocWriter`.

Layout (``<root>/mav0/...``)::

    cam0/, cam1/      data.csv ("#timestamp [ns],filename"), data/<t>.png, sensor.yaml (T_BS, intrinsics, ...)
    cam0/depth/       Sylvan: <t>.npy float32 metres along the optical axis (or 16-bit mm .png, 0 = NaN)
    cam0/segmentation Sylvan: <t>.npy int32 object ids (also read: 16-bit .png)
    imu0/             data.csv (t, w_RS_S xyz rad/s, a_RS_S xyz m/s^2), sensor.yaml (noise figures, T_BS)
    gps0/             Sylvan: data.csv (t, lat, lon, alt, h_acc, v_acc, num_sats[, v_e, v_n, v_u]), yaml
    state_groundtruth_estimate0/ (or gt0/)  data.csv (t, p_RS_R xyz, q_RS wxyz, v_RS_R xyz, b_w xyz, b_a xyz)

Frames: the readers keep the dataset's body frame ``B`` as Sylvan's body. In real EuRoC data ``B`` is the IMU
frame (x up, y right, z forward on the VI-sensor: not FLU); in Sylvan recordings it is FLU. ``T_BS`` of a
camera maps camera-optical coordinates to ``B``, so it is the rig's ``T_body_cam``. The world is the ground
truth frame ``R`` (EuRoC: the Vicon frame, z up; Sylvan: local ENU).

Colour images are PNG (RGB on the Sylvan side, BGR in the file as OpenCV writes it). Every float is written
as its shortest round-trip text, so write -> read reproduces arrays, images, timestamps and calibration
exactly (ground-truth rotations go through a quaternion and keep ~1e-16).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mapping.calibration import PinholeCamera, StereoRig
from mapping.datasets.base import (
    Dataset,
    DatasetFormatError,
    load_yaml,
    parse_float,
    parse_int,
    read_csv_rows,
    read_image,
    read_T_BS,
    yaml_float,
    yaml_floats,
)
from mapping.datasets.tum import read_tum_states
from mapping.frames import invert_transform, transform_from_pose
from mapping.imu_preintegration import ImuNoise
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame

logger = logging.getLogger(__name__)

CAM_HEADER = "#timestamp [ns],filename"
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GPS_HEADER = (
    "#timestamp [ns],latitude [deg],longitude [deg],altitude [m],horizontal_accuracy [m],"
    "vertical_accuracy [m],num_satellites,velocity_east [m s^-1],velocity_north [m s^-1],velocity_up [m s^-1]"
)
GT_HEADER = (
    "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],"
    "v_RS_R_x [m s^-1],v_RS_R_y [m s^-1],v_RS_R_z [m s^-1],b_w_RS_S_x [rad s^-1],b_w_RS_S_y [rad s^-1],"
    "b_w_RS_S_z [rad s^-1],b_a_RS_S_x [m s^-2],b_a_RS_S_y [m s^-2],b_a_RS_S_z [m s^-2]"
)
GT_FOLDERS = ("state_groundtruth_estimate0", "gt0")
NOISE_KEYS = (
    "gyroscope_noise_density",
    "gyroscope_random_walk",
    "accelerometer_noise_density",
    "accelerometer_random_walk",
)


def read_imu_noise(values: dict, path: Path | str = "<dict>") -> ImuNoise:
    """The IMU noise figures of a mapping with the EuRoC ``imu0/sensor.yaml`` keys (and ``rate_hz``).

    Raises:
        DatasetFormatError: naming ``path`` and the missing or bad key.
    """
    numbers = {}
    for key in (*NOISE_KEYS, "rate_hz"):
        if key not in values:
            raise DatasetFormatError(path, f"missing key {key!r}")
        numbers[key] = yaml_float(values[key], path, key)
    return ImuNoise(**numbers)


def read_camera_yaml(path: Path) -> tuple[PinholeCamera, float]:
    """Reads an EuRoC camera ``sensor.yaml``.

    Returns:
        The camera (``T_body_cam`` = ``T_BS``, radtan distortion) and its rate in Hz.

    Raises:
        DatasetFormatError: naming the file and key on a missing or bad entry, or an unsupported model.
    """
    config = load_yaml(path)
    model = config.get("camera_model", "pinhole")
    if model != "pinhole":
        raise DatasetFormatError(path, f"key 'camera_model': only 'pinhole' is supported, got {model!r}")
    distortion_model = config.get("distortion_model", "radial-tangential")
    if distortion_model not in ("radial-tangential", "radtan", "none"):
        raise DatasetFormatError(path, f"key 'distortion_model': unsupported {distortion_model!r}")
    fu, fv, cu, cv = yaml_floats(config, "intrinsics", path, 4)
    width, height = (int(value) for value in yaml_floats(config, "resolution", path, 2))
    distortion = (
        yaml_floats(config, "distortion_coefficients", path)
        if "distortion_coefficients" in config
        else np.zeros(4)
    )
    if distortion.size not in (4, 5, 8):
        raise DatasetFormatError(
            path, f"key 'distortion_coefficients': expected 4, 5 or 8, got {distortion.size}"
        )
    rate_hz = yaml_float(config.get("rate_hz", 20.0), path, "rate_hz")
    try:
        camera = PinholeCamera(
            width, height, fu, fv, cu, cv, distortion=distortion, T_body_cam=read_T_BS(config, path)
        )
    except ValueError as error:
        raise DatasetFormatError(path, str(error)) from None
    return camera, rate_hz


# ------------------------------------------------------------------------------------------------ reader
class EurocDataset(Dataset):
    """Reader of an EuRoC-layout folder (real EuRoC or a Sylvan recording).

    Attributes:
        path: the folder given (holding ``mav0/``, or ``mav0`` itself).
        root: the ``mav0`` folder.
        rig: stereo calibration from cam0/cam1 ``sensor.yaml``, or None without cameras.
        imu_noise: noise figures of ``imu0/sensor.yaml``, or None when absent.
        T_body_imu: ``T_BS`` of the IMU (identity in EuRoC: the IMU frame is the body).
        gps_info: the parsed ``gps0/sensor.yaml``, or None without GPS.
    """

    def __init__(self, path: Path | str, ground_truth_tum: Path | str | None = None) -> None:
        """Opens the folder; CSVs are parsed on first use.

        Args:
            path: folder holding ``mav0/`` or the ``mav0`` folder itself.
            ground_truth_tum: optional TUM trajectory of the body in the world, used by ``ground_truth()``
                when the folder has no ground-truth CSV.
        """
        self.path = Path(path)
        self.root = (
            self.path
            if self.path.name == "mav0" and not (self.path / "mav0").is_dir()
            else self.path / "mav0"
        )
        if not self.root.is_dir():
            raise DatasetFormatError(self.root, "EuRoC mav0 folder is missing")
        self._ground_truth_tum = Path(ground_truth_tum) if ground_truth_tum is not None else None
        self.rig: StereoRig | None = None
        self._frames: list[tuple[int, Path, Path]] = []
        if (self.root / "cam0").is_dir():
            self._open_cameras()
        self.imu_noise: ImuNoise | None = None
        self.T_body_imu = np.eye(4)
        imu_yaml = self.root / "imu0" / "sensor.yaml"
        if imu_yaml.is_file():
            config = load_yaml(imu_yaml)
            if "T_BS" in config:
                self.T_body_imu = read_T_BS(config, imu_yaml)
            if all(key in config for key in NOISE_KEYS):
                self.imu_noise = read_imu_noise(config, imu_yaml)
        gps_yaml = self.root / "gps0" / "sensor.yaml"
        self.gps_info: dict | None = load_yaml(gps_yaml) if gps_yaml.is_file() else None
        self._imu: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _open_cameras(self) -> None:
        cams = []
        listings = []
        for name in ("cam0", "cam1"):
            folder = self.root / name
            if not folder.is_dir():
                raise DatasetFormatError(folder, "camera folder is missing (stereo needs cam0 and cam1)")
            cams.append(read_camera_yaml(folder / "sensor.yaml"))
            csv_path = folder / "data.csv"
            listing = {}
            for number, (t_text, filename) in read_csv_rows(csv_path, (2,)):
                listing[parse_int(t_text, csv_path, number, "timestamp")] = folder / "data" / filename
            listings.append(listing)
        self.rig = StereoRig(cam0=cams[0][0], cam1=cams[1][0], rate_hz=cams[0][1])
        common = sorted(set(listings[0]) & set(listings[1]))
        dropped = len(listings[0]) + len(listings[1]) - 2 * len(common)
        if dropped:
            logger.warning(
                "%s: %d camera rows without a partner in the other camera are skipped", self.root, dropped
            )
        self._frames = [(t_ns, listings[0][t_ns], listings[1][t_ns]) for t_ns in common]

    # ------------------------------------------------------------------------------------------- frames
    @property
    def num_frames(self) -> int:
        return len(self._frames)

    @property
    def frame_times_ns(self) -> list[int]:
        """Stereo frame times, ns, ascending."""
        return [t_ns for t_ns, _, _ in self._frames]

    def read_frame(self, index: int) -> StereoFrame:
        """Loads frame ``index`` (images, and ground-truth depth and segmentation when recorded)."""
        t_ns, left_path, right_path = self._frames[index]
        depth = self._read_extra(t_ns, "depth")
        segmentation = self._read_extra(t_ns, "segmentation")
        try:
            return StereoFrame(t_ns, read_image(left_path), read_image(right_path), depth, segmentation)
        except ValueError as error:
            if isinstance(error, DatasetFormatError):
                raise
            raise DatasetFormatError(left_path, str(error)) from None

    def _read_extra(self, t_ns: int, kind: str) -> np.ndarray | None:
        folder = self.root / "cam0" / kind
        if not folder.is_dir():
            return None
        npy = folder / f"{t_ns}.npy"
        if npy.is_file():
            return np.load(npy, allow_pickle=False)
        png = folder / f"{t_ns}.png"
        if not png.is_file():
            return None
        image = read_image(png)
        if kind == "depth":
            depth_m = image.astype(np.float32) / np.float32(1000.0)
            depth_m[image == 0] = np.nan
            return depth_m
        return image.astype(np.int32)

    def stereo_frames(self) -> Iterator[StereoFrame]:
        for index in range(len(self._frames)):
            yield self.read_frame(index)

    # ---------------------------------------------------------------------------------------------- IMU
    def imu_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All IMU rows: (t_ns (N,) int64, gyro (N, 3) rad/s, specific force (N, 3) m/s^2), body frame.

        When ``imu0``'s ``T_BS`` is not identity the vectors are rotated into the body (lever arm ignored).
        """
        if self._imu is None:
            path = self.root / "imu0" / "data.csv"
            if not path.is_file():
                self._imu = (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
                return self._imu
            times, values = [], []
            for number, fields in read_csv_rows(path, (7,)):
                times.append(parse_int(fields[0], path, number, "timestamp"))
                values.append([parse_float(text, path, number) for text in fields[1:]])
            array = np.array(values, dtype=float).reshape(-1, 6)
            gyro, accel = array[:, :3], array[:, 3:]
            R_body_imu = self.T_body_imu[:3, :3]
            if not np.array_equal(R_body_imu, np.eye(3)):
                gyro, accel = gyro @ R_body_imu.T, accel @ R_body_imu.T
            self._imu = (np.array(times, dtype=np.int64), gyro, accel)
        return self._imu

    def imu_samples(self) -> Iterator[ImuSample]:
        t_ns, gyro, accel = self.imu_arrays()
        for index in range(t_ns.shape[0]):
            yield ImuSample(int(t_ns[index]), gyro[index], accel[index])

    # ---------------------------------------------------------------------------------------------- GPS
    def gps_fixes(self) -> Iterator[GpsFix]:
        path = self.root / "gps0" / "data.csv"
        if not path.is_file():
            return
        for number, fields in read_csv_rows(path, (7, 10)):
            numbers = [parse_float(text, path, number) for text in fields[1:6]]
            velocity = None
            if len(fields) == 10 and any(fields[7:]):
                velocity = np.array([parse_float(text, path, number, "velocity") for text in fields[7:]])
            try:
                yield GpsFix(
                    t_ns=parse_int(fields[0], path, number, "timestamp"),
                    latitude_deg=numbers[0],
                    longitude_deg=numbers[1],
                    altitude_m=numbers[2],
                    horizontal_accuracy_m=numbers[3],
                    vertical_accuracy_m=numbers[4],
                    velocity_enu_mps=velocity,
                    num_satellites=parse_int(fields[6], path, number, "num_satellites"),
                )
            except ValueError as error:
                if isinstance(error, DatasetFormatError):
                    raise
                raise DatasetFormatError(path, str(error), number) from None

    # ------------------------------------------------------------------------------------- ground truth
    def ground_truth(self) -> list[NavState]:
        """Ground truth from ``state_groundtruth_estimate0``/``gt0`` CSV, else the TUM file given, else [].

        ``T_world_body = T_RS @ inv(T_BS)`` with ``T_BS`` from the ground-truth ``sensor.yaml`` (identity in
        EuRoC). Velocity is the world-frame velocity of S; biases are as estimated in the CSV.
        """
        for name in GT_FOLDERS:
            path = self.root / name / "data.csv"
            if path.is_file():
                return self._read_ground_truth_csv(path)
        if self._ground_truth_tum is not None:
            return read_tum_states(self._ground_truth_tum)
        return []

    def _read_ground_truth_csv(self, path: Path) -> list[NavState]:
        yaml_path = path.parent / "sensor.yaml"
        T_sensor_body = np.eye(4)
        if yaml_path.is_file():
            config = load_yaml(yaml_path)
            if "T_BS" in config:
                T_sensor_body = invert_transform(read_T_BS(config, yaml_path))
        apply = not np.array_equal(T_sensor_body, np.eye(4))
        states = []
        for number, fields in read_csv_rows(path, (17,)):
            t_ns = parse_int(fields[0], path, number, "timestamp")
            v = [parse_float(text, path, number) for text in fields[1:]]
            if not np.linalg.norm(v[3:7]) > 1e-6:
                raise DatasetFormatError(path, "zero quaternion", number)
            T = transform_from_pose(np.array(v[0:3]), np.array(v[3:7]))
            states.append(
                NavState(
                    t_ns=t_ns,
                    T_world_body=T @ T_sensor_body if apply else T,
                    velocity_world_mps=np.array(v[7:10]),
                    gyro_bias_radps=np.array(v[10:13]),
                    accel_bias_mps2=np.array(v[13:16]),
                )
            )
        return states

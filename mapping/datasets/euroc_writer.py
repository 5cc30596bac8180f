"""EuRoC MAV layout writer (:class:`EurocWriter`), with Sylvan's extensions for simulator recordings.

It writes what :class:`mapping.datasets.euroc.EurocDataset` reads (the layout is described there). Every
float is written as its shortest round-trip text, so write -> read reproduces arrays, images, timestamps and
calibration exactly (ground-truth rotations go through a quaternion and keep ~1e-16).
"""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

import cv2
import numpy as np

from mapping.calibration import StereoRig
from mapping.datasets.base import format_float, sensor_yaml_text, yaml_list
from mapping.datasets.euroc import (
    CAM_HEADER,
    GPS_HEADER,
    GT_FOLDERS,
    GT_HEADER,
    IMU_HEADER,
    read_imu_noise,
)
from mapping.frames import pose_from_transform
from mapping.imu_preintegration import ImuNoise
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame


class EurocWriter:
    """Writes a dataset in the EuRoC layout under ``<root>/mav0`` (a context manager).

    Example:
        >>> with EurocWriter(root, rig, imu_noise, gps=True) as writer:  # doctest: +SKIP
        ...     writer.write_imu(sample)
    """

    def __init__(
        self,
        root: Path | str,
        rig: StereoRig | None,
        imu_noise: ImuNoise | dict | None = None,
        gps: bool = False,
        *,
        overwrite: bool = False,
        gps_rate_hz: float = 5.0,
        comment: str = "Sylvan recording",
    ) -> None:
        """Creates the folders, the ``sensor.yaml`` files and the CSV headers.

        Args:
            root: dataset folder; ``mav0/`` is created inside.
            rig: the stereo calibration (``T_body_cam`` -> ``T_BS``), or None to write no cameras.
            imu_noise: the IMU noise figures (EuRoC keys and ``rate_hz``), or None.
            gps: whether to create ``gps0/``.
            overwrite: allow writing into an existing non-empty ``mav0``.
            gps_rate_hz: nominal GPS rate written to ``gps0/sensor.yaml``, Hz.
            comment: text of the yaml ``comment`` fields.

        Raises:
            FileExistsError: when ``mav0`` exists and is not empty and ``overwrite`` is False.
        """
        self.root = Path(root) / "mav0"
        if self.root.is_dir() and any(self.root.iterdir()) and not overwrite:
            raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True)")
        self.rig = rig
        self._files: dict[str, TextIO] = {}
        self._last_t_ns: dict[str, int] = {}
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "body.yaml").write_text(f"%YAML:1.0\ncomment: {comment}\n", encoding="utf-8")
        if rig is not None:
            for name, camera in (("cam0", rig.cam0), ("cam1", rig.cam1)):
                extra = [
                    "# Camera specific definitions.",
                    f"rate_hz: {format_float(rig.rate_hz)}",
                    f"resolution: [{camera.width_px}, {camera.height_px}]",
                    "camera_model: pinhole",
                    f"intrinsics: {yaml_list([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px])}"
                    " #fu, fv, cu, cv",
                    "distortion_model: radial-tangential",
                    f"distortion_coefficients: {yaml_list(camera.distortion)}",
                ]
                self._open(
                    name,
                    CAM_HEADER,
                    sensor_yaml_text("camera", f"{comment} {name}", camera.T_body_cam, extra),
                )
                (self.root / name / "data").mkdir(exist_ok=True)
        extra = []
        if imu_noise is not None:
            noise = imu_noise if isinstance(imu_noise, ImuNoise) else read_imu_noise(imu_noise)
            extra = [f"{key}: {format_float(value)}" for key, value in noise.as_dict().items()]
        self._open("imu0", IMU_HEADER, sensor_yaml_text("imu", f"{comment} IMU", np.eye(4), extra))
        if gps:
            extra = [f"rate_hz: {format_float(gps_rate_hz)}"]
            self._open(
                "gps0", GPS_HEADER, sensor_yaml_text("gps", f"{comment} GNSS antenna", np.eye(4), extra)
            )
        self._open(
            GT_FOLDERS[0],
            GT_HEADER,
            sensor_yaml_text("visual-inertial", f"{comment} ground truth", np.eye(4), []),
        )

    def _open(self, name: str, header: str, sensor_yaml: str) -> None:
        folder = self.root / name
        folder.mkdir(exist_ok=True)
        (folder / "sensor.yaml").write_text(sensor_yaml, encoding="utf-8")
        handle = (folder / "data.csv").open("w", encoding="utf-8", newline="")
        handle.write(header + "\n")
        self._files[name] = handle

    def _check_time(self, stream: str, t_ns: int) -> None:
        if stream not in self._files:
            raise ValueError(f"this writer has no {stream} stream (check the rig / gps arguments)")
        last = self._last_t_ns.get(stream)
        if last is not None and t_ns <= last:
            raise ValueError(f"{stream}: t_ns {t_ns} is not after the previous {last}")
        self._last_t_ns[stream] = t_ns

    def write_frame(self, frame: StereoFrame) -> None:
        """Writes both images (PNG) and, when present, cam0 depth (float32 m) and segmentation (int32)."""
        self._check_time("cam0", frame.t_ns)
        camera = self.rig.cam0
        if frame.image_left.shape[:2] != (camera.height_px, camera.width_px):
            raise ValueError(
                f"image shape {frame.image_left.shape} does not match the rig "
                f"{camera.width_px}x{camera.height_px}"
            )
        if frame.image_left.dtype != np.uint8 or frame.image_right.dtype != np.uint8:
            raise ValueError("images must be uint8")
        for name, image in (("cam0", frame.image_left), ("cam1", frame.image_right)):
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            path = self.root / name / "data" / f"{frame.t_ns}.png"
            if not cv2.imwrite(str(path), image):
                raise OSError(f"could not write {path}")
            self._files[name].write(f"{frame.t_ns},{frame.t_ns}.png\n")
        for kind, array, dtype in (
            ("depth", frame.depth_left_m, np.float32),
            ("segmentation", frame.segmentation_left, np.int32),
        ):
            if array is not None:
                folder = self.root / "cam0" / kind
                folder.mkdir(exist_ok=True)
                np.save(folder / f"{frame.t_ns}.npy", np.asarray(array).astype(dtype, copy=False))

    def write_imu(self, sample: ImuSample) -> None:
        """Appends an IMU row (body-frame gyro rad/s and specific force m/s^2)."""
        self._check_time("imu0", sample.t_ns)
        values = (*sample.angular_velocity_body_radps, *sample.specific_force_body_mps2)
        self._files["imu0"].write(f"{sample.t_ns}," + ",".join(format_float(v) for v in values) + "\n")

    def write_gps(self, fix: GpsFix) -> None:
        """Appends a GPS row (velocity columns left empty when the fix has none)."""
        self._check_time("gps0", fix.t_ns)
        numbers = [
            fix.latitude_deg,
            fix.longitude_deg,
            fix.altitude_m,
            fix.horizontal_accuracy_m,
            fix.vertical_accuracy_m,
        ]
        fields = [str(fix.t_ns), *(format_float(v) for v in numbers), str(int(fix.num_satellites))]
        fields += (
            [format_float(v) for v in fix.velocity_enu_mps]
            if fix.velocity_enu_mps is not None
            else ["", "", ""]
        )
        self._files["gps0"].write(",".join(fields) + "\n")

    def write_ground_truth(self, state: NavState) -> None:
        """Appends a ground-truth row: position, q_wxyz, velocity, gyro bias, accel bias."""
        self._check_time(GT_FOLDERS[0], state.t_ns)
        position, q_wxyz = pose_from_transform(state.T_world_body)
        values = (
            *position,
            *q_wxyz,
            *state.velocity_world_mps,
            *state.gyro_bias_radps,
            *state.accel_bias_mps2,
        )
        self._files[GT_FOLDERS[0]].write(f"{state.t_ns}," + ",".join(format_float(v) for v in values) + "\n")

    def close(self) -> None:
        """Flushes and closes every CSV (idempotent)."""
        for handle in self._files.values():
            handle.close()

    def __enter__(self) -> EurocWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

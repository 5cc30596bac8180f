"""KITTI odometry sequences: rectified grey stereo, ``calib.txt``, optional ``poses.txt`` and ``times.txt``.

Layout of a sequence folder::

    calib.txt     "P0: 12 numbers" lines (P0..P3, Tr); lines without a key are P0, P1, P2, P3 in order
    image_0/ image_1/   (official) or image_l/ image_r/ (some samples): 000000.png ...
    poses.txt     optional, 12 numbers per line: 3x4 row-major T_world_cam0 (KITTI camera frame: x right,
                  y down, z forward; the world is cam0 at frame 0)
    times.txt     optional, one time in seconds per frame; without it frames are 10 Hz: t_ns = i * 100_000_000

Frames: KITTI odometry has no IMU, so Sylvan's body is an FLU frame coincident with cam0
(``T_body_cam0 = [R_FLU_OPTICAL | 0]``), and the world is that body frame at frame 0 (FLU, not ENU):
``T_world_body(0)`` is the identity, x points along the car's initial heading, z up (approximately, as the car
is level).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from mapping.calibration import PinholeCamera, StereoRig
from mapping.datasets.base import (
    Dataset,
    DatasetFormatError,
    parse_float,
    read_text_lines,
    seconds_text_to_ns,
)
from mapping.frames import R_FLU_OPTICAL, invert_transform, make_transform
from mapping.messages import NavState, StereoFrame

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 10.0
CALIB_KEYS = ("P0", "P1", "P2", "P3")
T_BODY_CAM0 = make_transform(R_FLU_OPTICAL, np.zeros(3))


def _matrix_3x4(fields: list[str], path: Path, line: int) -> np.ndarray:
    if len(fields) != 12:
        raise DatasetFormatError(path, f"expected 12 numbers, got {len(fields)}", line)
    return np.array([parse_float(text, path, line) for text in fields], dtype=float).reshape(3, 4)


def read_calib(path: Path | str) -> dict[str, np.ndarray]:
    """Reads a KITTI ``calib.txt`` into {key: 3x4 array} (``P0``..``P3``, ``Tr``).

    Raises:
        DatasetFormatError: naming the file and line on a bad line, or when P0 or P1 is missing.
    """
    path = Path(path)
    calib: dict[str, np.ndarray] = {}
    unnamed = 0
    for number, line in read_text_lines(path):
        key, sep, rest = line.partition(":")
        if sep:
            key = key.strip()
            if not key or " " in key:
                raise DatasetFormatError(path, f"bad key {key!r}", number)
            fields = rest.split()
        else:
            if unnamed >= len(CALIB_KEYS):
                raise DatasetFormatError(path, "too many lines without a key", number)
            key, fields = CALIB_KEYS[unnamed], line.split()
            unnamed += 1
        if key in calib:
            raise DatasetFormatError(path, f"duplicate key {key!r}", number)
        calib[key] = _matrix_3x4(fields, path, number)
    for key in ("P0", "P1"):
        if key not in calib:
            raise DatasetFormatError(path, f"missing {key}")
    return calib


def read_poses(path: Path | str) -> list[np.ndarray]:
    """Reads a KITTI ``poses.txt``: one 4x4 ``T_world_cam0`` (KITTI camera frame) per line."""
    path = Path(path)
    poses = []
    for number, line in read_text_lines(path):
        T = np.eye(4)
        T[:3, :] = _matrix_3x4(line.split(), path, number)
        poses.append(T)
    return poses


def rig_from_calib(calib: dict[str, np.ndarray], width_px: int, height_px: int, rate_hz: float) -> StereoRig:
    """The rectified grey pair (P0 left, P1 right) as a :class:`StereoRig` with zero distortion.

    The baseline comes from ``P1[0, 3] = -fx * B`` (relative to P0's, which is 0 in KITTI); cam1 sits at
    +B along cam0's optical x.
    """
    cameras = []
    P0 = calib["P0"]
    for key in ("P0", "P1"):
        P = calib[key]
        offset_m = -(P[0, 3] - P0[0, 3]) / P[0, 0]
        T_cam0_cam = make_transform(np.eye(3), [offset_m, 0.0, 0.0])
        cameras.append(
            PinholeCamera(
                width_px, height_px, P[0, 0], P[1, 1], P[0, 2], P[1, 2],
                distortion=np.zeros(5), T_body_cam=T_BODY_CAM0 @ T_cam0_cam,
            )
        )  # fmt: skip
    return StereoRig(cam0=cameras[0], cam1=cameras[1], rate_hz=rate_hz)


class KittiOdometry(Dataset):
    """Reader of one KITTI odometry sequence folder.

    Attributes:
        path: the sequence folder.
        calib: the 3x4 matrices of ``calib.txt`` by key.
        rig: the rectified grey stereo rig (body = FLU at cam0).
    """

    LEFT_FOLDERS = ("image_0", "image_l")
    RIGHT_FOLDERS = ("image_1", "image_r")

    def __init__(self, path: Path | str, rate_hz: float = DEFAULT_RATE_HZ) -> None:
        """Opens the sequence.

        Args:
            path: the sequence folder.
            rate_hz: frame rate assumed when there is no ``times.txt``, Hz.

        Raises:
            DatasetFormatError: naming the file or folder that is missing or malformed.
        """
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetFormatError(self.path, "KITTI sequence folder is missing")
        self.calib = read_calib(self.path / "calib.txt")
        left_dir = self._find_folder(self.LEFT_FOLDERS)
        right_dir = self._find_folder(self.RIGHT_FOLDERS)
        left = sorted(left_dir.glob("*.png"))
        right_names = {p.name for p in right_dir.glob("*.png")}
        if not left:
            raise DatasetFormatError(left_dir, "no .png images")
        missing = [p.name for p in left if p.name not in right_names]
        if missing or len(right_names) != len(left):
            raise DatasetFormatError(right_dir, f"left and right images differ (e.g. {missing[:3]})")
        self._images = [(p, right_dir / p.name) for p in left]
        first = cv2.imread(str(left[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise DatasetFormatError(left[0], "image is unreadable")
        height, width = first.shape[:2]
        times_path = self.path / "times.txt"
        if times_path.is_file():
            self._t_ns = [
                seconds_text_to_ns(line.split()[0], times_path, n) for n, line in read_text_lines(times_path)
            ]
            if len(self._t_ns) != len(self._images):
                raise DatasetFormatError(
                    times_path, f"{len(self._t_ns)} times for {len(self._images)} frames"
                )
            rate_hz = (
                (len(self._t_ns) - 1) / ((self._t_ns[-1] - self._t_ns[0]) * 1e-9)
                if len(self._t_ns) > 1
                else rate_hz
            )
        else:
            period_ns = int(round(1e9 / rate_hz))
            self._t_ns = [index * period_ns for index in range(len(self._images))]
        self.rig = rig_from_calib(self.calib, width, height, rate_hz)
        self._poses: list[np.ndarray] | None = None

    def _find_folder(self, names: tuple[str, ...]) -> Path:
        for name in names:
            if (self.path / name).is_dir():
                return self.path / name
        raise DatasetFormatError(self.path, f"no image folder ({' or '.join(names)})")

    @property
    def num_frames(self) -> int:
        return len(self._images)

    @property
    def frame_times_ns(self) -> list[int]:
        """Frame times, ns (from times.txt, else ``i * 100 ms`` at the default 10 Hz)."""
        return list(self._t_ns)

    def read_frame(self, index: int) -> StereoFrame:
        """Loads stereo frame ``index`` (grey HxW uint8 images)."""
        left_path, right_path = self._images[index]
        images = []
        for path in (left_path, right_path):
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise DatasetFormatError(path, "image is missing or unreadable")
            images.append(image)
        try:
            return StereoFrame(self._t_ns[index], images[0], images[1])
        except ValueError as error:
            raise DatasetFormatError(left_path, str(error)) from None

    def stereo_frames(self) -> Iterator[StereoFrame]:
        for index in range(len(self._images)):
            yield self.read_frame(index)

    def poses_T_world_cam0(self) -> list[np.ndarray]:
        """The raw ``poses.txt`` poses (4x4 ``T_world_cam0``, KITTI camera convention), [] when absent."""
        if self._poses is None:
            path = self.path / "poses.txt"
            self._poses = read_poses(path) if path.is_file() else []
            if self._poses and len(self._poses) != len(self._images):
                raise DatasetFormatError(path, f"{len(self._poses)} poses for {len(self._images)} frames")
        return [T.copy() for T in self._poses]

    def ground_truth(self) -> list[NavState]:
        """Ground truth in Sylvan frames: body FLU at cam0, world = body at frame 0; velocity unknown (NaN).

        ``T_world_body(i) = T_body_cam0 @ inv(T_kitti_cam0(0)) @ T_kitti_cam0(i) @ inv(T_body_cam0)``.
        """
        poses = self.poses_T_world_cam0()
        if not poses:
            return []
        T_world_kitti = T_BODY_CAM0 @ invert_transform(poses[0])
        T_cam0_body = invert_transform(T_BODY_CAM0)
        return [
            NavState(
                t_ns=t_ns, T_world_body=T_world_kitti @ T @ T_cam0_body, velocity_world_mps=np.full(3, np.nan)
            )
            for t_ns, T in zip(self._t_ns, poses, strict=True)
        ]

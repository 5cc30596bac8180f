"""Stereo-rig calibration files (OpenCV YAML, Kalibr camchain, EuRoC, KITTI) and rectification.

Readers return a :class:`~mapping.calibration.StereoRig`; :func:`write_opencv_yaml` writes one back.
:func:`rectify_rig` computes the rectification (``cv2.stereoRectify`` + ``cv2.initUndistortRectifyMap``)
and the rectified rig, in which both cameras share intrinsics, have no distortion, and cam1 sits at
``+baseline_m`` along cam0's optical x axis, so matched points lie on the same image row.

Frames: ``T_body_cam`` of each camera is kept from the file. Files without a body (OpenCV stereo YAML
without ``T_body_cam0``, Kalibr without ``T_cam_imu``) get an FLU body at cam0, as the KITTI reader does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mapping.calibration import PinholeCamera, StereoRig
from mapping.datasets.base import DatasetFormatError, load_yaml
from mapping.datasets.euroc import read_camera_yaml
from mapping.datasets.kitti import T_BODY_CAM0, read_calib, rig_from_calib
from mapping.frames import invert_transform, make_transform

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- OpenCV
def _fs_matrix(storage: cv2.FileStorage, names: tuple[str, ...], path: Path, shape=None) -> np.ndarray:
    for name in names:
        node = storage.getNode(name)
        if not node.empty():
            matrix = node.mat()
            if matrix is None:
                raise DatasetFormatError(path, f"key {name!r}: expected an OpenCV matrix")
            matrix = np.asarray(matrix, dtype=float)
            if shape is not None and matrix.size != int(np.prod(shape)):
                raise DatasetFormatError(path, f"key {name!r}: expected {shape}, got {matrix.shape}")
            return matrix.reshape(shape) if shape is not None else matrix.reshape(-1)
    raise DatasetFormatError(path, f"missing key {' or '.join(repr(n) for n in names)}")


def _fs_number(storage: cv2.FileStorage, name: str, default: float | None = None) -> float | None:
    node = storage.getNode(name)
    return default if node.empty() else float(node.real())


def read_opencv_yaml(path: Path | str) -> StereoRig:
    """Reads a stereo calibration in OpenCV ``FileStorage`` YAML.

    Keys (OpenCV ``stereo_calib`` names accepted in brackets): ``image_width``, ``image_height``,
    ``K1`` [``M1``], ``D1``, ``K2`` [``M2``], ``D2``, ``R``, ``T`` (``p_cam1 = R p_cam0 + T``, metres, as
    ``cv2.stereoCalibrate`` returns), optional ``T_body_cam0`` (4x4) and ``rate_hz``.

    Raises:
        DatasetFormatError: naming the file and the missing or malformed key.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "file is missing")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as error:
        raise DatasetFormatError(path, f"not an OpenCV YAML file: {error}") from None
    try:
        if not storage.isOpened():
            raise DatasetFormatError(path, "not an OpenCV YAML file")
        width, height = _fs_number(storage, "image_width"), _fs_number(storage, "image_height")
        if width is None or height is None:
            raise DatasetFormatError(path, "missing key 'image_width' or 'image_height'")
        K1 = _fs_matrix(storage, ("K1", "M1"), path, (3, 3))
        K2 = _fs_matrix(storage, ("K2", "M2"), path, (3, 3))
        D1 = _fs_matrix(storage, ("D1",), path)
        D2 = _fs_matrix(storage, ("D2",), path)
        R = _fs_matrix(storage, ("R",), path, (3, 3))
        T = _fs_matrix(storage, ("T",), path, (3,))
        node = storage.getNode("T_body_cam0")
        T_body_cam0 = T_BODY_CAM0 if node.empty() else _fs_matrix(storage, ("T_body_cam0",), path, (4, 4))
        rate_hz = _fs_number(storage, "rate_hz", 20.0)
    finally:
        storage.release()
    T_cam0_cam1 = invert_transform(make_transform(R, T))
    try:
        cam0 = _camera(K1, D1, int(width), int(height), T_body_cam0)
        cam1 = _camera(K2, D2, int(width), int(height), T_body_cam0 @ T_cam0_cam1)
    except ValueError as error:
        raise DatasetFormatError(path, str(error)) from None
    return StereoRig(cam0, cam1, rate_hz=float(rate_hz))


def _camera(K: np.ndarray, D: np.ndarray, width: int, height: int, T_body_cam: np.ndarray) -> PinholeCamera:
    return PinholeCamera(
        width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
        distortion=np.asarray(D, dtype=float).reshape(-1), T_body_cam=T_body_cam,
    )  # fmt: skip


def write_opencv_yaml(path: Path | str, rig: StereoRig) -> None:
    """Writes ``rig`` as OpenCV YAML readable by :func:`read_opencv_yaml` and by ``cv2.FileStorage``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    T_cam1_cam0 = invert_transform(rig.T_cam0_cam1)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.write("image_width", int(rig.cam0.width_px))
        storage.write("image_height", int(rig.cam0.height_px))
        storage.write("K1", rig.cam0.K)
        storage.write("D1", rig.cam0.distortion.reshape(1, -1))
        storage.write("K2", rig.cam1.K)
        storage.write("D2", rig.cam1.distortion.reshape(1, -1))
        storage.write("R", T_cam1_cam0[:3, :3])
        storage.write("T", T_cam1_cam0[:3, 3].reshape(3, 1))
        storage.write("T_body_cam0", rig.cam0.T_body_cam)
        storage.write("rate_hz", float(rig.rate_hz))
    finally:
        storage.release()


# ---------------------------------------------------------------------------------------------- Kalibr
def _kalibr_camera(block: dict, name: str, path: Path) -> tuple[PinholeCamera, np.ndarray | None]:
    if not isinstance(block, dict):
        raise DatasetFormatError(path, f"key {name!r}: expected a mapping")
    if block.get("camera_model", "pinhole") != "pinhole":
        raise DatasetFormatError(path, f"key '{name}.camera_model': only 'pinhole' is supported")
    if block.get("distortion_model", "radtan") not in ("radtan", "none"):
        raise DatasetFormatError(path, f"key '{name}.distortion_model': only 'radtan' is supported")
    try:
        fu, fv, cu, cv = (float(v) for v in block["intrinsics"])
        width, height = (int(v) for v in block["resolution"])
        distortion = np.array([float(v) for v in block.get("distortion_coeffs", [0, 0, 0, 0])])
    except (KeyError, TypeError, ValueError) as error:
        raise DatasetFormatError(
            path, f"key {name!r}: bad or missing intrinsics/resolution ({error})"
        ) from None

    def matrix(key: str) -> np.ndarray | None:
        if key not in block:
            return None
        try:
            return np.array(block[key], dtype=float).reshape(4, 4)
        except (TypeError, ValueError):
            raise DatasetFormatError(path, f"key '{name}.{key}': expected a 4x4 matrix") from None

    T_cam_imu = matrix("T_cam_imu")
    T_body_cam = invert_transform(T_cam_imu) if T_cam_imu is not None else np.eye(4)
    try:
        camera = PinholeCamera(width, height, fu, fv, cu, cv, distortion, T_body_cam)
    except ValueError as error:
        raise DatasetFormatError(path, f"key {name!r}: {error}") from None
    return camera, matrix("T_cn_cnm1")


def read_kalibr_camchain(path: Path | str, rate_hz: float = 20.0) -> StereoRig:
    """Reads a Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` (``cam0``, ``cam1``, pinhole-radtan).

    The body is the IMU when the file has ``T_cam_imu``; else an FLU frame at cam0. cam1 comes from its
    ``T_cam_imu`` when present, else from ``T_cn_cnm1`` (``p_cam1 = T_cn_cnm1 p_cam0``).
    """
    content = load_yaml(path)
    if "cam0" not in content or "cam1" not in content:
        raise DatasetFormatError(path, "a Kalibr camchain needs 'cam0' and 'cam1'")
    cam0, _ = _kalibr_camera(content["cam0"], "cam0", path)
    cam1, T_cam1_cam0 = _kalibr_camera(content["cam1"], "cam1", path)
    has_imu = "T_cam_imu" in content["cam0"]
    if not has_imu:
        cam0.T_body_cam = T_BODY_CAM0.copy()
    if not (has_imu and "T_cam_imu" in content["cam1"]):
        if T_cam1_cam0 is None:
            raise DatasetFormatError(path, "key 'cam1.T_cn_cnm1' (or cam1.T_cam_imu) is missing")
        cam1.T_body_cam = cam0.T_body_cam @ invert_transform(T_cam1_cam0)
    return StereoRig(cam0, cam1, rate_hz=float(content.get("rate_hz", rate_hz)))


# --------------------------------------------------------------------------------------- EuRoC, KITTI
def read_euroc_rig(folder: Path | str) -> StereoRig:
    """Reads ``cam0/sensor.yaml`` and ``cam1/sensor.yaml`` of an EuRoC ``mav0`` folder (or its parent)."""
    folder = Path(folder)
    root = folder / "mav0" if (folder / "mav0").is_dir() else folder
    cam0, rate_hz = read_camera_yaml(root / "cam0" / "sensor.yaml")
    cam1, _ = read_camera_yaml(root / "cam1" / "sensor.yaml")
    return StereoRig(cam0, cam1, rate_hz=rate_hz)


def read_kitti_rig(calib_path: Path | str, width_px: int, height_px: int, rate_hz: float = 10.0) -> StereoRig:
    """Reads the rectified grey pair (P0, P1) of a KITTI ``calib.txt`` (body: FLU at cam0)."""
    return rig_from_calib(read_calib(calib_path), width_px, height_px, rate_hz)


def load_rig(path: Path | str) -> StereoRig:
    """Reads a rig from any supported file, detected from its contents.

    ``path`` may be an EuRoC folder (``mav0``), an OpenCV YAML, or a Kalibr camchain. KITTI ``calib.txt``
    lacks the image size: use :func:`read_kitti_rig` or the KITTI dataset reader.
    """
    path = Path(path)
    if path.is_dir():
        return read_euroc_rig(path)
    if not path.is_file():
        raise DatasetFormatError(path, "calibration file is missing")
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.startswith("%YAML") and ("K1" in text or "M1" in text):
        return read_opencv_yaml(path)
    if "cam0:" in text and "cam1:" in text:
        return read_kalibr_camchain(path)
    raise DatasetFormatError(path, "unknown calibration format (expected OpenCV YAML or Kalibr camchain)")


# --------------------------------------------------------------------------------------- rectification
@dataclass
class Rectification:
    """Rectification of a stereo rig.

    Attributes:
        rig: the rectified rig (shared intrinsics, no distortion, cam1 at +baseline along cam0's x).
        R_rect0_cam0, R_rect1_cam1: rotations of each raw optical frame into its rectified frame.
        maps: (map0x, map0y, map1x, map1y) float32 remap tables, or None when the rig is already
            rectified (images pass through unchanged).
        Q: the 4x4 disparity-to-depth matrix of ``cv2.stereoRectify``.
    """

    rig: StereoRig
    R_rect0_cam0: np.ndarray
    R_rect1_cam1: np.ndarray
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
    Q: np.ndarray

    @property
    def is_identity(self) -> bool:
        return self.maps is None

    def rectify(self, image_left: np.ndarray, image_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Remaps a raw pair into the rectified images (bilinear); a no-op for an already rectified rig."""
        if self.maps is None:
            return image_left, image_right
        map0x, map0y, map1x, map1y = self.maps
        return (
            cv2.remap(image_left, map0x, map0y, cv2.INTER_LINEAR),
            cv2.remap(image_right, map1x, map1y, cv2.INTER_LINEAR),
        )


def is_rectified(rig: StereoRig, atol_px: float = 1e-6) -> bool:
    """True when the rig needs no remap: no distortion, equal intrinsics, cam1 purely along cam0's +x."""
    a, b = rig.cam0, rig.cam1
    T = rig.T_cam0_cam1
    return bool(
        np.allclose(a.distortion, 0.0)
        and np.allclose(b.distortion, 0.0)
        and np.allclose(a.K, b.K, atol=atol_px)
        and (a.width_px, a.height_px) == (b.width_px, b.height_px)
        and np.allclose(T[:3, :3], np.eye(3), atol=1e-9)
        and T[0, 3] > 0.0
        and np.allclose(T[1:3, 3], 0.0, atol=1e-9)
    )


def rectify_rig(rig: StereoRig, alpha: float = 0.0) -> Rectification:
    """Computes the rectification of ``rig`` (``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY``).

    Args:
        rig: the raw rig (cam0 left, cam1 right).
        alpha: 0 keeps only valid pixels (zoomed in), 1 keeps every source pixel (black borders).

    Returns:
        The :class:`Rectification`; for an already rectified rig the identity (no remap).
    """
    if is_rectified(rig):
        Q = np.array(
            [[1, 0, 0, -rig.cam0.cx_px], [0, 1, 0, -rig.cam0.cy_px], [0, 0, 0, rig.cam0.fx_px],
             [0, 0, 1.0 / rig.baseline_m, 0]]
        )  # fmt: skip
        return Rectification(rig, np.eye(3), np.eye(3), None, Q)
    size = (rig.cam0.width_px, rig.cam0.height_px)
    T_cam1_cam0 = invert_transform(rig.T_cam0_cam1)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        rig.cam0.K, rig.cam0.distortion, rig.cam1.K, rig.cam1.distortion, size,
        T_cam1_cam0[:3, :3].copy(), T_cam1_cam0[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )  # fmt: skip
    maps = []
    for camera, R, P in ((rig.cam0, R1, P1), (rig.cam1, R2, P2)):
        mx, my = cv2.initUndistortRectifyMap(camera.K, camera.distortion, R, P, size, cv2.CV_32FC1)
        maps += [mx, my]
    baseline_m = -P2[0, 3] / P2[0, 0]
    if baseline_m <= 0.0:
        raise ValueError("cam1 is not to the right of cam0 after rectification (swap the cameras?)")
    T_body_rect0 = rig.cam0.T_body_cam @ make_transform(R1.T, np.zeros(3))
    T_body_rect1 = T_body_rect0 @ make_transform(np.eye(3), [baseline_m, 0.0, 0.0])
    cams = [
        PinholeCamera(size[0], size[1], P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], np.zeros(5), T)
        for T in (T_body_rect0, T_body_rect1)
    ]
    return Rectification(StereoRig(cams[0], cams[1], rig.rate_hz), R1, R2, tuple(maps), Q)

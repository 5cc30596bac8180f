"""Camera and stereo-rig calibration containers.

A :class:`StereoRig` holds two :class:`PinholeCamera` and where they sit on the body. Readers for the
calibration file formats (EuRoC ``sensor.yaml``, KITTI ``calib.txt``, ...) live next to the dataset readers
and build these objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapping.frames import invert_transform, is_rigid_transform


@dataclass(slots=True)
class PinholeCamera:
    """Pinhole intrinsics with optional radial-tangential distortion, OpenCV conventions.

    Pixel (0, 0) is the centre of the top-left pixel; ``u = fx * x / z + cx`` in the optical frame.

    Attributes:
        width_px, height_px: image size, pixels.
        fx_px, fy_px, cx_px, cy_px: focal lengths and principal point, pixels.
        distortion: OpenCV radtan coefficients (k1, k2, p1, p2[, k3]); empty or zeros when rectified.
        T_body_cam: 4x4 pose of this camera's optical frame in the body (FLU) frame.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        self.distortion = np.asarray(self.distortion, dtype=float).reshape(-1)
        self.T_body_cam = np.asarray(self.T_body_cam, dtype=float)
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not (self.fx_px > 0 and self.fy_px > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx_px} fy={self.fy_px}")
        if not is_rigid_transform(self.T_body_cam, atol=1e-4):
            raise ValueError("T_body_cam is not a rigid 4x4 transform")

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Projects optical-frame points (N, 3) to pixels (N, 2), ignoring distortion."""
        points_cam = np.atleast_2d(np.asarray(points_cam, dtype=float))
        z = points_cam[:, 2]
        return np.stack(
            [self.fx_px * points_cam[:, 0] / z + self.cx_px, self.fy_px * points_cam[:, 1] / z + self.cy_px],
            axis=1,
        )


@dataclass(slots=True)
class StereoRig:
    """Two cameras, cam0 (left, reference) and cam1 (right), on one body.

    Attributes:
        cam0, cam1: the cameras; each carries its own ``T_body_cam``.
        rate_hz: frame rate, Hz.
    """

    cam0: PinholeCamera
    cam1: PinholeCamera
    rate_hz: float = 20.0

    @property
    def T_cam0_cam1(self) -> np.ndarray:
        """Pose of cam1 in cam0's optical frame."""
        return invert_transform(self.cam0.T_body_cam) @ self.cam1.T_body_cam

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres, metres."""
        return float(np.linalg.norm(self.T_cam0_cam1[:3, 3]))

"""Frames, transforms and geodetic conversions: the one place that owns Sylvan's conventions.

Conventions (see docs/architecture.md):

* World: local ENU (x east, y north, z up), metres, origin at the home GPS fix.
* Body: FLU (x forward, y left, z up). MAVLink/ArduPilot speak NED world and FRD body; convert only at the
  vehicle boundary with the functions below.
* Camera: optical (x right, y down, z forward), as OpenCV.
* ``T_a_b`` is a 4x4 homogeneous transform taking coordinates in frame b to frame a: ``p_a = T_a_b @ p_b``.
* Quaternion order is always in the name: ``q_wxyz`` (EuRoC, gtsam) or ``q_xyzw`` (TUM, pybullet, scipy).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Rotation taking ENU coordinates to NED coordinates (its own inverse).
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Rotation taking FLU body coordinates to FRD body coordinates (its own inverse).
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])
# Rotation taking optical camera coordinates (x right, y down, z forward) to FLU coordinates.
R_FLU_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# WGS84 ellipsoid.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


# --------------------------------------------------------------------------------------------- transforms
def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Builds a 4x4 transform ``T_a_b`` from the rotation ``R_a_b`` (3x3) and translation ``t_a_b`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_transform(T_a_b: np.ndarray) -> np.ndarray:
    """Returns ``T_b_a`` for a rigid transform ``T_a_b``, using R^T rather than a general inverse."""
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Maps points (N, 3) or (3,) from frame b to frame a."""
    points_b = np.asarray(points_b, dtype=float)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def is_rigid_transform(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when T is 4x4 with an orthonormal right-handed rotation and a [0 0 0 1] last row."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    )


# -------------------------------------------------------------------------------------------- quaternions
def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorders a quaternion (..., 4) from w-first to w-last."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorders a quaternion (..., 4) from w-last to w-first."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def rotation_from_quat_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) of a unit quaternion in w-first order (normalised first)."""
    return Rotation.from_quat(quat_wxyz_to_xyzw(q_wxyz)).as_matrix()


def quat_wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w-first, w >= 0) of a rotation matrix."""
    q = quat_xyzw_to_wxyz(Rotation.from_matrix(R).as_quat())
    return q if q[0] >= 0.0 else -q


def transform_from_pose(position_xyz: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """``T_a_b`` from the position of b in a and the orientation of b in a (w-first quaternion)."""
    return make_transform(rotation_from_quat_wxyz(q_wxyz), position_xyz)


def pose_from_transform(T_a_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Splits ``T_a_b`` into (position_xyz, q_wxyz)."""
    return T_a_b[:3, 3].copy(), quat_wxyz_from_rotation(T_a_b[:3, :3])


def rotation_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the aerospace z-y-x order, in whatever world/body pair is meant."""
    return Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad]).as_matrix()


def rpy_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_rpy`: (roll_rad, pitch_rad, yaw_rad)."""
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return float(roll), float(pitch), float(yaw)


def so3_exp(omega_rad: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad)."""
    return Rotation.from_rotvec(np.asarray(omega_rad, dtype=float)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix."""
    return Rotation.from_matrix(R).as_rotvec()


# ------------------------------------------------------------------------------------- ENU/NED, FLU/FRD
def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """Converts vectors (..., 3) from ENU to NED coordinates (positions, velocities, accelerations)."""
    return np.asarray(v_enu, dtype=float) @ R_NED_ENU.T


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """Converts vectors (..., 3) from NED to ENU coordinates."""
    return np.asarray(v_ned, dtype=float) @ R_NED_ENU.T


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Converts body vectors (..., 3) from FLU to FRD (angular rates, specific force)."""
    return np.asarray(v_flu, dtype=float) @ R_FRD_FLU.T


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    """Converts body vectors (..., 3) from FRD to FLU."""
    return np.asarray(v_frd, dtype=float) @ R_FRD_FLU.T


def rotation_enu_flu_to_ned_frd(R_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude of an FLU body in ENU, re-expressed as the attitude of the FRD body in NED."""
    return R_NED_ENU @ R_enu_flu @ R_FRD_FLU


def rotation_ned_frd_to_enu_flu(R_ned_frd: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_enu_flu_to_ned_frd`."""
    return R_NED_ENU @ R_ned_frd @ R_FRD_FLU


def transform_enu_flu_to_ned_frd(T_enu_flu: np.ndarray) -> np.ndarray:
    """Pose of the FLU body in ENU -> pose of the FRD body in NED (same physical pose)."""
    return make_transform(rotation_enu_flu_to_ned_frd(T_enu_flu[:3, :3]), enu_to_ned(T_enu_flu[:3, 3]))


def transform_ned_frd_to_enu_flu(T_ned_frd: np.ndarray) -> np.ndarray:
    """Pose of the FRD body in NED -> pose of the FLU body in ENU."""
    return make_transform(rotation_ned_frd_to_enu_flu(T_ned_frd[:3, :3]), ned_to_enu(T_ned_frd[:3, 3]))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading CCW from east (ENU) -> heading clockwise from north (NED), wrapped to (-pi, pi]."""
    return wrap_angle(np.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading clockwise from north (NED) -> heading counter-clockwise from east (ENU)."""
    return wrap_angle(np.pi / 2.0 - yaw_ned_rad)


def wrap_angle(angle_rad: float) -> float:
    """Wraps an angle to (-pi, pi]."""
    wrapped = (angle_rad + np.pi) % (2.0 * np.pi) - np.pi
    return float(np.pi if wrapped == -np.pi else wrapped)


# ------------------------------------------------------------------------------------------------ geodesy
def wgs84_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    """Geodetic WGS84 (deg, deg, m above the ellipsoid) -> ECEF (m)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.array(
        [
            (n + alt_m) * np.cos(lat) * np.cos(lon),
            (n + alt_m) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + alt_m) * np.sin(lat),
        ]
    )


def ecef_to_wgs84(p_ecef: np.ndarray) -> tuple[float, float, float]:
    """ECEF (m) -> geodetic WGS84 (lat_deg, lon_deg, alt_m), iterating latitude to sub-millimetre."""
    x, y, z = (float(c) for c in p_ecef)
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    alt = 0.0
    for _ in range(10):
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n if abs(lat) < np.pi / 4 else z / np.sin(lat) - n * (1.0 - WGS84_E2)
        lat_next = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + alt)))
        if abs(lat_next - lat) < 1e-14:
            lat = lat_next
            break
        lat = lat_next
    return float(np.degrees(lat)), float(np.degrees(lon)), float(alt)


def _R_enu_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


class LocalTangentPlane:
    """Local ENU frame anchored at a WGS84 origin (the home fix); converts both ways.

    Args:
        lat_deg: origin latitude, degrees.
        lon_deg: origin longitude, degrees.
        alt_m: origin altitude above the WGS84 ellipsoid, metres.
    """

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        values = np.array([lat_deg, lon_deg, alt_m], dtype=float)
        if not np.all(np.isfinite(values)) or abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0:
            raise ValueError(f"invalid WGS84 origin lat={lat_deg} lon={lon_deg} alt={alt_m}")
        self.lat_deg, self.lon_deg, self.alt_m = float(lat_deg), float(lon_deg), float(alt_m)
        self._origin_ecef = wgs84_to_ecef(lat_deg, lon_deg, alt_m)
        self._R_enu_ecef = _R_enu_ecef(lat_deg, lon_deg)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """WGS84 (deg, deg, m) -> local ENU position (m)."""
        return self._R_enu_ecef @ (wgs84_to_ecef(lat_deg, lon_deg, alt_m) - self._origin_ecef)

    def to_wgs84(self, p_enu_m: np.ndarray) -> tuple[float, float, float]:
        """Local ENU position (m) -> WGS84 (lat_deg, lon_deg, alt_m)."""
        return ecef_to_wgs84(self._origin_ecef + self._R_enu_ecef.T @ np.asarray(p_enu_m, dtype=float))

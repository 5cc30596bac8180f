"""Round-trip and convention tests for mapping.frames."""

import numpy as np
import pytest

from mapping import frames as fr


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return fr.so3_exp(rng.normal(size=3))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_transform_inverse_and_composition(rng):
    T_a_b = fr.make_transform(random_rotation(rng), rng.normal(size=3))
    T_b_c = fr.make_transform(random_rotation(rng), rng.normal(size=3))
    p_c = rng.normal(size=(5, 3))
    np.testing.assert_allclose(fr.invert_transform(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)
    # p_a = T_a_b T_b_c p_c, applied in two steps or at once.
    np.testing.assert_allclose(
        fr.transform_points(T_a_b, fr.transform_points(T_b_c, p_c)),
        fr.transform_points(T_a_b @ T_b_c, p_c),
        atol=1e-12,
    )
    assert fr.is_rigid_transform(T_a_b)
    assert not fr.is_rigid_transform(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_quaternion_orders_round_trip(rng):
    R = random_rotation(rng)
    q_wxyz = fr.quat_wxyz_from_rotation(R)
    assert q_wxyz[0] >= 0
    np.testing.assert_allclose(fr.rotation_from_quat_wxyz(q_wxyz), R, atol=1e-12)
    q_xyzw = fr.quat_wxyz_to_xyzw(q_wxyz)
    np.testing.assert_allclose(q_xyzw[3], q_wxyz[0])
    np.testing.assert_allclose(fr.quat_xyzw_to_wxyz(q_xyzw), q_wxyz)
    # A 90 degree yaw about z: w = cos(45 deg), z = sin(45 deg).
    q = fr.quat_wxyz_from_rotation(fr.rotation_from_rpy(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)], atol=1e-12)
    position = rng.normal(size=3)
    T = fr.transform_from_pose(position, q_wxyz)
    p2, q2 = fr.pose_from_transform(T)
    np.testing.assert_allclose(p2, position)
    np.testing.assert_allclose(q2, q_wxyz, atol=1e-12)


def test_rpy_round_trip_and_axes():
    R = fr.rotation_from_rpy(0.1, -0.2, 2.5)
    np.testing.assert_allclose(fr.rpy_from_rotation(R), (0.1, -0.2, 2.5), atol=1e-12)
    # Positive pitch about FLU y (left) tips the nose down: body x gains a negative world z component.
    nose = fr.rotation_from_rpy(0.0, 0.3, 0.0) @ np.array([1.0, 0.0, 0.0])
    assert nose[2] < 0


def test_enu_ned_vectors():
    np.testing.assert_allclose(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    v = np.array([[0.3, -4.0, 7.0]])
    np.testing.assert_allclose(fr.ned_to_enu(fr.enu_to_ned(v)), v)
    np.testing.assert_allclose(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(fr.frd_to_flu(fr.flu_to_frd(v)), v)


def test_body_pose_enu_flu_to_ned_frd(rng):
    # Level, nose pointing north: ENU yaw = +90 deg, NED yaw = 0.
    T_enu_flu = fr.make_transform(fr.rotation_from_rpy(0.0, 0.0, np.pi / 2), [10.0, 20.0, 5.0])
    T_ned_frd = fr.transform_enu_flu_to_ned_frd(T_enu_flu)
    np.testing.assert_allclose(T_ned_frd[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T_ned_frd[:3, 3], [20.0, 10.0, -5.0])
    assert fr.rpy_from_rotation(T_ned_frd[:3, :3])[2] == pytest.approx(fr.yaw_enu_to_ned(np.pi / 2))
    # A point in the body maps to the same physical place in both conventions.
    T_random = fr.make_transform(random_rotation(rng), rng.normal(size=3))
    p_flu = rng.normal(size=3)
    p_enu = fr.transform_points(T_random, p_flu)
    p_ned = fr.transform_points(fr.transform_enu_flu_to_ned_frd(T_random), fr.flu_to_frd(p_flu))
    np.testing.assert_allclose(fr.ned_to_enu(p_ned), p_enu, atol=1e-12)
    np.testing.assert_allclose(
        fr.transform_ned_frd_to_enu_flu(fr.transform_enu_flu_to_ned_frd(T_random)), T_random, atol=1e-12
    )


def test_yaw_conversions_and_wrap():
    assert fr.yaw_enu_to_ned(0.0) == pytest.approx(np.pi / 2)  # facing east
    assert fr.yaw_ned_to_enu(fr.yaw_enu_to_ned(2.0)) == pytest.approx(2.0)
    assert fr.wrap_angle(3 * np.pi) == pytest.approx(np.pi)
    assert fr.wrap_angle(-np.pi) == pytest.approx(np.pi)
    assert fr.wrap_angle(-0.5) == pytest.approx(-0.5)


def test_optical_frame_axes():
    # Optical z (forward) is FLU x; optical x (right) is FLU -y; optical y (down) is FLU -z.
    np.testing.assert_allclose(fr.R_FLU_OPTICAL @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(fr.R_FLU_OPTICAL @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(fr.R_FLU_OPTICAL @ [0, 1, 0], [0, 0, -1])
    assert np.linalg.det(fr.R_FLU_OPTICAL) == pytest.approx(1.0)


def test_wgs84_ecef_known_points():
    np.testing.assert_allclose(fr.wgs84_to_ecef(0.0, 0.0, 0.0), [fr.WGS84_A_M, 0.0, 0.0], atol=1e-6)
    polar_radius = fr.WGS84_A_M * (1.0 - fr.WGS84_F)
    np.testing.assert_allclose(fr.wgs84_to_ecef(90.0, 0.0, 0.0), [0.0, 0.0, polar_radius], atol=1e-6)


@pytest.mark.parametrize(
    "lat_deg,lon_deg,alt_m", [(46.5, 7.9, 1200.0), (-33.9, 151.2, 30.0), (78.2, 15.6, 5.0)]
)
def test_local_tangent_plane_round_trip(lat_deg, lon_deg, alt_m):
    ltp = fr.LocalTangentPlane(lat_deg, lon_deg, alt_m)
    np.testing.assert_allclose(ltp.to_enu(lat_deg, lon_deg, alt_m), np.zeros(3), atol=1e-6)
    for p_enu in ([100.0, 0.0, 0.0], [0.0, 250.0, 0.0], [-1234.5, 987.6, 55.5]):
        lat, lon, alt = ltp.to_wgs84(p_enu)
        np.testing.assert_allclose(ltp.to_enu(lat, lon, alt), p_enu, atol=1e-6)
    # 100 m north is about 100 / 111.1 km of latitude; east moves longitude, not latitude.
    lat_n, lon_n, _ = ltp.to_wgs84([0.0, 100.0, 0.0])
    assert lon_n == pytest.approx(lon_deg, abs=1e-9)
    assert (lat_n - lat_deg) * 111_000 == pytest.approx(100.0, rel=0.01)
    lat_e, lon_e, _ = ltp.to_wgs84([100.0, 0.0, 0.0])
    assert lat_e == pytest.approx(lat_deg, abs=1e-6)
    assert lon_e > lon_deg


def test_local_tangent_plane_rejects_bad_origin():
    with pytest.raises(ValueError, match="invalid WGS84 origin"):
        fr.LocalTangentPlane(123.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        fr.LocalTangentPlane(float("nan"), 0.0, 0.0)

"""Calibration readers/writers and rectification."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from mapping.calibration import PinholeCamera, StereoRig
from mapping.calibration_io import (
    is_rectified,
    load_rig,
    read_euroc_rig,
    read_kalibr_camchain,
    read_kitti_rig,
    read_opencv_yaml,
    rectify_rig,
    write_opencv_yaml,
)
from mapping.datasets.base import DatasetFormatError
from mapping.frames import invert_transform, make_transform, so3_exp


def raw_rig() -> StereoRig:
    """A distorted, slightly verged rig (EuRoC-like numbers)."""
    R = so3_exp([0.01, -0.02, 0.005])
    cam0 = PinholeCamera(752, 480, 458.0, 457.0, 367.0, 248.0, np.array([-0.28, 0.07, 2e-4, 1.8e-5]))
    cam1 = PinholeCamera(
        752, 480, 457.0, 456.0, 380.0, 255.0, np.array([-0.283, 0.074, -1e-4, -3.6e-5]),
        T_body_cam=make_transform(R, [0.11, 0.001, -0.002]),
    )  # fmt: skip
    return StereoRig(cam0, cam1, rate_hz=20.0)


def assert_rigs_equal(a: StereoRig, b: StereoRig, atol: float = 1e-9) -> None:
    for ca, cb in ((a.cam0, b.cam0), (a.cam1, b.cam1)):
        np.testing.assert_allclose(ca.K, cb.K, atol=atol)
        np.testing.assert_allclose(ca.distortion, cb.distortion, atol=atol)
        np.testing.assert_allclose(ca.T_body_cam, cb.T_body_cam, atol=atol)
        assert (ca.width_px, ca.height_px) == (cb.width_px, cb.height_px)
    assert a.rate_hz == pytest.approx(b.rate_hz)


def test_opencv_yaml_round_trip(tmp_path):
    rig = raw_rig()
    write_opencv_yaml(tmp_path / "rig.yaml", rig)
    assert_rigs_equal(read_opencv_yaml(tmp_path / "rig.yaml"), rig)
    assert_rigs_equal(load_rig(tmp_path / "rig.yaml"), rig)


def test_opencv_yaml_stereo_calib_names_and_errors(tmp_path):
    rig = raw_rig()
    T_cam1_cam0 = invert_transform(rig.T_cam0_cam1)
    storage = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (
        ("M1", rig.cam0.K),
        ("D1", rig.cam0.distortion),
        ("M2", rig.cam1.K),
        ("D2", rig.cam1.distortion),
        ("R", T_cam1_cam0[:3, :3]),
        ("T", T_cam1_cam0[:3, 3]),
    ):
        storage.write(
            key, np.asarray(value).reshape(-1, 3) if key in ("M1", "M2", "R") else value.reshape(1, -1)
        )
    storage.write("image_width", 752)
    storage.write("image_height", 480)
    storage.release()  # fmt: skip
    read = read_opencv_yaml(tmp_path / "intrinsics.yml")
    np.testing.assert_allclose(read.T_cam0_cam1, rig.T_cam0_cam1, atol=1e-12)
    storage = cv2.FileStorage(str(tmp_path / "bad.yml"), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 752)
    storage.write("image_height", 480)
    storage.write("K1", rig.cam0.K)
    storage.release()
    with pytest.raises(DatasetFormatError, match="'K2' or 'M2'"):
        read_opencv_yaml(tmp_path / "bad.yml")
    with pytest.raises(DatasetFormatError, match="missing"):
        read_opencv_yaml(tmp_path / "none.yml")


def test_euroc_rig_and_kalibr_camchain_agree(shared_data, tmp_path):
    rig = read_euroc_rig(shared_data / "euroc-v101-micro")
    assert rig.baseline_m == pytest.approx(0.1101, abs=2e-4)
    chain = {}
    for name, camera in (("cam0", rig.cam0), ("cam1", rig.cam1)):
        chain[name] = {
            "camera_model": "pinhole",
            "intrinsics": [float(v) for v in (camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px)],
            "distortion_model": "radtan",
            "distortion_coeffs": camera.distortion.tolist(),
            "resolution": [camera.width_px, camera.height_px],
            "T_cam_imu": invert_transform(camera.T_body_cam).tolist(),
        }
    (tmp_path / "camchain-imucam.yaml").write_text(yaml.safe_dump(chain))
    assert_rigs_equal(read_kalibr_camchain(tmp_path / "camchain-imucam.yaml", rate_hz=20.0), rig, atol=1e-9)
    # Without the IMU: cam1 from T_cn_cnm1, body = FLU at cam0; the stereo extrinsics are kept.
    for name in ("cam0", "cam1"):
        del chain[name]["T_cam_imu"]
    chain["cam1"]["T_cn_cnm1"] = invert_transform(rig.T_cam0_cam1).tolist()
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    read = load_rig(tmp_path / "camchain.yaml")
    np.testing.assert_allclose(read.T_cam0_cam1, rig.T_cam0_cam1, atol=1e-12)
    del chain["cam1"]["T_cn_cnm1"]
    (tmp_path / "broken.yaml").write_text(yaml.safe_dump(chain))
    with pytest.raises(DatasetFormatError, match="T_cn_cnm1"):
        read_kalibr_camchain(tmp_path / "broken.yaml")


def test_kitti_rig_is_already_rectified(shared_data):
    rig = read_kitti_rig(shared_data / "kitti-seq1" / "calib.txt", 1226, 370)
    assert rig.baseline_m == pytest.approx(0.5372, abs=1e-3)
    assert is_rectified(rig)
    rectification = rectify_rig(rig)
    assert rectification.is_identity
    image = np.arange(370 * 1226, dtype=np.uint32).astype(np.uint8).reshape(370, 1226)
    left, right = rectification.rectify(image, image)
    assert left is image and right is image


@pytest.mark.parametrize("source", ["synthetic", "euroc"])
def test_rectification_puts_matches_on_one_row(source, shared_data):
    rig = raw_rig() if source == "synthetic" else read_euroc_rig(shared_data / "euroc-v101-micro")
    rectification = rectify_rig(rig)
    rect = rectification.rig
    assert is_rectified(rect)
    assert rect.baseline_m == pytest.approx(rig.baseline_m, rel=1e-9)
    rng = np.random.default_rng(0)
    points_cam0 = np.c_[rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(2, 10, 200)]
    pixels = []
    for camera in (rig.cam0, rig.cam1):
        T_cam_cam0 = invert_transform(camera.T_body_cam) @ rig.cam0.T_body_cam
        rvec = cv2.Rodrigues(T_cam_cam0[:3, :3])[0]
        pixels.append(cv2.projectPoints(points_cam0, rvec, T_cam_cam0[:3, 3], camera.K, camera.distortion)[0])
    P = np.hstack([rect.cam0.K, np.zeros((3, 1))])
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-10)
    left = cv2.undistortPoints(
        pixels[0], rig.cam0.K, rig.cam0.distortion, None, rectification.R_rect0_cam0, P, crit
    )
    right = cv2.undistortPoints(
        pixels[1], rig.cam1.K, rig.cam1.distortion, None, rectification.R_rect1_cam1, P, crit
    )
    np.testing.assert_allclose(left[:, 0, 1], right[:, 0, 1], atol=1e-3)
    # Disparity gives depth in the rectified cam0 frame: z = f B / d.
    points_rect = points_cam0 @ rectification.R_rect0_cam0.T
    disparity = left[:, 0, 0] - right[:, 0, 0]
    np.testing.assert_allclose(rect.cam0.fx_px * rect.baseline_m / disparity, points_rect[:, 2], rtol=1e-4)
    # The rectified cam0 frame sits on the body where the raw cam0 is, rotated by the rectification.
    np.testing.assert_allclose(rect.cam0.T_body_cam[:3, 3], rig.cam0.T_body_cam[:3, 3], atol=1e-12)
    maps = rectification.maps
    assert maps is not None and maps[0].shape == (rig.cam0.height_px, rig.cam0.width_px)


def test_load_rig_rejects_unknown_files(tmp_path):
    (tmp_path / "x.txt").write_text("hello\n")
    with pytest.raises(DatasetFormatError, match="unknown calibration format"):
        load_rig(tmp_path / "x.txt")

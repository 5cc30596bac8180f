"""EuRoC layout: lossless write -> read round trip, the real V1_01 / V1_02 samples, strict errors."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from mapping.calibration import PinholeCamera, StereoRig
from mapping.datasets import open_dataset
from mapping.datasets.base import DatasetFormatError
from mapping.datasets.euroc import EurocDataset, read_imu_noise
from mapping.datasets.euroc_writer import EurocWriter
from mapping.frames import R_FLU_OPTICAL, invert_transform, make_transform, rotation_from_rpy
from mapping.messages import GpsFix, ImuSample, NavState, StereoFrame

WIDTH, HEIGHT = 40, 30
NOISE = {
    "gyroscope_noise_density": 1.6968e-04,
    "gyroscope_random_walk": 1.9393e-05,
    "accelerometer_noise_density": 2.0e-3,
    "accelerometer_random_walk": 3.0e-3,
    "rate_hz": 200.0,
}


def _rig(rng: np.random.Generator) -> StereoRig:
    cameras = []
    for offset_m in (0.0, 0.1234567):
        R = R_FLU_OPTICAL @ rotation_from_rpy(*rng.normal(0.0, 0.02, 3))
        T_body_cam = make_transform(R, [0.1, 0.05 - offset_m, -0.02] + rng.normal(0.0, 1e-3, 3))
        cameras.append(
            PinholeCamera(
                WIDTH, HEIGHT, 31 + rng.random(), 30.5 + rng.random(), 19.7 + rng.random(), 14 + rng.random(),
                distortion=rng.normal(0.0, 1e-2, 5) * [1, 1, 1e-3, 1e-5, 1], T_body_cam=T_body_cam,
            )
        )  # fmt: skip
    return StereoRig(cameras[0], cameras[1], rate_hz=15.0)


@pytest.fixture()
def synthetic(tmp_path):
    """A small Sylvan recording written to disk, and the messages that went in."""
    rng = np.random.default_rng(7)
    rig = _rig(rng)
    frames = []
    for index in range(3):
        depth = rng.uniform(0.5, 80.0, (HEIGHT, WIDTH)).astype(np.float32)
        depth[0, index] = np.nan  # sky / no return
        segmentation = rng.integers(-1, 70_000, (HEIGHT, WIDTH), dtype=np.int32)  # > 16 bits on purpose
        colour = [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(2)]
        frames.append(StereoFrame(1_000_000_007 + index * 66_666_667, *colour, depth, segmentation))
    imu = [
        ImuSample(
            index * 5_000_000 + 3, rng.normal(0, 0.1, 3) * 10.0 ** rng.integers(-8, 2), rng.normal(0, 9.81, 3)
        )
        for index in range(60)
    ]
    gps = [
        GpsFix(
            index * 200_000_000, 47.0 + rng.random() * 1e-3, 8.5 + rng.random() * 1e-3, 412.0 + rng.random(),
            0.7 + rng.random(), 1.3 + rng.random(),
            velocity_enu_mps=rng.normal(0, 2, 3) if index % 2 else None, num_satellites=int(5 + index),
        )
        for index in range(4)
    ]  # fmt: skip
    truth = [
        NavState(
            index * 10_000_000,
            make_transform(rotation_from_rpy(*rng.uniform(-3, 3, 3)), rng.normal(0, 30, 3)),
            rng.normal(0, 3, 3),
            gyro_bias_radps=rng.normal(0, 1e-3, 3),
            accel_bias_mps2=rng.normal(0, 1e-2, 3),
        )
        for index in range(30)
    ]
    with EurocWriter(tmp_path / "rec", rig, NOISE, gps=True) as writer:
        for frame in frames:
            writer.write_frame(frame)
        for sample in imu:
            writer.write_imu(sample)
        for fix in gps:
            writer.write_gps(fix)
        for state in truth:
            writer.write_ground_truth(state)
    return tmp_path / "rec", rig, frames, imu, gps, truth


def test_round_trip_is_lossless(synthetic):
    root, rig, frames, imu, gps, truth = synthetic
    dataset = open_dataset(root)
    assert isinstance(dataset, EurocDataset)
    # Calibration: every number bit for bit.
    for written, read in ((rig.cam0, dataset.rig.cam0), (rig.cam1, dataset.rig.cam1)):
        assert (read.width_px, read.height_px) == (written.width_px, written.height_px)
        assert (read.fx_px, read.fy_px, read.cx_px, read.cy_px) == (
            written.fx_px, written.fy_px, written.cx_px, written.cy_px,
        )  # fmt: skip
        np.testing.assert_array_equal(read.distortion, written.distortion)
        np.testing.assert_array_equal(read.T_body_cam, written.T_body_cam)
    assert dataset.rig.rate_hz == rig.rate_hz
    assert dataset.imu_noise.as_dict() == NOISE
    assert dataset.gps_info["sensor_type"] == "gps"
    # Frames: images (RGB order kept), depth with NaN, 17-bit segmentation.
    assert len(dataset) == dataset.num_frames == len(frames)
    for written, read in zip(frames, dataset.stereo_frames(), strict=True):
        assert read.t_ns == written.t_ns
        for name in ("image_left", "image_right", "depth_left_m", "segmentation_left"):
            expected, actual = getattr(written, name), getattr(read, name)
            assert actual.dtype == expected.dtype and actual.shape == expected.shape, name
            np.testing.assert_array_equal(actual, expected, err_msg=name)
    for written, read in zip(imu, dataset.imu_samples(), strict=True):
        assert read.t_ns == written.t_ns
        np.testing.assert_array_equal(read.angular_velocity_body_radps, written.angular_velocity_body_radps)
        np.testing.assert_array_equal(read.specific_force_body_mps2, written.specific_force_body_mps2)
    for written, read in zip(gps, dataset.gps_fixes(), strict=True):
        for name in ("t_ns", "latitude_deg", "longitude_deg", "altitude_m", "horizontal_accuracy_m",
                     "vertical_accuracy_m", "num_satellites"):  # fmt: skip
            assert getattr(read, name) == getattr(written, name), name
        if written.velocity_enu_mps is None:
            assert read.velocity_enu_mps is None
        else:
            np.testing.assert_array_equal(read.velocity_enu_mps, written.velocity_enu_mps)
    read_truth = dataset.ground_truth()
    assert len(read_truth) == len(truth)
    for written, read in zip(truth, read_truth, strict=True):
        assert read.t_ns == written.t_ns
        np.testing.assert_array_equal(read.position_world_m, written.position_world_m)
        np.testing.assert_array_equal(read.velocity_world_mps, written.velocity_world_mps)
        np.testing.assert_array_equal(read.gyro_bias_radps, written.gyro_bias_radps)
        np.testing.assert_array_equal(read.accel_bias_mps2, written.accel_bias_mps2)
        # The rotation is stored as a quaternion (EuRoC format): equal to float precision.
        np.testing.assert_allclose(read.T_world_body, written.T_world_body, rtol=0, atol=1e-15)


def test_messages_are_merged_in_time_order(synthetic):
    root, _, frames, imu, gps, _ = synthetic
    messages = list(open_dataset(root / "mav0").messages())
    assert len(messages) == len(frames) + len(imu) + len(gps)
    times = [message.t_ns for message in messages]
    assert times == sorted(times)
    assert sum(isinstance(message, StereoFrame) for message in messages) == len(frames)


def test_writer_rejects_bad_input(synthetic, tmp_path):
    root, rig, frames, *_ = synthetic
    with pytest.raises(FileExistsError):
        EurocWriter(root, rig)
    with EurocWriter(tmp_path / "other", rig) as writer:
        writer.write_frame(frames[1])
        with pytest.raises(ValueError, match="not after"):
            writer.write_frame(frames[0])
        with pytest.raises(ValueError, match="no gps0"):
            writer.write_gps(GpsFix(0, 1.0, 2.0, 3.0))
        small = np.zeros((HEIGHT // 2, WIDTH // 2), np.uint8)
        with pytest.raises(ValueError, match="does not match the rig"):
            writer.write_frame(StereoFrame(frames[2].t_ns, small, small))


def test_malformed_files_name_file_and_line(synthetic):
    root, *_ = synthetic
    imu_csv = root / "mav0" / "imu0" / "data.csv"
    lines = imu_csv.read_text().splitlines()
    imu_csv.write_text(
        "\n".join(lines[:5] + [lines[5].rsplit(",", 2)[0]] + lines[6:]) + "\n"
    )  # truncated row
    with pytest.raises(DatasetFormatError, match=r"imu0/data\.csv:6: expected 7 columns, got 5"):
        list(open_dataset(root).imu_samples())

    cam_csv = root / "mav0" / "cam1" / "data.csv"
    cam_csv.write_text(cam_csv.read_text().replace("1000000007,", "10000x0007,", 1))
    with pytest.raises(DatasetFormatError, match=r"cam1/data\.csv:2: bad timestamp"):
        open_dataset(root)

    yaml_path = root / "mav0" / "cam0" / "sensor.yaml"
    yaml_path.write_text(yaml_path.read_text().replace("resolution: [", "resolution: [[", 1))
    with pytest.raises(DatasetFormatError, match=r"cam0/sensor\.yaml:\d+: YAML error"):
        EurocDataset(root)

    shutil.rmtree(root / "mav0" / "cam1")
    yaml_path.write_text(yaml_path.read_text().replace("resolution: [[", "resolution: [", 1))
    with pytest.raises(DatasetFormatError, match=r"cam1: camera folder is missing"):
        EurocDataset(root)


def test_open_dataset_rejects_unknown_layout(tmp_path):
    with pytest.raises(DatasetFormatError, match=str(tmp_path) + ".*unknown dataset layout"):
        open_dataset(tmp_path)
    with pytest.raises(DatasetFormatError, match="missing"):
        open_dataset(tmp_path / "nowhere")


def test_imu_noise_names_missing_key():
    with pytest.raises(DatasetFormatError, match="gyroscope_random_walk"):
        read_imu_noise({"gyroscope_noise_density": 1.0})


# ------------------------------------------------------------------------------------------- real data
def median_row_offset_px(left: np.ndarray, right: np.ndarray) -> tuple[float, float, int]:
    """(median |dy|, median disparity x_left - x_right, number of matches) of cross-checked ORB matches."""
    orb = cv2.ORB_create(nfeatures=1500)
    kp_left, des_left = orb.detectAndCompute(left, None)
    kp_right, des_right = orb.detectAndCompute(right, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des_left, des_right)
    matches = [m for m in matches if m.distance < 40]
    xy_left = np.array([kp_left[m.queryIdx].pt for m in matches])
    xy_right = np.array([kp_right[m.trainIdx].pt for m in matches])
    dy = np.abs(xy_left[:, 1] - xy_right[:, 1])
    return float(np.median(dy)), float(np.median(xy_left[:, 0] - xy_right[:, 0])), len(matches)


@pytest.fixture(scope="module")
def v101(shared_data):
    folder = shared_data / "euroc-v101-micro"
    return open_dataset(folder, ground_truth_tum=folder / "V101_groundtruth_tum_20hz.txt")


@pytest.mark.data
def test_v101_calibration_and_counts(v101):
    assert len(v101) == 8
    cam0 = v101.rig.cam0
    assert (cam0.width_px, cam0.height_px) == (752, 480)
    assert (cam0.fx_px, cam0.fy_px, cam0.cx_px, cam0.cy_px) == (458.654, 457.296, 367.215, 248.375)
    np.testing.assert_array_equal(cam0.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert v101.rig.rate_hz == 20.0
    assert v101.rig.baseline_m == pytest.approx(0.1101, abs=2e-4)
    # T_BS maps camera to body: cam1 lies to the right (+x optical) of cam0.
    assert v101.rig.T_cam0_cam1[0, 3] == pytest.approx(0.1101, abs=1e-3)
    assert v101.imu_noise.gyroscope_noise_density == 1.6968e-04
    assert v101.imu_noise.rate_hz == 200.0
    frame = next(v101.stereo_frames())
    assert frame.image_left.shape == (480, 752) and frame.image_left.dtype == np.uint8
    assert frame.t_ns == 1403715273262142976


@pytest.mark.data
def test_v101_imu_is_gravity_at_rest(v101):
    t_ns, gyro, accel = v101.imu_arrays()
    assert t_ns.shape == (29120,) and np.all(np.diff(t_ns) > 0)
    first_2s = t_ns < t_ns[0] + 2_000_000_000
    assert np.linalg.norm(accel[first_2s], axis=1).mean() == pytest.approx(9.81, abs=0.02)
    assert np.abs(gyro[first_2s].mean(axis=0)).max() < 0.1  # hovering / standing: small rates


@pytest.mark.data
def test_v101_rectification_aligns_rows(v101):
    rig = v101.rig
    size = (rig.cam0.width_px, rig.cam0.height_px)
    T_cam1_cam0 = invert_transform(rig.T_cam0_cam1)  # OpenCV wants x1 = R x0 + T
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        rig.cam0.K, rig.cam0.distortion, rig.cam1.K, rig.cam1.distortion, size,
        T_cam1_cam0[:3, :3], T_cam1_cam0[:3, 3].reshape(3, 1), alpha=0,
    )  # fmt: skip
    frame = v101.read_frame(0)
    rectified = []
    for camera, R, P, image in ((rig.cam0, R1, P1, frame.image_left), (rig.cam1, R2, P2, frame.image_right)):
        map_x, map_y = cv2.initUndistortRectifyMap(camera.K, camera.distortion, R, P, size, cv2.CV_32FC1)
        rectified.append(cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR))
    median_dy, median_disparity, count = median_row_offset_px(*rectified)
    assert count > 100
    assert median_dy < 1.0
    assert median_disparity > 5.0  # the left view sees points further right: baseline sign is right


@pytest.mark.data
def test_v101_tum_ground_truth(v101):
    truth = v101.ground_truth()
    assert len(truth) == 2895
    assert abs(truth[0].t_ns - v101.frame_times_ns[0]) < 10_000  # TUM keeps 10 us
    np.testing.assert_allclose(truth[0].position_world_m, [0.878895, 2.183400, 0.948427])
    assert np.all(np.isnan(truth[0].velocity_world_mps))  # unknown in TUM files


@pytest.mark.data
def test_v102_ground_truth_state(shared_data):
    dataset = open_dataset(shared_data / "euroc-v102-imu-gt" / "mav0")
    assert dataset.rig is None and len(dataset) == 0
    truth = dataset.ground_truth()
    assert len(truth) == 3340
    first = truth[0]
    assert first.t_ns == 1403715524922140000
    np.testing.assert_allclose(first.position_world_m, [0.515292, 1.996597, 0.971028])
    np.testing.assert_allclose(first.velocity_world_mps, [-0.006748, -0.01478, -0.00455])
    np.testing.assert_allclose(first.gyro_bias_radps, [-0.002153, 0.020744, 0.075806])
    np.testing.assert_allclose(first.accel_bias_mps2, [-0.013337, 0.103464, 0.093086])
    # Position differences agree with the recorded velocity (finite differences over the GT).
    t_s = np.array([state.t_ns for state in truth]) * 1e-9
    positions = np.array([state.position_world_m for state in truth])
    velocity = np.array([state.velocity_world_mps for state in truth])
    finite_difference = np.gradient(positions, t_s, axis=0)
    assert np.median(np.linalg.norm(finite_difference - velocity, axis=1)) < 0.05
    assert len(list(dataset.imu_samples())) == 7999


def test_sensor_extrinsics_move_imu_and_ground_truth_into_the_body(synthetic):
    root, _, _, imu, _, truth = synthetic
    mav0 = root / "mav0"
    identity = "data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]"
    # IMU mounted rotated 90 degrees about z: body = R_BS @ sensor.
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    imu_yaml.write_text(
        imu_yaml.read_text().replace(identity, "data: [0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]")
    )
    # Ground-truth marker 1 m above the body origin: T_world_body = T_world_marker @ inv(T_body_marker).
    gt_yaml = mav0 / "state_groundtruth_estimate0" / "sensor.yaml"
    gt_yaml.write_text(
        gt_yaml.read_text().replace(identity, "data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 1, 0, 0, 0, 1]")
    )
    dataset = EurocDataset(root)
    sample = next(dataset.imu_samples())
    x, y, z = imu[0].specific_force_body_mps2
    np.testing.assert_allclose(sample.specific_force_body_mps2, [-y, x, z], atol=1e-12)
    state = dataset.ground_truth()[3]
    expected = truth[3].T_world_body[:3, 3] - truth[3].T_world_body[:3, 2]  # minus the body z axis
    np.testing.assert_allclose(state.position_world_m, expected, atol=1e-12)


def test_png_depth_and_segmentation_are_read(synthetic):
    root, _, frames, *_ = synthetic
    t_ns = frames[0].t_ns
    cam0 = root / "mav0" / "cam0"
    (cam0 / "depth" / f"{t_ns}.npy").unlink()
    (cam0 / "segmentation" / f"{t_ns}.npy").unlink()
    depth_mm = np.arange(HEIGHT * WIDTH, dtype=np.uint16).reshape(HEIGHT, WIDTH) * 7
    cv2.imwrite(str(cam0 / "depth" / f"{t_ns}.png"), depth_mm)
    cv2.imwrite(str(cam0 / "segmentation" / f"{t_ns}.png"), depth_mm)
    frame = EurocDataset(root).read_frame(0)
    assert frame.depth_left_m.dtype == np.float32 and np.isnan(frame.depth_left_m[0, 0])
    np.testing.assert_allclose(frame.depth_left_m.ravel()[1:], depth_mm.ravel()[1:] / 1000.0, rtol=1e-6)
    assert frame.segmentation_left.dtype == np.int32
    np.testing.assert_array_equal(frame.segmentation_left, depth_mm)

"""KITTI odometry reader: the real seq1 sample, Sylvan frame conversion, strict calib/poses parsing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.datasets import KittiOdometry, open_dataset
from mapping.datasets.base import DatasetFormatError
from mapping.datasets.kitti import T_BODY_CAM0, read_calib
from mapping.frames import R_FLU_OPTICAL, invert_transform
from tests.mapping.test_euroc import median_row_offset_px

P0_LINE = "7.070912e+02 0 6.018873e+02 0 0 7.070912e+02 1.831104e+02 0 0 0 1 0"
P1_LINE = "7.070912e+02 0 6.018873e+02 -3.798145e+02 0 7.070912e+02 1.831104e+02 0 0 0 1 0"


def _write_sequence(folder, calib_text, frames=3, folders=("image_0", "image_1"), poses=None, times=None):
    folder.mkdir()
    (folder / "calib.txt").write_text(calib_text)
    for name in folders:
        (folder / name).mkdir()
        for index in range(frames):
            cv2.imwrite(str(folder / name / f"{index:06d}.png"), np.full((8, 12), index * 10, np.uint8))
    if poses is not None:
        (folder / "poses.txt").write_text(poses)
    if times is not None:
        (folder / "times.txt").write_text(times)
    return folder


def test_synthetic_sequence_frames_and_body_convention(tmp_path):
    # Drive 1 m forward per frame along KITTI's z (camera forward) and 0.1 m down along its y.
    poses = "".join(f"1 0 0 0 0 1 0 {0.1 * i} 0 0 1 {1.0 * i}\n" for i in range(3))
    folder = _write_sequence(tmp_path / "seq", f"P0: {P0_LINE}\nP1: {P1_LINE}\nTr: {P0_LINE}\n", poses=poses,
                             times="0.0\n0.103\n0.2\n")  # fmt: skip
    dataset = open_dataset(folder)
    assert isinstance(dataset, KittiOdometry)
    assert set(dataset.calib) == {"P0", "P1", "Tr"}
    assert dataset.frame_times_ns == [0, 103_000_000, 200_000_000]
    frames = list(dataset.stereo_frames())
    assert [frame.image_left[0, 0] for frame in frames] == [0, 10, 20]
    assert frames[0].image_left.shape == (8, 12) and frames[0].image_left.dtype == np.uint8
    truth = dataset.ground_truth()
    np.testing.assert_allclose(truth[0].T_world_body, np.eye(4), atol=1e-12)
    # FLU: forward is +x, down (KITTI +y) is -z.
    np.testing.assert_allclose(truth[2].position_world_m, [2.0, 0.0, -0.2], atol=1e-12)
    np.testing.assert_allclose(truth[2].T_world_body[:3, :3], np.eye(3), atol=1e-12)
    raw = dataset.poses_T_world_cam0()
    np.testing.assert_allclose(raw[2][:3, 3], [0.0, 0.2, 2.0])


def test_default_rate_is_10_hz(tmp_path):
    folder = _write_sequence(tmp_path / "seq", f"{P0_LINE}\n{P1_LINE}\n", folders=("image_l", "image_r"))
    dataset = KittiOdometry(folder)
    assert dataset.frame_times_ns == [0, 100_000_000, 200_000_000]
    assert dataset.rig.rate_hz == 10.0
    assert dataset.ground_truth() == []


def test_bad_calib_line_names_file_and_line(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(f"P0: {P0_LINE}\nP1: {P1_LINE.rsplit(' ', 1)[0]}\n")
    with pytest.raises(DatasetFormatError, match=r"calib\.txt:2: expected 12 numbers, got 11"):
        read_calib(path)
    path.write_text(f"P0: {P0_LINE}\nP1: {P1_LINE.replace('0 1 0', '0 one 0')}\n")
    with pytest.raises(DatasetFormatError, match=r"calib\.txt:2: bad number 'one'"):
        read_calib(path)
    path.write_text(f"P0: {P0_LINE}\n")
    with pytest.raises(DatasetFormatError, match=r"calib\.txt: missing P1"):
        read_calib(path)


def test_missing_folder_and_bad_poses(tmp_path):
    folder = _write_sequence(tmp_path / "seq", f"{P0_LINE}\n{P1_LINE}\n", folders=("image_0",))
    with pytest.raises(DatasetFormatError, match=r"seq: no image folder \(image_1 or image_r\)"):
        KittiOdometry(folder)
    folder = _write_sequence(tmp_path / "seq2", f"{P0_LINE}\n{P1_LINE}\n", poses="1 0 0 0\n")
    with pytest.raises(DatasetFormatError, match=r"poses\.txt:1: expected 12 numbers"):
        KittiOdometry(folder).ground_truth()


# ------------------------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def seq1(shared_data):
    return open_dataset(shared_data / "kitti-seq1")


@pytest.mark.data
def test_seq1_calibration(seq1):
    assert len(seq1) == 51
    cam0, cam1 = seq1.rig.cam0, seq1.rig.cam1
    assert (cam0.width_px, cam0.height_px) == (1226, 370)
    assert (cam0.fx_px, cam0.fy_px, cam0.cx_px, cam0.cy_px) == (707.0912, 707.0912, 601.8873, 183.1104)
    assert np.all(cam0.distortion == 0.0) and np.all(cam1.distortion == 0.0)
    assert seq1.rig.baseline_m == pytest.approx(0.5372, abs=1e-4)
    np.testing.assert_allclose(seq1.rig.T_cam0_cam1[:3, 3], [seq1.rig.baseline_m, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(cam0.T_body_cam[:3, :3], R_FLU_OPTICAL)
    frame = seq1.read_frame(50)
    assert frame.image_left.shape == (370, 1226) and frame.image_left.dtype == np.uint8
    assert frame.t_ns == 50 * 100_000_000


@pytest.mark.data
def test_seq1_ground_truth_is_forward_in_flu(seq1):
    raw = seq1.poses_T_world_cam0()
    assert len(raw) == 51
    np.testing.assert_allclose(raw[0], np.eye(4), atol=1e-9)
    truth = seq1.ground_truth()
    np.testing.assert_allclose(truth[0].T_world_body, np.eye(4), atol=1e-9)
    positions = np.array([state.position_world_m for state in truth])
    length_m = np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()
    assert length_m == pytest.approx(60.0, abs=5.0)
    end = positions[-1]
    assert end[0] > 55.0 and abs(end[0]) > 10.0 * max(abs(end[1]), abs(end[2]))
    # Consistency with the raw poses: the same motion seen through T_body_cam0.
    np.testing.assert_allclose(
        truth[-1].T_world_body, T_BODY_CAM0 @ raw[-1] @ invert_transform(T_BODY_CAM0), atol=1e-6
    )


@pytest.mark.data
def test_seq1_rows_are_aligned(seq1):
    frame = seq1.read_frame(0)
    median_dy, median_disparity, count = median_row_offset_px(frame.image_left, frame.image_right)
    assert count > 100
    assert median_dy < 1.0
    assert median_disparity > 1.0

"""Chessboard stereo calibration on the real OpenCV sample pairs."""

from __future__ import annotations

import argparse
import shutil

import numpy as np
import pytest

from mapping import stereo_calibration
from mapping.calibration_io import read_opencv_yaml

pytestmark = pytest.mark.data


def test_calibration_of_the_opencv_pairs(shared_data, tmp_path):
    result = stereo_calibration.run(shared_data / "opencv-stereo-calib", tmp_path / "rig.yaml")
    assert len(result.pairs_used) == 13 and result.pairs_rejected == []
    assert result.rms_px < 1.0
    median, p99, _ = result.rectified_row_error_px
    assert median < 0.2
    assert p99 < 1.0
    assert result.rows_within_1px >= 0.99
    # cam1 sits to the right of cam0 (+x in cam0's optical frame), about 3.3 squares away.
    assert result.rig.T_cam0_cam1[0, 3] > 0.0
    assert result.rig.baseline_m / 0.025 == pytest.approx(3.3, abs=0.3)
    read = read_opencv_yaml(tmp_path / "rig.yaml")
    np.testing.assert_allclose(read.T_cam0_cam1, result.rig.T_cam0_cam1, atol=1e-12)
    np.testing.assert_allclose(read.cam1.K, result.rig.cam1.K)


def test_too_few_pairs_and_missing_folder(shared_data, tmp_path):
    for name in ("left01.jpg", "right01.jpg", "left02.jpg", "right02.jpg"):
        shutil.copy(shared_data / "opencv-stereo-calib" / name, tmp_path / name)
    with pytest.raises(ValueError, match="only 2 pairs"):
        stereo_calibration.run(tmp_path)
    with pytest.raises(FileNotFoundError):
        stereo_calibration.run(tmp_path / "absent")


def test_subcommand_parses_its_arguments(tmp_path):
    parser = argparse.ArgumentParser()
    stereo_calibration.add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["calibrate", str(tmp_path), "--board", "7x5", "--square-m", "0.03"])
    assert args.board == (7, 5) and args.square_m == 0.03 and args.func is not None
    with pytest.raises(SystemExit):
        parser.parse_args(["calibrate", str(tmp_path), "--board", "seven"])

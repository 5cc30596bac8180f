"""``sylvan replay``: the TUM file it writes reproduces the VO trajectory and its accuracy."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mapping import replay
from mapping.datasets import DatasetFormatError, open_dataset, read_tum
from mapping.evaluation import end_point_drift_percent, evaluate

pytestmark = pytest.mark.data


def test_replay_kitti_writes_one_row_per_frame(shared_data, tmp_path):
    output = tmp_path / "kitti.txt"
    summary = replay.run(shared_data / "kitti-seq1", output, use_imu=False, progress=False)
    dataset = open_dataset(shared_data / "kitti-seq1")
    written = read_tum(output)
    assert summary.frames == len(written) == dataset.num_frames
    np.testing.assert_array_equal(written.t_ns, dataset.frame_times_ns)
    assert summary.status_counts["ok"] == dataset.num_frames
    # The file alone reproduces the accuracy (body frame, world = first body pose, as KITTI's ground truth).
    result = evaluate(written.to_nav_states(), dataset.ground_truth())
    assert result.drift_percent == pytest.approx(
        end_point_drift_percent(summary.states, dataset.ground_truth())
    )
    assert result.drift_percent < 1.0
    np.testing.assert_allclose(written.positions_xyz[0], 0.0, atol=1e-9)
    assert written.positions_xyz[-1, 0] > 55.0  # body FLU: the car drives along +x


def test_replay_euroc_and_bad_input(shared_data, tmp_path):
    summary = replay.run(shared_data / "euroc-v101-micro", tmp_path / "euroc.txt", progress=False)
    assert summary.frames == 8
    assert np.max(np.abs(read_tum(tmp_path / "euroc.txt").positions_xyz)) < 0.01
    with pytest.raises(NotImplementedError):
        replay.run(shared_data / "euroc-v101-micro", tmp_path / "x.txt", use_imu=True)
    with pytest.raises(DatasetFormatError):
        replay.run(tmp_path, tmp_path / "x.txt")


def test_subcommand_flags():
    parser = argparse.ArgumentParser()
    replay.add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["replay", "data/kitti", "--output", "out.txt"])
    assert str(args.output) == "out.txt" and args.imu is False and args.func is not None
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", "data/kitti"])  # --output is required

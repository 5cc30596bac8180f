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
    # Fused with the real IMU: the MAV hovers (~2 mm of true motion) over these frames.
    fused = replay.run(shared_data / "euroc-v101-micro", tmp_path / "x.txt", use_imu=True, progress=False)
    assert fused.frames >= 7 and fused.status_counts["lost"] == 0
    hover = read_tum(tmp_path / "x.txt").positions_xyz
    assert np.max(np.linalg.norm(hover - hover[0], axis=1)) < 0.1
    with pytest.raises(DatasetFormatError):
        replay.run(tmp_path, tmp_path / "x.txt")


def test_subcommand_flags():
    parser = argparse.ArgumentParser()
    replay.add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["replay", "data/kitti", "--output", "out.txt"])
    assert str(args.output) == "out.txt" and args.imu is False and args.func is not None
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", "data/kitti"])  # --output is required


@pytest.mark.sim
def test_replay_with_imu_fuses_a_simulated_recording(tmp_path):
    """`replay --imu` runs the visual-inertial estimator over a recorded sim flight (EuRoC layout + gps0)."""
    import numpy as np

    from mapping.messages import VelocitySetpoint
    from sim.recorder import Recorder
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario(seed=3)
    scenario = scenario.model_copy(
        update={"camera": scenario.camera.model_copy(update={"width_px": 320, "height_px": 240})}
    )
    with Simulator(scenario) as simulator, Recorder(simulator, tmp_path / "run") as recorder:
        for seconds, velocity in ((2.0, [0.0, 0.0, 0.0]), (2.0, [0.0, 0.0, 1.5]), (4.0, [2.0, 0.5, 0.0])):
            simulator.set_setpoint(VelocitySetpoint(np.array(velocity)))
            for _ in range(round(seconds / simulator.dt_s)):
                recorder.write_ground_truth()
                recorder.write(simulator.step())
    summary = replay.run(tmp_path / "run", tmp_path / "vio.txt", use_imu=True, progress=False)
    # One state per stereo frame once the IMU has started (the frame at t = 0 comes before any IMU sample).
    assert summary.estimator == "vio+gps" and summary.frames >= 79
    assert summary.status_counts["lost"] == 0
    truth = open_dataset(tmp_path / "run").ground_truth()
    result = evaluate(read_tum(tmp_path / "vio.txt").to_nav_states(), truth)
    assert result.matched == summary.frames
    assert result.ate_se3.translation_m.rmse < 0.5  # over ~10 m flown, GPS sigma 1 m


def test_replay_with_imu_needs_imu_data(shared_data):
    with pytest.raises(ValueError, match="--imu needs"):
        replay.run(shared_data / "kitti-seq1", "/dev/null", use_imu=True, progress=False)


def test_vio_on_the_real_mh01_clip_that_starts_in_motion_beats_vo_alone(shared_data, tmp_path):
    """EuRoC MH_01 is swung by hand from its first frame: no static period to take gravity and biases from.

    The estimate is VO alone until the visual-inertial alignment of the first 1.5 s is accepted, then the
    IMU helps (the issue's figure, VIO ATE <= 0.8 x VO's on the same frames, is the bench's to report).
    """
    folder = shared_data / "euroc-mh01-7s"
    summary = replay.run(folder, tmp_path / "vio.txt", use_imu=True, progress=False)
    replay.run(folder, tmp_path / "vo.txt", use_imu=False, progress=False)
    truth = open_dataset(folder, ground_truth_tum=folder / "groundtruth_tum.txt").ground_truth()
    result = evaluate(read_tum(tmp_path / "vio.txt").to_nav_states(), truth)
    vo = evaluate(read_tum(tmp_path / "vo.txt").to_nav_states(), truth)
    assert result.matched == summary.frames == 150
    assert result.ate_se3.translation_m.rmse < 0.0035  # 3.2 mm measured; ORB-SLAM3 stereo-inertial 3.3
    assert result.ate_se3.translation_m.rmse < vo.ate_se3.translation_m.rmse

"""The smoother's moving start on the real MH_01 clip: VO alone, then the graph from the alignment.

And the bad input of the issue: a rig whose camera-IMU rotation is wrong is refused by the alignment, with
the reason logged, and the estimate stays vision-only instead of jumping.
"""

from __future__ import annotations

import copy
import logging

import gtsam
import numpy as np
import pytest

from mapping.datasets import open_dataset
from mapping.estimator import Estimator, EstimatorConfig
from mapping.evaluation import evaluate
from mapping.messages import NavStatus, StereoFrame
from mapping.smoother import SmootherConfig

pytestmark = pytest.mark.data


def _run(dataset, rig, **smoother):
    config = EstimatorConfig(use_gps=False, smoother=SmootherConfig(**smoother))
    estimator = Estimator(rig, dataset.imu_noise, config=config)
    states = [s for s in (estimator.process(m) for m in dataset.messages()) if s is not None]
    return estimator.smoother, states


def _largest_jump_m(states, truth) -> float:
    """Largest frame-to-frame step of the estimate beyond the true step, metres (consecutive frames only)."""
    truth_t = np.array([s.t_ns for s in truth])
    true_positions = np.array(
        [truth[int(np.argmin(np.abs(truth_t - s.t_ns)))].position_world_m for s in states]
    )
    steps = np.linalg.norm(np.diff([s.position_world_m for s in states], axis=0), axis=1)
    true_steps = np.linalg.norm(np.diff(true_positions, axis=0), axis=1)
    consecutive = np.diff([s.t_ns for s in states]) < 75_000_000  # 20 Hz frames, not across dropped ones
    return float(np.max((steps - true_steps)[consecutive]))


@pytest.fixture(scope="module")
def mh01(shared_data):
    folder = shared_data / "euroc-mh01-7s"
    return open_dataset(folder, ground_truth_tum=folder / "groundtruth_tum.txt")


def test_moving_start_aligns_then_fuses_without_a_jump(mh01):
    smoother, states = _run(mh01, mh01.rig)
    truth = mh01.ground_truth()
    assert smoother.counters.alignments == 1 and smoother.counters.alignment_refusals == 0
    alignment = smoother.alignment
    assert alignment.accepted and abs(alignment.scale - 1.0) < 0.05
    # VO alone for the alignment window (~1.5 s at 20 Hz), fused after.
    assert 25 <= smoother.counters.vision_only_frames <= 40
    assert all(s.status is NavStatus.DEGRADED for s in states[:25])
    # Meanwhile the gyro bias comes from the rotations alone (it seeds the front end's gyro prior).
    np.testing.assert_allclose(states[20].gyro_bias_radps, alignment.gyro_bias_radps, atol=3e-3)
    assert abs(states[20].gyro_bias_radps[2]) > 0.07
    assert sum(s.status is NavStatus.OK for s in states) >= 100
    result = evaluate(states, truth)
    assert result.matched == 150 and result.ate_se3.translation_m.rmse < 0.0035
    assert _largest_jump_m(states, truth) < 0.003
    # The world is the one the vision-only output was given in; gravity is expressed in it.
    assert np.linalg.norm(smoother.params.n_gravity) == pytest.approx(9.81, abs=1e-6)


def test_wrong_camera_imu_rotation_is_refused_and_stays_vision_only(mh01, caplog):
    rig = copy.deepcopy(mh01.rig)
    R_wrong = gtsam.Rot3.Expmap(np.radians([0.0, 5.0, 0.0])).matrix()
    for camera in (rig.cam0, rig.cam1):  # the stereo pair is intact; its rotation on the body is 5 deg off
        camera.T_body_cam = camera.T_body_cam.copy()
        camera.T_body_cam[:3, :3] = R_wrong @ camera.T_body_cam[:3, :3]
    with caplog.at_level(logging.WARNING):
        smoother, states = _run(mh01, rig, alignment_max_attempts=3)
    assert smoother.counters.alignments == 0 and not smoother.initialised
    assert smoother.counters.alignment_refusals == 3
    refusals = [r.message for r in caplog.records if "alignment refused" in r.message]
    assert len(refusals) == 3 and all("rotation disagrees" in message for message in refusals)
    assert "stays vision-only" in refusals[-1]
    assert all(s.status is NavStatus.DEGRADED for s in states)
    # Vision alone, never a jump: as good as VO (the body's trajectory through a wrong lever is off a little).
    truth = mh01.ground_truth()
    assert evaluate(states, truth).ate_se3.translation_m.rmse < 0.006
    assert _largest_jump_m(states, truth) < 0.003


def test_frames_dropped_in_the_window_make_the_alignment_wait(mh01, caplog):
    """A frame rate that drops (0.6 s of frames lost in the first window): no alignment across the gap."""
    dropped = set(mh01.frame_times_ns[10:22])
    config = EstimatorConfig(use_gps=False)
    estimator = Estimator(mh01.rig, mh01.imu_noise, config=config)
    with caplog.at_level(logging.INFO, logger="mapping.vision_start"):
        messages = (m for m in mh01.messages() if not (isinstance(m, StereoFrame) and m.t_ns in dropped))
        states = [s for s in (estimator.process(m) for m in messages) if s is not None]
    smoother = estimator.smoother
    assert any("gap between frames" in record.message for record in caplog.records)
    assert smoother.counters.alignments == 1 and smoother.counters.alignment_refusals == 0
    assert smoother.alignment.t_ns[0] > max(dropped)  # from a whole window after the gap
    truth = mh01.ground_truth()
    assert len(states) == 150 - len(dropped)
    assert evaluate(states, truth).ate_se3.translation_m.rmse < 0.006  # 5.1 mm (VO alone 5.6 mm)
    # The graph replays its window, so where the fused estimate takes over it may correct VO's by a few mm.
    assert _largest_jump_m(states, truth) < 0.005

"""Validation and ordering of the message types."""

import numpy as np
import pytest

from mapping.messages import GpsFix, ImuSample, NavState, NavStatus, StereoFrame, merge_by_time


def test_imu_sample_shapes_and_finiteness():
    sample = ImuSample(5, [0.0, 0.1, 0.2], [0.0, 0.0, 9.81])
    assert sample.is_finite()
    assert sample.specific_force_body_mps2.dtype == np.float64
    assert not ImuSample(6, [np.nan, 0, 0], [0, 0, 9.81]).is_finite()
    with pytest.raises(ValueError, match="specific_force_body_mps2"):
        ImuSample(5, [0.0, 0.1, 0.2], [0.0, 9.81])
    with pytest.raises(ValueError, match="t_ns"):
        ImuSample(0.5, [0, 0, 0], [0, 0, 0])


def test_stereo_frame_checks_shapes():
    image = np.zeros((4, 6), np.uint8)
    frame = StereoFrame(0, image, image, depth_left_m=np.ones((4, 6), np.float32))
    assert frame.depth_left_m.shape == (4, 6)
    with pytest.raises(ValueError, match="differ in shape"):
        StereoFrame(0, image, np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="segmentation_left"):
        StereoFrame(0, image, image, segmentation_left=np.zeros((3, 6), np.int32))


def test_gps_fix_validity():
    assert GpsFix(0, 46.5, 7.9, 1200.0).is_finite()
    assert not GpsFix(0, 146.5, 7.9, 1200.0).is_finite()
    assert not GpsFix(0, np.nan, 7.9, 1200.0).is_finite()
    with pytest.raises(ValueError, match="accuracy"):
        GpsFix(0, 46.5, 7.9, 1200.0, horizontal_accuracy_m=0.0)


def test_nav_state_validation():
    state = NavState(0, np.eye(4), [1.0, 0.0, 0.0])
    assert state.status is NavStatus.OK
    np.testing.assert_array_equal(state.position_world_m, np.zeros(3))
    with pytest.raises(ValueError, match="covariance"):
        NavState(0, np.eye(4), [0, 0, 0], covariance=np.eye(6))
    with pytest.raises(ValueError, match="T_world_body"):
        NavState(0, np.eye(3), [0, 0, 0])


def test_merge_by_time_orders_streams():
    imu = [ImuSample(t, [0, 0, 0], [0, 0, 9.8]) for t in range(0, 100, 5)]
    gps = [GpsFix(t, 46.5, 7.9, 1200.0) for t in range(0, 100, 20)]
    merged = list(merge_by_time(imu, gps))
    assert len(merged) == len(imu) + len(gps)
    times = [m.t_ns for m in merged]
    assert times == sorted(times)

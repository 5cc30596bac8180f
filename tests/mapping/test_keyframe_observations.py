"""The front end hands each keyframe's stereo observations to a back end that keeps its own landmarks."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.datasets import open_dataset
from mapping.odometry import StereoOdometry

pytestmark = pytest.mark.data


def test_keyframes_carry_their_landmarks_in_the_rectified_pair(shared_data):
    dataset = open_dataset(shared_data / "euroc-mh01-7s")
    odometry = StereoOdometry(dataset.rig)
    K, baseline_m = odometry.rig.cam0.K, odometry.rig.baseline_m
    seen: set[int] = set()
    keyframes = 0
    for index in range(30):
        result = odometry.process(dataset.read_frame(index))
        observations = result.keyframe_observations
        if not result.is_keyframe:
            assert observations is None
            continue
        keyframes += 1
        ids, px = observations.landmark_ids, observations.observations_px
        assert ids.shape == (px.shape[0],) and px.shape[1] == 3 and len(set(ids.tolist())) == ids.size
        stereo = np.isfinite(px[:, 1])
        assert stereo.mean() > 0.5
        disparity = px[stereo, 0] - px[stereo, 1]
        # Rectified pair: positive disparity, depths of a machine hall (metres, not millimetres or km).
        assert np.all(disparity > 0.0)
        depth_m = K[0, 0] * baseline_m / disparity
        assert 0.3 < np.median(depth_m) < 20.0
        if index > 0:
            # A later keyframe keeps landmarks of the earlier ones under the same ids.
            assert np.isin(ids, list(seen)).sum() > 20
        seen.update(ids.tolist())
    assert keyframes >= 2

"""TUM trajectory files: exact times, round trip, strict errors, the real EuRoC V1_01 ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.datasets import TumTrajectory, read_tum, read_tum_states, write_tum
from mapping.datasets.base import DatasetFormatError, ns_to_seconds_text, seconds_text_to_ns
from mapping.frames import make_transform, rotation_from_rpy
from mapping.messages import NavState


def test_seconds_text_is_converted_exactly():
    assert seconds_text_to_ns("1403715273.26214", "f", 1) == 1403715273262140000
    assert seconds_text_to_ns("1403715273.262142976", "f", 1) == 1403715273262142976
    assert seconds_text_to_ns("1e-9", "f", 1) == 1
    assert ns_to_seconds_text(1403715273262142976) == "1403715273.262142976"
    assert ns_to_seconds_text(-5) == "-0.000000005"
    for t_ns in (0, 1, 999_999_999, 1403715273262142976, -1_500_000_000):
        assert seconds_text_to_ns(ns_to_seconds_text(t_ns), "f", 1) == t_ns


def test_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    states = [
        NavState(
            1403715273262142976 + index * 50_000_001,
            make_transform(rotation_from_rpy(*rng.uniform(-3, 3, 3)), rng.normal(0, 20, 3)),
            np.zeros(3),
        )
        for index in range(20)
    ]
    path = tmp_path / "out" / "traj.txt"
    write_tum(path, states)
    trajectory = read_tum(path)
    assert len(trajectory) == 20
    np.testing.assert_array_equal(trajectory.t_ns, [state.t_ns for state in states])
    np.testing.assert_array_equal(trajectory.positions_xyz, [state.position_world_m for state in states])
    np.testing.assert_allclose(np.linalg.norm(trajectory.orientations_q_xyzw, axis=1), 1.0, atol=1e-15)
    for written, read in zip(states, read_tum_states(path), strict=True):
        np.testing.assert_allclose(read.T_world_body, written.T_world_body, rtol=0, atol=1e-15)
        assert np.all(np.isnan(read.velocity_world_mps))
    # Writing the arrays again gives the same file: quaternions round-trip exactly as text.
    again = tmp_path / "again.txt"
    write_tum(again, trajectory)
    assert again.read_text() == path.read_text()


def test_known_quaternion_order(tmp_path):
    path = tmp_path / "t.txt"
    # 90 degrees about z, w-last: (0, 0, sin 45, cos 45).
    path.write_text("# comment\n\n1.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n")
    (state,) = read_tum_states(path)
    assert state.t_ns == 1_500_000_000
    np.testing.assert_allclose(state.T_world_body[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(state.position_world_m, [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    ("bad_line", "message"),
    [
        ("2.0 1 2 3 0 0 0", "expected 8 fields"),
        ("2.0 1 2 x 0 0 0 1", "bad number 'x'"),
        ("0.5 1 2 3 0 0 0 1", "timestamp goes backwards"),
        ("2.0 1 2 3 0 0 0 0", "quaternion has norm 0"),
        ("2.0s 1 2 3 0 0 0 1", "bad time"),
    ],
)
def test_bad_line_names_the_line(tmp_path, bad_line, message):
    path = tmp_path / "t.txt"
    path.write_text(f"# header\n1.0 0 0 0 0 0 0 1\n{bad_line}\n")
    with pytest.raises(DatasetFormatError, match=rf"t\.txt:3: {message}"):
        read_tum(path)


def test_missing_file(tmp_path):
    with pytest.raises(DatasetFormatError, match="missing"):
        read_tum(tmp_path / "none.txt")


def test_empty_trajectory(tmp_path):
    path = tmp_path / "empty.txt"
    write_tum(path, [])
    trajectory = read_tum(path)
    assert len(trajectory) == 0 and trajectory.positions_xyz.shape == (0, 3)
    assert isinstance(TumTrajectory.from_nav_states([]), TumTrajectory)


@pytest.mark.data
def test_euroc_v101_ground_truth(shared_data):
    trajectory = read_tum(shared_data / "euroc-v101-micro" / "V101_groundtruth_tum_20hz.txt")
    assert len(trajectory) == 2895
    assert trajectory.t_ns[0] == 1403715273262140000
    assert np.all(np.diff(trajectory.t_ns) > 0)
    np.testing.assert_allclose(np.median(np.diff(trajectory.t_s)), 0.05, atol=1e-3)  # 20 Hz
    np.testing.assert_allclose(np.linalg.norm(trajectory.orientations_q_xyzw, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(
        trajectory.orientations_q_xyzw[0], [-0.824237, -0.106942, -0.551702, 0.069433]
    )
    # The room-sized V1 flight stays within a few metres of the Vicon origin.
    assert np.abs(trajectory.positions_xyz).max() < 6.0

"""``sylvan replay --save-map / --load-map`` on real data: one part's map relocalises another part.

The parts are folders of links to the shared data (never copies): KITTI seq1 frames 0-24 make the map and
frames 18-38 are replayed against it (a forward camera: the overlap is where the second part starts); the
EuRoC MH_01 clip's first 75 frames make a visual-inertial map and its last 75 are replayed against it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from mapping import replay
from mapping.datasets import EurocDataset, open_dataset, read_tum
from mapping.evaluation import errors_in_map_frame
from mapping.map_file import read_map_header
from mapping.map_session import MapSessionConfig

pytestmark = pytest.mark.data


def _kitti_part(source: Path, folder: Path, frames: range) -> Path:
    """A KITTI folder of links to ``frames`` of ``source``, renumbered from 0."""
    for side in ("image_l", "image_r"):
        (folder / side).mkdir(parents=True)
        for index, frame in enumerate(frames):
            (folder / side / f"{index:06d}.png").symlink_to(source / side / f"{frame:06d}.png")
    (folder / "calib.txt").symlink_to(source / "calib.txt")
    lines = (source / "poses.txt").read_text().splitlines()
    (folder / "poses.txt").write_text("\n".join(lines[f] for f in frames) + "\n")
    return folder


def _euroc_part(source: Path, folder: Path, frames: slice) -> Path:
    """A EuRoC folder of links to ``source``'s cameras, IMU and body, its camera CSVs cut to ``frames``."""
    (folder / "mav0").mkdir(parents=True)
    for item in ("imu0", "body.yaml"):
        (folder / "mav0" / item).symlink_to(source / "mav0" / item)
    for camera in ("cam0", "cam1"):
        (folder / "mav0" / camera).mkdir()
        for item in ("data", "sensor.yaml"):
            (folder / "mav0" / camera / item).symlink_to(source / "mav0" / camera / item)
        rows = (source / "mav0" / camera / "data.csv").read_text().splitlines()
        (folder / "mav0" / camera / "data.csv").write_text("\n".join([rows[0], *rows[1:][frames]]) + "\n")
    return folder


@pytest.fixture(scope="module")
def kitti_runs(shared_data, tmp_path_factory):
    """(map replay summary, relocalising replay summary, folder) over KITTI seq1 parts."""
    folder = tmp_path_factory.mktemp("kitti-map")
    source = shared_data / "kitti-seq1"
    first = replay.run(
        _kitti_part(source, folder / "a", range(0, 25)),
        folder / "a.txt",
        save_map=folder / "a.map",
        progress=False,
    )
    second = replay.run(
        _kitti_part(source, folder / "b", range(18, 39)), folder / "b.txt", progress=False,
        load_map=folder / "a.map", save_map=folder / "ab.map",
    )  # fmt: skip
    return first, second, folder


def test_a_replay_relocalises_on_the_map_of_an_earlier_part(kitti_runs, shared_data):
    first, second, folder = kitti_runs
    assert first.map_saved == str(folder / "a.map") and first.map["keyframes_added"] >= 15
    assert second.map_refused is None and second.map["prior_keyframes"] == first.map["keyframes_added"]
    # The map frame is the first part's world (its first body pose), as KITTI's ground truth is.
    truth = np.array([s.position_world_m for s in open_dataset(shared_data / "kitti-seq1").ground_truth()])[
        18:39
    ]
    rows = read_tum(folder / "b.txt")
    relocalised = rows.t_ns >= second.relocalised_t_ns
    # Two agreeing verified matches are needed: the second row at the earliest, within a few rows.
    assert 1 <= int(np.argmax(relocalised)) <= 3
    errors_m = np.linalg.norm(rows.positions_xyz - truth, axis=1)
    assert errors_m[0] > 15.0  # before: this replay's own world (its first body pose), ~21 m away
    assert errors_m[relocalised].max() < 0.5
    assert second.map.get("refused_jumps", 0) == 0 and second.map["updates"] >= 1


def test_a_map_saved_after_relocalising_holds_both_parts_in_the_map_frame(kitti_runs, shared_data):
    first, second, folder = kitti_runs
    header = read_map_header(folder / "ab.map")
    assert header["keyframe_count"] == first.map["keyframes_added"] + second.map["keyframes_added"]
    # Frames 25-38 were mapped only by the second part: relocalised, they extend the map past the first.
    third = replay.run(
        _kitti_part(shared_data / "kitti-seq1", folder / "c", range(30, 39)), folder / "c.txt",
        load_map=folder / "ab.map", progress=False,
    )  # fmt: skip
    truth = np.array([s.position_world_m for s in open_dataset(shared_data / "kitti-seq1").ground_truth()])[
        30:39
    ]
    rows = read_tum(folder / "c.txt")
    relocalised = rows.t_ns >= third.relocalised_t_ns
    assert relocalised.sum() >= 6
    assert np.linalg.norm(rows.positions_xyz - truth, axis=1)[relocalised].max() < 0.6


def test_a_refused_map_leaves_the_replay_as_without_it(kitti_runs, shared_data, tmp_path):
    _, _, folder = kitti_runs
    part = _kitti_part(shared_data / "kitti-seq1", tmp_path / "p", range(0, 6))
    replay.run(part, tmp_path / "plain.txt", progress=False)
    garbage = tmp_path / "garbage.map"
    garbage.write_bytes(b"\x00" * 64)
    corrupt = replay.run(part, tmp_path / "corrupt.txt", load_map=garbage, progress=False)
    assert corrupt.map_refused.startswith("CorruptMapError") and corrupt.relocalised_t_ns is None
    np.testing.assert_array_equal(read_tum(tmp_path / "corrupt.txt").positions_xyz, plain_rows := read_tum(
        tmp_path / "plain.txt").positions_xyz)  # fmt: skip
    assert len(plain_rows) == 6
    # A EuRoC map on KITTI's cameras: another rig.
    euroc_map = tmp_path / "euroc.map"
    euroc = _euroc_part(shared_data / "euroc-mh01-7s", tmp_path / "e", slice(0, 4))
    replay.run(euroc, tmp_path / "e.txt", save_map=euroc_map, progress=False)
    other_rig = replay.run(part, tmp_path / "rig.txt", load_map=euroc_map, progress=False)
    assert other_rig.map_refused.startswith("RigMismatchError") and other_rig.frames == 6


def test_vio_replay_relocalises_the_second_half_of_mh01_on_a_map_of_its_first(shared_data, tmp_path):
    source = shared_data / "euroc-mh01-7s"
    # The clip is a swing of ~1 m in a room: keyframes every 0.15 m or 5 deg (a survey's are 1 m apart).
    dense = MapSessionConfig(keyframe_spacing_m=0.15, keyframe_angle_deg=5.0)
    replay.run(
        _euroc_part(source, tmp_path / "a", slice(0, 75)), tmp_path / "a.txt", use_imu=True,
        save_map=tmp_path / "a.map", progress=False, map_config=dense,
    )  # fmt: skip
    assert read_map_header(tmp_path / "a.map")["frame"]["heading"] == "start"  # no GPS: no ENU heading
    second = replay.run(
        _euroc_part(source, tmp_path / "b", slice(75, 150)), tmp_path / "b.txt", use_imu=True,
        load_map=tmp_path / "a.map", progress=False, map_config=dense,
    )  # fmt: skip
    assert second.relocalised_t_ns is not None and second.map.get("refused_jumps", 0) == 0
    # Ground truth into the map frame (the first half's VIO world) by the first half's own alignment.
    truth = EurocDataset(source, source / "groundtruth_tum.txt").ground_truth()
    truth_t = np.array([s.t_ns for s in truth])
    truth_xyz = np.array([s.position_world_m for s in truth])
    a, b = read_tum(tmp_path / "a.txt"), read_tum(tmp_path / "b.txt")
    t_ns, errors_m = errors_in_map_frame(a.t_ns, a.positions_xyz, b.t_ns, b.positions_xyz, truth_t, truth_xyz)
    relocalised = t_ns >= second.relocalised_t_ns
    assert relocalised.mean() >= 0.8  # within the first ~0.6 s of the second half
    assert errors_m[relocalised].max() < 0.03  # the map's own error (VIO ATE 3-7 mm) plus the PnP's: 17 mm
    assert errors_m[~relocalised].min() > 0.1  # before, the second half's own world: elsewhere


def test_map_flags():
    parser = argparse.ArgumentParser()
    replay.add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["replay", "d", "--output", "o.txt", "--imu", "--save-map", "s.map", "--load-map", "l.map"]
    )
    assert (args.save_map, args.load_map) == (Path("s.map"), Path("l.map")) and args.imu
    args = parser.parse_args(["replay", "d", "--output", "o.txt"])
    assert args.save_map is None and args.load_map is None

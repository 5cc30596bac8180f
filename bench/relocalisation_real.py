"""Relocalisation on real data: ``sylvan replay --load-map`` of one part of a sequence on another part's map.

- KITTI seq1 (VO): frames 0-24 make the map, frames 18-38 are replayed against it (the map frame is the
  first part's first body pose, which is KITTI's ground-truth frame: no alignment);
- EuRoC MH_01 clip (VIO, ``--imu``): the first 75 frames make the map (keyframes every 0.15 m or 5 deg: the
  clip swings ~1 m), the last 75 are replayed against it; ground truth goes into the map frame by the first
  half's SE3 alignment.

Prints the row of the first relocalisation, the fraction of rows in the map frame, and the position errors
after it; the parts are folders of links (tests/mapping/test_replay_map.py), in a temporary folder.

    .venv/bin/python bench/relocalisation_real.py
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapping import replay  # noqa: E402
from mapping.datasets import EurocDataset, open_dataset, read_tum  # noqa: E402
from mapping.evaluation import errors_in_map_frame  # noqa: E402
from mapping.map_session import MapSessionConfig  # noqa: E402
from mapping.paths import shared_data_dir  # noqa: E402
from tests.mapping.test_replay_map import _euroc_part, _kitti_part  # noqa: E402


def _line(name: str, t_ns: np.ndarray, relocalised_t_ns, errors_m: np.ndarray, counts: dict) -> str:
    if relocalised_t_ns is None:
        return f"{name}: never relocalised; {counts}"
    after = t_ns >= relocalised_t_ns
    return (
        f"{name}: first relocalisation at row {int(np.argmax(after))} of {len(t_ns)}; rows in the map frame "
        f"{100 * after.mean():.0f} %; error after: median {np.median(errors_m[after]):.3f} m, max "
        f"{errors_m[after].max():.3f} m (before: min {errors_m[~after].min():.2f} m); {counts}"
    )


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    data = shared_data_dir()
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        kitti = data / "kitti-seq1"
        replay.run(_kitti_part(kitti, folder / "ka", range(0, 25)), folder / "ka.txt",
                   save_map=folder / "k.map", progress=False)  # fmt: skip
        second = replay.run(_kitti_part(kitti, folder / "kb", range(18, 39)), folder / "kb.txt",
                            load_map=folder / "k.map", progress=False)  # fmt: skip
        rows = read_tum(folder / "kb.txt")
        truth = np.array([s.position_world_m for s in open_dataset(kitti).ground_truth()])[18:39]
        errors = np.linalg.norm(rows.positions_xyz - truth, axis=1)
        print(_line("KITTI seq1 18-38 on the map of 0-24 (VO)", rows.t_ns, second.relocalised_t_ns, errors,
                    second.map))  # fmt: skip

        euroc = data / "euroc-mh01-7s"
        dense = MapSessionConfig(keyframe_spacing_m=0.15, keyframe_angle_deg=5.0)
        replay.run(_euroc_part(euroc, folder / "ea", slice(0, 75)), folder / "ea.txt", use_imu=True,
                   save_map=folder / "e.map", progress=False, map_config=dense)  # fmt: skip
        second = replay.run(_euroc_part(euroc, folder / "eb", slice(75, 150)), folder / "eb.txt",
                            use_imu=True, load_map=folder / "e.map", progress=False,
                            map_config=dense)  # fmt: skip
        truth = EurocDataset(euroc, euroc / "groundtruth_tum.txt").ground_truth()
        truth_t = np.array([s.t_ns for s in truth])
        truth_xyz = np.array([s.position_world_m for s in truth])
        first, rows = read_tum(folder / "ea.txt"), read_tum(folder / "eb.txt")
        t_ns, errors = errors_in_map_frame(
            first.t_ns, first.positions_xyz, rows.t_ns, rows.positions_xyz, truth_t, truth_xyz
        )
        print(_line("EuRoC MH_01 frames 75-149 on the map of 0-74 (VIO)", t_ns,
                    second.relocalised_t_ns, errors, second.map))  # fmt: skip


if __name__ == "__main__":
    main()

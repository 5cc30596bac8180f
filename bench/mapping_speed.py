"""ObstacleMapper speed on one core: disparity + points + ground + grid per frame (median), with a profile.

Renders a few frames of a simulated forest at 640x480 and 320x240, then times ``ObstacleMapper.update``
with OpenCV limited to one thread. Prints the median of each stage and the total per resolution, and the
share each stage takes (what dominates).

    .venv/bin/python bench/mapping_speed.py [--repeats 5]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from occupancy_sim import WORLD, flight_poses  # the sibling bench script (bench/ is on sys.path)

from mapping.messages import StereoFrame
from mapping.obstacle_map import ObstacleMapper
from sim.camera import StereoCamera, StereoCameraConfig
from sim.world import World, WorldConfig


def time_resolution(world: World, width: int, repeats: int) -> dict[str, float]:
    camera = StereoCamera(StereoCameraConfig(width_px=width, height_px=width * 3 // 4), world)
    poses = flight_poses(world, 8)
    frames = []
    for k, T in enumerate(poses):
        r = camera.render(T)
        frames.append((StereoFrame(k, r.image_left, r.image_right), T))
    mapper = ObstacleMapper(camera.rig)
    stages: dict[str, list[float]] = {}
    for _ in range(repeats):
        for frame, T in frames:
            update = mapper.update(frame, T)
            for name, ms in update.timings_ms.items():
                stages.setdefault(name, []).append(ms)
            stages.setdefault("total", []).append(sum(update.timings_ms.values()))
    return {name: float(np.median(values)) for name, values in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with World.build(WorldConfig.model_validate(WORLD), 4) as world:
        for width, target in [(640, 40.0), (320, 15.0)]:
            medians = time_resolution(world, width, args.repeats)
            total = medians.pop("total")
            shares = ", ".join(f"{k} {v:.1f} ms ({100 * v / total:.0f} %)" for k, v in medians.items())
            print(
                f"{width}x{width * 3 // 4}: median {total:.1f} ms per frame (target {target:.0f}) | {shares}"
            )


if __name__ == "__main__":
    main()

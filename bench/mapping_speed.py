"""ObstacleMapper speed on one core: disparity + points + ground + grid per frame (median), with a profile.

Renders a short simulated flight through a forest (3 m/s at 10 Hz, so 0.3 m and a small yaw step between
frames) at 640x480 and 320x240, then times ``ObstacleMapper.update`` with OpenCV limited to one thread.
Variants are timed side by side in one run, interleaved frame by frame, so a shared machine's load hits
them alike. Prints per resolution and variant the median wall time, the median CPU time of the thread
(what one core spends; on a loaded machine the wall time also counts waiting), and each stage's median.

    .venv/bin/python bench/mapping_speed.py [--repeats 3] [--profile]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from occupancy_sim import WORLD  # the sibling bench script (bench/ is on sys.path)

from mapping.frames import make_transform, rotation_from_rpy
from mapping.messages import StereoFrame
from mapping.obstacle_map import FAST_DISPARITY, ObstacleMapper, ObstacleMapperConfig
from sim.camera import StereoCamera, StereoCameraConfig
from sim.world import World
from sim.world_config import WorldConfig

VARIANTS = {
    "default (grey, 64 px range)": ObstacleMapperConfig(),
    "colour SGBM": ObstacleMapperConfig(disparity=FAST_DISPARITY.model_copy(update={"grey": False})),
    "grey, 48 px range": ObstacleMapperConfig(
        disparity=FAST_DISPARITY.model_copy(update={"num_disparities": 48})
    ),
}


def flight(world: World, frames: int, speed_mps: float = 3.0, rate_hz: float = 10.0) -> list[np.ndarray]:
    """Poses along a circle of radius 12 m, 2.5 m above the terrain, heading along the path."""
    step = speed_mps / rate_hz / 12.0
    poses = []
    for angle in np.arange(frames) * step:
        x, y = 12.0 * np.cos(angle), 12.0 * np.sin(angle)
        z = world.terrain_height_m(x, y) + 2.5
        poses.append(make_transform(rotation_from_rpy(0.0, 0.0, angle + np.pi / 2.0), [x, y, z]))
    return poses


def time_resolution(world: World, width: int, repeats: int, frames: int = 20, profile: bool = False):
    camera = StereoCamera(StereoCameraConfig(width_px=width, height_px=width * 3 // 4), world)
    rendered = []
    for k, T in enumerate(flight(world, frames)):
        r = camera.render(T)
        rendered.append((StereoFrame(k * 100_000_000, r.image_left, r.image_right), T))
    mappers = {name: ObstacleMapper(camera.rig, config) for name, config in VARIANTS.items()}
    stats: dict[str, dict[str, list[float]]] = {name: {} for name in VARIANTS}
    profiler = None
    if profile:
        from pyinstrument import Profiler

        profiler = Profiler(interval=0.0005)
    for _ in range(repeats):
        for name in mappers:
            mappers[name] = ObstacleMapper(camera.rig, VARIANTS[name])  # each repeat is a fresh flight
        for frame, T in rendered:
            for name, mapper in mappers.items():
                if profiler is not None and name == next(iter(VARIANTS)):
                    profiler.start()
                wall, cpu = time.perf_counter(), time.thread_time()
                update = mapper.update(frame, T)
                cpu, wall = time.thread_time() - cpu, time.perf_counter() - wall
                if profiler is not None and profiler.is_running:
                    profiler.stop()
                s = stats[name]
                s.setdefault("wall", []).append(1000 * wall)
                s.setdefault("cpu", []).append(1000 * cpu)
                for stage, ms in update.timings_ms.items():
                    s.setdefault(stage, []).append(ms)
    if profiler is not None:
        print(profiler.output_text(unicode=False, color=False))
    return {name: {k: float(np.median(v)) for k, v in s.items()} for name, s in stats.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="pyinstrument profile of the default variant")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with World.build(WorldConfig.model_validate(WORLD), 4) as world:
        for width, target in [(640, 40.0), (320, 15.0)]:
            results = time_resolution(world, width, args.repeats, profile=args.profile)
            for name, medians in results.items():
                wall, cpu = medians.pop("wall"), medians.pop("cpu")
                stages = ", ".join(f"{k} {v:.1f}" for k, v in medians.items())
                print(
                    f"{width}x{width * 3 // 4} {name:28s}: median wall {wall:5.1f} ms, cpu {cpu:5.1f} ms "
                    f"(target {target:.0f}) | stage wall ms: {stages}"
                )


if __name__ == "__main__":
    main()

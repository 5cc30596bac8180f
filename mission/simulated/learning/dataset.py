"""The learned policies' labelled dataset, made by the simulator itself (self-supervised: no human labels).

Per world (the suite's seeded world, :func:`mission.simulated.suite_world.suite_world`, its 320 x 240 flight
camera) one ``.npz`` shard holds ``samples_per_world`` samples with exactly the arrays of
:mod:`mission.onboard.learned.labels` (``image``, ``previous``, ``ranges_m``, ``expert_yaw_rad``,
``steering``, ``collision``, ``lrf_class``, ``T_world_body``, ``world_seed``). Where the labels come from:

* ``ranges_m``: horizontal ray fans (:func:`sim.rangefinder.horizontal_ranges_m`, standing in for Kouris
  & Bouganis' ultrasonic and IR sensors) toward the label contract's three bearings; ``collision`` is the
  centre fan nearer than the contract's collision distance (DroNet's label);
* ``expert_yaw_rad``: the expert (:mod:`mission.simulated.learning.expert`: tangent bug on the true map)
  plays DroNet's and Sullivan & Lawson's tele-operator; ``steering`` and ``lrf_class`` follow from it by the
  contract's functions.

Where the samples are taken (:mod:`mission.simulated.learning.poses`): 30 % along expert flights, 20 % flight
poses turned by up to 60 degrees, 50 % pushed toward an obstacle, level at :data:`FLIGHT_ALTITUDE_AGL_M`
above the terrain. ``previous`` is the left image :data:`~mission.onboard.learned.labels.PREVIOUS_DT_S`
earlier along the motion. Only the left image is rendered, in grey.

Walking animals (``moving=True``: :func:`mission.simulated.suite_world.moving_world`): each sample has the
animals' time; they are moved there before its ray casts and its render (and to one frame earlier before
the previous image's), so the ranges, the collision label and the expert all see them.

Shards are named by world seed, sample count and seed (``w010003_n200_s0_v2.npz``), written atomically, and
kept when they exist (resumable); a shard file is a pure function of (world seed, samples per world, seed),
byte for byte (:func:`shard_bytes`), whether the worlds rendered here, in worker processes or as Ray tasks.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.errors import DataError, SimulationError
from mapping.features import to_grey
from mapping.tasks import TaskRunner
from mission.onboard.learned import labels
from mission.simulated.learning.poses import PREVIOUS_DT_NS, PoseSampler
from mission.simulated.suite_world import suite_world
from sim.camera import StereoCamera
from sim.rangefinder import horizontal_ranges_m
from sim.world import World

logger = logging.getLogger(__name__)

# World seeds: disjoint from each other and from the navigator bench's and the suite's (0-999).
TRAIN_SEEDS = range(10000, 10500)
VALIDATION_SEEDS = range(20000, 20100)
TEST_SEEDS = range(30000, 30100)

FLIGHT_ALTITUDE_AGL_M = 1.5  # the dataset's and the navigator bench's flight height
RECIPE_VERSION = "v2"  # in every shard's name: raise it whenever a change alters what a shard holds

ARRAYS = (
    "image",
    "previous",
    "ranges_m",
    "expert_yaw_rad",
    "steering",
    "collision",
    "lrf_class",
    "T_world_body",
    "world_seed",
)


def shard_path(out_dir: str | Path, world_seed: int, samples_per_world: int, seed: int, moving: bool = False):
    """The shard file of one world (its name says everything the shard's content depends on, the version of
    the sampling recipe included: a cache rendered by another recipe is not reused)."""
    kind = "_moving" if moving else ""
    name = f"w{int(world_seed):06d}_n{int(samples_per_world)}_s{int(seed)}{kind}_{RECIPE_VERSION}.npz"
    return Path(out_dir) / name


def render_dataset(
    seeds: Iterable[int],
    samples_per_world: int,
    out_dir: str | Path,
    *,
    seed: int,
    moving: bool = False,
    progress: bool = True,
    runner: TaskRunner | None = None,
) -> list[Path]:
    """Renders one shard per world seed (existing shards are kept) and returns their paths, in seed order.

    Args:
        seeds: world seeds (e.g. a slice of :data:`TRAIN_SEEDS`).
        samples_per_world: samples per shard (>= 1).
        out_dir: the shards' folder (created).
        seed: the sampling seed (poses, perturbations, goals): the same seed gives the same arrays.
        moving: worlds with walking animals (:func:`world_scenario`).
        progress: a tqdm bar over the worlds.
        runner: where the worlds render (:class:`~mapping.tasks.TaskRunner`: worker processes, Ray tasks);
            None: one after another in this process. The shards are the same files, byte for byte.

    Raises:
        SimulationError: ``moving`` where this build has no moving worlds, or a world where the poses
            cannot be drawn (the first such world in seed order, once every shard that can be is written:
            :func:`render_worlds`).
        ValueError: ``samples_per_world`` below 1.
        TaskError: as :meth:`mapping.tasks.TaskRunner.map`.
    """
    results = render_worlds(
        seeds, samples_per_world, out_dir, seed=seed, moving=moving, progress=progress, runner=runner
    )
    failed = next((r for r in results.values() if isinstance(r, SimulationError)), None)
    if failed is not None:
        raise failed
    return list(results.values())


def render_worlds(
    seeds: Iterable[int],
    samples_per_world: int,
    out_dir: str | Path,
    *,
    seed: int,
    moving: bool = False,
    progress: bool = True,
    runner: TaskRunner | None = None,
) -> dict[int, Path | SimulationError]:
    """As :func:`render_dataset`, going on past the worlds that cannot be rendered -> world seed -> its
    shard's path, or the :class:`~mapping.errors.SimulationError` that stopped it (in seed order)."""
    if int(samples_per_world) < 1:
        raise ValueError(f"samples_per_world must be >= 1, got {samples_per_world}")
    if moving:
        world_scenario(0, moving=True)  # refuses at once where moving worlds are missing
    seeds = [int(s) for s in seeds]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[int, Path | SimulationError] = {
        s: shard_path(out, s, samples_per_world, seed, moving) for s in seeds
    }
    todo = [s for s, path in results.items() if not path.exists()]
    if len(todo) < len(seeds):
        logger.info("keeping %d existing shards in %s", len(seeds) - len(todo), out)
    render = functools.partial(
        _shard, samples_per_world=int(samples_per_world), seed=int(seed), moving=moving
    )
    bar = tqdm(total=len(todo), desc="policy dataset", unit="world", disable=not progress)
    shards = (runner or TaskRunner()).map(render, todo, return_exceptions=True)
    with contextlib.closing(shards), bar:
        for world_seed, result in zip(todo, shards, strict=True):
            bar.set_postfix_str(f"world {world_seed}")
            bar.update()
            if isinstance(result, SimulationError):  # this world only: the ones after it go on
                results[world_seed] = result
                continue
            if isinstance(result, BaseException):
                raise result
            path = results[world_seed]
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # one writer's own: never half a shard
            tmp.write_bytes(result)
            os.replace(tmp, path)
    return results


def _shard(world_seed: int, samples_per_world: int, seed: int, moving: bool) -> bytes:
    """A worker's job: one world's shard file."""
    return shard_bytes(render_world(world_seed, samples_per_world, seed, moving))


def shard_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A shard file's bytes: ``np.savez_compressed``'s layout (read by ``np.load``) with every member dated
    1980-01-01, so that the same arrays give the same file, byte for byte."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    return buffer.getvalue()


def load_shards(paths: Sequence[str | Path]) -> dict[str, np.ndarray]:
    """The shards' arrays concatenated in the given order (the arrays of the label contract).

    Raises:
        DataError: no paths, a missing or unreadable shard, or one without the contract's arrays.
    """
    if not paths:
        raise DataError("load_shards: no shards given")
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ARRAYS}
    for path in paths:
        try:
            with np.load(path) as shard:
                missing = [name for name in ARRAYS if name not in shard.files]
                if missing:
                    raise DataError(f"{path}: not a policy dataset shard (missing {missing})")
                for name in ARRAYS:
                    parts[name].append(shard[name])
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: cannot read the shard ({exc}); delete it and render again") from exc
    return {name: np.concatenate(arrays) for name, arrays in parts.items()}


# ------------------------------------------------------------------------------------------ one world
def world_scenario(world_seed: int, moving: bool = False):
    """The scenario of a dataset world: the suite's world of that seed, with animals when ``moving``.

    Raises:
        SimulationError: ``moving`` where this build has no moving worlds.
    """
    if not moving:
        return suite_world(int(world_seed))
    from mission.simulated import suite_world as suite

    if not hasattr(suite, "moving_world"):
        raise SimulationError(
            "moving worlds need mission.simulated.suite_world.moving_world (not in this build)"
        )
    return suite.moving_world(int(world_seed))


def render_world(
    world_seed: int, samples_per_world: int, seed: int, moving: bool = False
) -> dict[str, np.ndarray]:
    """One world's samples (the shard's arrays): see the module docstring."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(world_seed)]))
    scenario = world_scenario(world_seed, moving)
    with World.build(scenario.world, scenario.seed) as world:
        camera = StereoCamera(scenario.camera, world)
        try:
            sampler = PoseSampler(world, scenario.vehicle.radius_m, FLIGHT_ALTITUDE_AGL_M, rng)
            samples = sampler.draw(int(samples_per_world))
            n = len(samples.t_ns)
            ranges = np.zeros((n, len(labels.RANGE_BEARINGS_RAD)), dtype=np.float32)
            images = np.zeros((n, camera.config.height_px, camera.config.width_px), dtype=np.uint8)
            before = np.zeros_like(images)
            for i, (T, T_before, t_ns) in enumerate(
                zip(samples.T_world_body, samples.previous_T_world_body, samples.t_ns, strict=True)
            ):
                sampler.move_to(t_ns)
                ranges[i] = horizontal_ranges_m(
                    world, T, labels.RANGE_BEARINGS_RAD, labels.RANGE_FAN_HALF_WIDTH_RAD, labels.MAX_RANGE_M
                )
                images[i] = _grey(camera, T)
                sampler.move_to(t_ns - PREVIOUS_DT_NS)
                before[i] = _grey(camera, T_before)
        finally:
            camera.close()
    yaws = samples.expert_yaw_rad.astype(np.float32)
    return {
        "image": images,
        "previous": before,
        "ranges_m": ranges,
        "expert_yaw_rad": yaws,
        "steering": labels.steering_from_yaw(yaws),
        "collision": (ranges[:, 1] < labels.COLLISION_DISTANCE_M).astype(np.uint8),
        "lrf_class": labels.lrf_class_from_yaw(yaws),
        "T_world_body": samples.T_world_body.astype(np.float32),
        "world_seed": np.full(n, int(world_seed), dtype=np.int64),
    }


def _grey(camera: StereoCamera, T_world_body: np.ndarray) -> np.ndarray:
    return to_grey(camera.render(T_world_body, right=False).image_left)

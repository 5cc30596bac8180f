"""Renders and a training sweep as Ray tasks on a local cluster of two CPUs (``--ray auto``): the serial run's
files and runs, byte for byte."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import pytest

from detection.training.dataset import RenderConfig, build_dataset
from mapping import tasks
from mapping.tasks import TaskRunner
from mission.simulated.learning import dataset
from tests.detection.training.test_dataset import _files
from tests.mission.simulated.learning.test_sweep import assert_same_sweep, run_tiny_sweep

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of two CPUs, its workers started as :func:`mapping.tasks.ray_session` starts them."""
    temp = Path(tempfile.mkdtemp(prefix="sylvan-ray-", dir="/tmp"))  # short: Ray's socket paths live here
    ray.init(
        address="local",
        num_cpus=2,
        object_store_memory=80_000_000,
        runtime_env={"env_vars": tasks.worker_env()},
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        _temp_dir=str(temp),
    )
    try:
        yield TaskRunner(ray="auto")
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def test_renders_as_ray_tasks_write_the_serial_files(local_ray, tmp_path):
    config = RenderConfig(width_px=96, height_px=72, views_per_world=3, specimens_per_world=6)
    seeds = [4, 0, 1]
    assert build_dataset(tmp_path / "serial", seeds, config, progress=False) == build_dataset(
        tmp_path / "ray", seeds, config, progress=False, runner=local_ray
    )
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")
    worlds = [dataset.TRAIN_SEEDS[1], dataset.TRAIN_SEEDS[0]]
    serial = dataset.render_dataset(worlds, 4, tmp_path / "shards-serial", seed=2, progress=False)
    on_ray = dataset.render_dataset(
        worlds, 4, tmp_path / "shards-ray", seed=2, progress=False, runner=local_ray
    )
    assert [p.name for p in serial] == [p.name for p in on_ray]
    assert [p.read_bytes() for p in serial] == [p.read_bytes() for p in on_ray]


def test_a_sweep_as_ray_tasks_gives_the_serial_runs(local_ray, tmp_path):
    assert_same_sweep(run_tiny_sweep(tmp_path / "serial"), run_tiny_sweep(tmp_path / "ray", "--ray", "auto"))

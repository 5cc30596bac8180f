"""The task runner: serial and local-pool maps give the same results in the items' order, errors come back as
the function's own, a dead worker and a missed deadline are TaskErrors, a bad Ray address fails in seconds;
``as_completed`` runs every item in a worker, yields as items finish and runs a dead worker's item again."""

from __future__ import annotations

import argparse
import os
import socket
import time

import pytest

from mapping import tasks
from mapping.errors import ConfigError, SimulationError
from mapping.tasks import SINGLE_THREAD_ENV, TaskError, TaskRunner


def _slow_square(x: int) -> int:
    time.sleep(0.05 * (4 - x))  # the first items finish last
    return x * x


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError(f"item {x} refused")
    return x


def _environment(_: int) -> dict:
    return {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}


def _dies(_: int) -> int:
    os._exit(3)


def _sleeps(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_pool_gives_the_serial_results_in_the_items_order():
    items = [0, 1, 2, 3]
    serial = list(TaskRunner().map(_slow_square, items))
    assert serial == [0, 1, 4, 9]
    assert list(TaskRunner(workers=2).map(_slow_square, items)) == serial
    assert list(TaskRunner(workers=2).map(_slow_square, [])) == []


def _pid(_: int) -> int:
    time.sleep(0.2)
    return os.getpid()


def test_the_maps_of_a_session_share_one_pool():
    runner = TaskRunner(workers=2)
    with runner.session():
        first = set(runner.map(_pid, [0, 1, 2]))
        second = set(runner.map(_pid, [0, 1, 2]))
    assert len(first | second) <= 2 and os.getpid() not in first


def test_pool_workers_run_single_threaded():
    (env,) = TaskRunner(workers=2).map(_environment, [0])
    assert env == SINGLE_THREAD_ENV


@pytest.mark.parametrize("workers", [1, 2])
def test_an_error_is_the_function_s_own_or_takes_its_result_s_place(workers):
    runner = TaskRunner(workers=workers)
    with pytest.raises(ValueError, match="item 2 refused"):
        list(runner.map(_fails_on_two, [0, 1, 2, 3]))
    results = list(runner.map(_fails_on_two, [0, 1, 2, 3], return_exceptions=True))
    assert results[:2] == [0, 1] and results[3] == 3
    assert isinstance(results[2], ValueError) and "item 2 refused" in str(results[2])


def test_a_dead_worker_and_a_missed_deadline_are_task_errors():
    with pytest.raises(TaskError, match="died"):
        list(TaskRunner(workers=2).map(_dies, [0, 1]))
    started = time.monotonic()
    with pytest.raises(TaskError, match="no result within"):
        list(TaskRunner(workers=2, task_deadline_s=1.0).map(_sleeps, [60.0, 60.0]))
    assert time.monotonic() - started < 20.0  # the sleeping workers were killed, not waited for


def _dies_once(marker: str) -> int:
    """Dies the first time it runs for ``marker`` (a file path), then returns its worker's pid."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(3)
    return os.getpid()


def test_as_completed_runs_every_item_in_a_worker_and_yields_as_items_finish():
    # The first item sleeps longest: the other worker (started with the first, so at most a few seconds
    # later on a loaded machine) runs the rest before it ends.
    pairs = list(TaskRunner(workers=2).as_completed(_sleeps, [6.0, 0.0, 0.0]))
    assert sorted(pairs) == [(0, 6.0), (1, 0.0), (2, 0.0)]
    assert pairs[-1][0] == 0
    ((_, pid),) = TaskRunner(workers=1).as_completed(_pid, [0])
    assert pid != os.getpid()  # serial too: a worker process, never this one
    results = dict(TaskRunner(workers=1).as_completed(_fails_on_two, [1, 2]))
    assert results[0] == 1 and isinstance(results[1], ValueError)  # by index: item 2 raised


def test_as_completed_runs_a_dead_worker_s_item_again_then_reports_it(tmp_path):
    ((k, pid),) = TaskRunner(workers=1).as_completed(_dies_once, [str(tmp_path / "died")])
    assert k == 0 and isinstance(pid, int) and pid != os.getpid()
    ((_, error),) = TaskRunner(workers=1).as_completed(_dies, [0], retries=1)
    assert isinstance(error, TaskError) and "died running item 0, 2 times" in str(error)
    started = time.monotonic()
    results = list(TaskRunner(workers=2, task_deadline_s=1.0).as_completed(_sleeps, [60.0, 60.0]))
    assert [type(r) for _, r in results] == [TaskError, TaskError] and "no item finished" in str(
        results[0][1]
    )
    assert time.monotonic() - started < 20.0  # the sleeping workers were killed, not waited for


def test_bad_settings_are_refused_before_anything_runs():
    with pytest.raises(ConfigError, match="--workers"):
        TaskRunner(workers=0)
    with pytest.raises(ConfigError, match="HOST:PORT"):
        TaskRunner(ray="nohost").map(_slow_square, [1])


def test_a_ray_address_that_does_not_answer_fails_within_30_s():
    pytest.importorskip("ray")
    started = time.monotonic()
    with pytest.raises(SimulationError, match="does not answer"):
        TaskRunner(ray=f"127.0.0.1:{_free_port()}").map(_slow_square, [1])
    assert time.monotonic() - started < 30.0


def test_auto_ignores_a_cluster_record_that_does_not_answer(monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{_free_port()}")
    assert tasks._running_cluster() is None  # auto starts a local cluster instead of hanging on it


def test_the_command_line_options():
    parser = argparse.ArgumentParser()
    tasks.add_arguments(parser, "worlds")
    assert tasks.runner_from_args(parser.parse_args([])) == TaskRunner()
    args = parser.parse_args(["--workers", "3", "--ray", "auto"])
    runner = tasks.runner_from_args(args, task_deadline_s=5.0)
    assert (runner.ray, runner.workers, runner.task_deadline_s, runner.parallel) == ("auto", 3, 5.0, True)
    assert not TaskRunner().parallel

"""One function mapped over items: in this process, in spawned worker processes, or as Ray tasks.

The commands that render datasets and run training sweeps take ``--workers N`` and ``--ray auto|ADDRESS``
(:func:`add_arguments`, :func:`runner_from_args`) and hand the work to a :class:`TaskRunner`:

* serial (the default): one item after the other in this process, as a plain loop;
* ``workers`` > 1: a pool of that many processes started by ``spawn``, each with :data:`SINGLE_THREAD_ENV`
  (one BLAS/OpenMP thread: a result does not depend on the core count, and the workers do not fight over
  the cores);
* ``ray``: one Ray task of one CPU per item, on the cluster at ``ADDRESS`` (``pip install sylvan[ray]``),
  its workers started with the same environment; a task whose worker died runs once more.

:meth:`TaskRunner.map` yields the results in the order of the items, whichever executor ran them, so a
caller that writes them as they come writes the same files in the same order as a serial run.
:meth:`TaskRunner.as_completed` is for items that must each run apart from this process and from each
other's failures (a suite's flights): every item in a worker process (serial: one), ``(index, result)`` as
items finish, an exception as the result, and an item whose worker died run again. The function
and the items travel by pickle: a module-level function (or a ``functools.partial`` of one) and plain data.
Every wait has a deadline (``task_deadline_s`` per item). Within :meth:`TaskRunner.session` the maps share
one pool (its processes import the code once) or one Ray connection. ``ADDRESS`` is a running cluster's GCS
(``HOST:PORT``, as ``ray start --head`` prints it), checked with a TCP connect first, so an address that
does not answer fails within :data:`CONNECT_TIMEOUT_S` instead of after Ray's own minute-long retries.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import multiprocessing
import os
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapping.errors import ConfigError, SimulationError

logger = logging.getLogger(__name__)

# Set in a fresh process before numpy, OpenCV or open3d load (the worker processes): one thread each.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CONNECT_TIMEOUT_S = 10.0  # a Ray address that takes longer to accept a TCP connection does not answer
TASK_DEADLINE_S = 3600.0  # default wall time allowed per item
_FETCH_TIMEOUT_S = 60.0  # a finished Ray task's result is fetched within this
_PASSED_ENV = ("SYLVAN_DATA_DIR",)  # variables of this process its Ray workers see too
_ROOT = Path(__file__).resolve().parents[1]  # the checkout Ray workers of this machine import


class TaskError(SimulationError):
    """A worker died (twice, on Ray), or a task gave no result before its deadline."""


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> tuple[str, int]:
    """``HOST:PORT`` of a Ray GCS -> (host, port), once a TCP connect to it succeeded.

    Raises:
        ConfigError: not ``HOST:PORT``.
        SimulationError: nothing answers there within ``timeout_s`` seconds.
    """
    text = address.removeprefix("ray://")
    host, _, port_text = text.rpartition(":")
    if not host or not port_text.isdigit():
        raise ConfigError(f"--ray {address!r}: expected 'auto' or HOST:PORT", origin="--ray")
    try:
        with socket.create_connection((host, int(port_text)), timeout=timeout_s):
            pass
    except OSError as error:
        raise SimulationError(
            f"Ray address {address} does not answer ({error}); is `ray start --head` running there?",
            origin="--ray",
        ) from None
    return host, int(port_text)


def loopback_addresses_kept() -> None:
    """Makes this process's Ray keep a 127.0.0.1 address as given.

    Ray (2.61) rewrites a loopback address (``--address 127.0.0.1:PORT``, ``--node-ip-address 127.0.0.1``)
    into the machine's routable IP, where a cluster bound to loopback does not answer (and a cluster that
    does listen there listens on every interface). A driver of a loopback cluster, and a test's ``ray
    start`` of one, keep the address as given.
    """
    from ray._private import services

    services.resolve_ip_for_localhost = lambda host: host


def worker_env() -> dict[str, str]:
    """The environment variables of a Ray worker: :data:`SINGLE_THREAD_ENV`, this checkout first on
    ``PYTHONPATH``, and ``SYLVAN_DATA_DIR`` when this process has it."""
    env = {
        **SINGLE_THREAD_ENV,
        "PYTHONPATH": os.pathsep.join(p for p in (str(_ROOT), os.environ.get("PYTHONPATH")) if p),
    }
    env.update({key: os.environ[key] for key in _PASSED_ENV if key in os.environ})
    return env


def _running_cluster() -> str | None:
    """The address of the cluster ``ray start`` left on this machine (``RAY_ADDRESS`` first) when it answers;
    None otherwise (a stale record of a stopped cluster included)."""
    address = os.environ.get("RAY_ADDRESS") or None
    if address is None:
        from ray._private.services import find_bootstrap_address

        address = find_bootstrap_address(None)
    if not address:
        return None
    try:
        check_address(address, timeout_s=2.0)
    except (ConfigError, SimulationError):
        logger.info("no Ray cluster answers at %s: starting a local one", address)
        return None
    return address


@contextlib.contextmanager
def ray_session(address: str) -> Iterator[Any]:
    """This process connected to Ray for the block; yields the ``ray`` module.

    Args:
        address: ``"auto"`` (the cluster ``ray start`` runs on this machine, or ``RAY_ADDRESS``; where none
            answers, a local one of all the machine's CPUs, started for the block) or a GCS ``HOST:PORT``.

    Where Ray is initialised already the block uses that session and leaves it open.

    Raises:
        ConfigError: Ray is not installed, or ``address`` is not ``auto`` or ``HOST:PORT``.
        SimulationError: nothing answers at ``address``.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'sylvan[ray]'", origin="--ray") from None
    if ray.is_initialized():
        yield ray
        return
    target = _running_cluster() if address == "auto" else address
    options: dict[str, Any] = {}
    if target is None:
        options = {"address": "local"}
    else:
        if check_address(target)[0] in ("127.0.0.1", "localhost"):
            loopback_addresses_kept()
        options = {"address": target}
    ray.init(
        runtime_env={"env_vars": worker_env()},
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        **options,
    )
    try:
        yield ray
    finally:
        ray.shutdown()


@contextlib.contextmanager
def single_thread_environment() -> Iterator[None]:
    """Processes started inside the block start with :data:`SINGLE_THREAD_ENV`; this one's is restored
    after."""
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@dataclass(frozen=True)
class TaskRunner:
    """Where :meth:`map` runs its items (see the module docstring).

    Attributes:
        ray: None for this machine; ``"auto"`` or a GCS ``HOST:PORT`` for Ray tasks (``workers`` is then
            unused: the cluster's CPUs decide).
        workers: worker processes without ``ray``; 1 runs the items one after another in this process.
        task_deadline_s: wall seconds allowed per item; the whole map gets this times the number of items
            (divided by ``workers`` in the local pool; a serial map waits for nothing and has none).
    """

    ray: str | None = None
    workers: int = 1
    task_deadline_s: float = TASK_DEADLINE_S

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}", origin="--workers")
        if self.task_deadline_s <= 0:
            raise ConfigError(f"task_deadline_s must be > 0, got {self.task_deadline_s}")

    @property
    def parallel(self) -> bool:
        """Whether items may run at the same time (in other processes)."""
        return self.ray is not None or self.workers > 1

    def check(self) -> None:
        """Refuses a bad ``ray`` before any work starts.

        Raises:
            ConfigError: Ray missing, or not ``auto`` / ``HOST:PORT``.
            SimulationError: nothing answers at the address.
        """
        if self.ray is None:
            return
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("--ray needs Ray: pip install 'sylvan[ray]'", origin="--ray") from None
        if self.ray != "auto":
            check_address(self.ray)

    def session(self) -> contextlib.AbstractContextManager:
        """A block within which every :meth:`map` shares one Ray connection, or one pool of worker processes
        (which import the code once), instead of starting its own (serial: a no-op)."""
        if self.ray is not None:
            return ray_session(self.ray)
        return _pool_session(self.workers) if self.workers > 1 else contextlib.nullcontext()

    def map(
        self, fn: Callable[[Any], Any], items: Iterable[Any], *, return_exceptions: bool = False
    ) -> Iterator[Any]:
        """``fn(item)`` for every item -> a generator of the results in the order of ``items`` (closing it
        early stops the work still running).

        Args:
            fn: a picklable function of one item.
            items: picklable items.
            return_exceptions: an exception ``fn`` raised takes its result's place (as asyncio's
                ``gather``); False raises it, and the items not yet run are cancelled.

        Raises:
            ConfigError, SimulationError: as :meth:`check` (at once, before anything runs).
            TaskError: a worker died (on Ray: twice), or the deadline passed.
        """
        items = list(items)
        self.check()
        if not items:
            return _serial_map(fn, items, return_exceptions)
        if self.ray is not None:
            return _ray_map(fn, items, self.ray, self.task_deadline_s * len(items), return_exceptions)
        if self.workers > 1:
            deadline_s = self.task_deadline_s * math.ceil(len(items) / self.workers)
            return _pool_map(fn, items, self.workers, deadline_s, return_exceptions)
        return _serial_map(fn, items, return_exceptions)

    def as_completed(
        self, fn: Callable[[Any], Any], items: Iterable[Any], *, retries: int = 1
    ) -> Iterator[tuple[int, Any]]:
        """``fn(item)`` for every item in worker processes (``workers`` of them, at least one: never in this
        process) or Ray tasks -> a generator of ``(index in items, result)`` as items finish.

        An exception ``fn`` raised is the item's result. An item whose worker process died runs again, up to
        ``retries`` times (on Ray: once, Ray's own retry), then a :class:`TaskError` is its result; so is it
        for every item left when none finished for ``task_deadline_s`` (locally; on Ray: the whole map's
        deadline of :meth:`map` passed), whose workers are then killed.

        Raises:
            ConfigError, SimulationError: as :meth:`check` (at once, before anything runs).
        """
        items = list(items)
        self.check()
        if not items:
            return iter(())
        if self.ray is not None:
            return _ray_as_completed(fn, items, self.ray, self.task_deadline_s * len(items))
        return _pool_as_completed(fn, items, self.workers, self.task_deadline_s, retries)


def _serial_map(fn, items: list, return_exceptions: bool) -> Iterator[Any]:
    for item in items:
        try:
            result = fn(item)
        except Exception as error:
            if not return_exceptions:
                raise
            result = error
        yield result


_session_pools: dict[int, ProcessPoolExecutor] = {}  # workers -> the pool of the open session


def _new_pool(workers: int) -> ProcessPoolExecutor:
    # spawn: a fresh interpreter, which reads the environment at start (the pool starts it on a submit)
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def _kill(pool: ProcessPoolExecutor) -> None:
    """Ends the pool's processes now (its shutdown would wait for the tasks they run)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.kill()


@contextlib.contextmanager
def _pool_session(workers: int) -> Iterator[None]:
    if workers in _session_pools:  # a session of this size is open already: share it
        yield
        return
    pool = _session_pools[workers] = _new_pool(workers)
    try:
        yield
    except BaseException:
        _kill(pool)
        raise
    finally:
        if _session_pools.get(workers) is pool:
            del _session_pools[workers]
        pool.shutdown(wait=True, cancel_futures=True)


def _pool_map(fn, items: list, workers: int, deadline_s: float, return_exceptions: bool) -> Iterator[Any]:
    shared = _session_pools.get(workers)
    pool = shared or _new_pool(min(workers, len(items)))
    futures, finished = [], False
    try:
        with single_thread_environment():  # the pool starts its processes as work is submitted
            futures = [pool.submit(fn, item) for item in items]
        deadline = time.monotonic() + deadline_s
        for k, future in enumerate(futures):
            try:
                result = future.result(timeout=max(0.0, deadline - time.monotonic()))
            except FutureTimeout:
                raise TaskError(f"no result within {deadline_s:.0f} s (item {k})", origin="tasks") from None
            except BrokenProcessPool as error:
                raise TaskError(f"a worker process died running item {k} ({error})", origin="tasks") from None
            except Exception as error:
                if not return_exceptions:
                    raise
                result = error
            yield result
        finished = True
    finally:
        if not finished:  # an error, a deadline or a caller that stopped: do not wait for the rest
            for future in futures:
                future.cancel()
            _kill(pool)
            if shared is not None and _session_pools.get(workers) is shared:
                del _session_pools[workers]  # the session's next map starts a new pool
        if shared is None:
            pool.shutdown(wait=True, cancel_futures=True)


def _pool_as_completed(
    fn, items: list, workers: int, idle_s: float, retries: int
) -> Iterator[tuple[int, Any]]:
    attempts = [0] * len(items)
    pending = list(range(len(items)))
    while pending:  # a dead worker breaks the whole pool: the items it took down run in a new one
        pool = _new_pool(min(workers, len(pending)))
        futures, finished = {}, False
        try:
            with single_thread_environment():  # the pool starts its processes as work is submitted
                futures = {pool.submit(fn, items[k]): k for k in pending}
            pending = []
            while futures:
                done, _ = wait(futures, timeout=idle_s, return_when=FIRST_COMPLETED)
                if not done:
                    for k in futures.values():
                        yield k, TaskError(f"no item finished within {idle_s:.0f} s", origin="tasks")
                    return
                for future in done:
                    k = futures.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool as error:
                        attempts[k] += 1
                        if attempts[k] <= retries:
                            logger.warning("the worker of item %d died; running it again", k)
                            pending.append(k)
                            continue
                        result = TaskError(
                            f"a worker process died running item {k}, {attempts[k]} times ({error})",
                            origin="tasks",
                        )
                    except Exception as error:  # noqa: BLE001 - the item's result
                        result = error
                    yield k, result
            finished = True
        finally:
            if not finished:  # a deadline or a caller that stopped: do not wait for the rest
                for future in futures:
                    future.cancel()
                _kill(pool)
            pool.shutdown(wait=True, cancel_futures=True)


def _call(fn, item):
    return fn(item)


def _ray_map(fn, items: list, address: str, deadline_s: float, return_exceptions: bool) -> Iterator[Any]:
    """:func:`_ray_results` in the items' order: an error raised at its item's turn (``fn``'s own, unless
    ``return_exceptions``; a :class:`TaskError` always), which cancels the rest."""
    finished: dict[int, tuple[bool, Any]] = {}
    turn = 0
    with contextlib.closing(_ray_results(fn, items, address, deadline_s)) as results:
        for k, raised, value in results:
            finished[k] = (raised, value)
            while turn in finished:
                raised, value = finished.pop(turn)
                turn += 1
                if raised and (not return_exceptions or isinstance(value, TaskError)):
                    raise value
                yield value


def _ray_as_completed(fn, items: list, address: str, deadline_s: float) -> Iterator[tuple[int, Any]]:
    for k, _, value in _ray_results(fn, items, address, deadline_s):
        yield k, value


def _ray_results(fn, items: list, address: str, deadline_s: float) -> Iterator[tuple[int, bool, Any]]:
    """One Ray task per item -> ``(index, raised, result or exception)`` as tasks finish: ``fn``'s own
    exception, or a :class:`TaskError` when the worker died twice, its node was lost or ``deadline_s``
    passed (then for every item left). Closing the generator cancels the tasks still running."""
    with ray_session(address) as ray:
        from ray.exceptions import RayError, RayTaskError

        remote = ray.remote(num_cpus=1, max_retries=1)(_call)
        refs = {remote.remote(fn, item): k for k, item in enumerate(items)}
        deadline = time.monotonic() + deadline_s
        try:
            while refs:
                left = deadline - time.monotonic()
                done, _ = ray.wait(list(refs), num_returns=1, timeout=max(0.0, min(left, 60.0)))
                if not done and left <= 0:
                    for k in sorted(refs.values()):
                        yield (
                            k,
                            True,
                            TaskError(f"no result within {deadline_s:.0f} s (item {k})", origin="tasks"),
                        )
                    return
                for ref in done:
                    k = refs.pop(ref)  # its object can go once fetched
                    try:
                        yield k, False, ray.get(ref, timeout=_FETCH_TIMEOUT_S)
                    except RayTaskError as error:  # fn raised: its own exception
                        yield k, True, error.cause if isinstance(error.cause, BaseException) else error
                    except RayError as error:  # the worker died twice, its node was lost, ...
                        message = f"Ray task of item {k} failed: {type(error).__name__}: {error}"
                        yield k, True, TaskError(message, origin="tasks")
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)


def add_arguments(parser: argparse.ArgumentParser, what: str = "items") -> None:
    """Adds ``--workers N`` and ``--ray auto|ADDRESS`` (where the ``what`` of a command run)."""
    parser.add_argument(
        "--workers", type=int, default=1, help=f"{what} in N local worker processes (1: one after another)"
    )
    parser.add_argument(
        "--ray", default=None, metavar="auto|HOST:PORT", help=f"{what} as Ray tasks (pip install sylvan[ray])"
    )


def runner_from_args(args: argparse.Namespace, **kwargs) -> TaskRunner:
    """The :class:`TaskRunner` of :func:`add_arguments`'s options (``kwargs``: its other fields)."""
    return TaskRunner(ray=getattr(args, "ray", None), workers=getattr(args, "workers", 1), **kwargs)

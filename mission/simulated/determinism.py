"""Bit-identical simulated flights: the numeric libraries' thread pools pinned to one thread for a flight.

Measured (issue 21): the same scenario, seed and code flew different flights from run to run (226 vs 227
estimates on a 15 m tour) while OpenCV and open3d ran their default thread pools. open3d's RANSAC
(``segment_plane``, the ground fit) draws its samples from one seeded generator across OpenMP threads, so the
draws each iteration gets depend on the threads' timing; OpenCV's parallel loops split work by the pool size.
With both pools at one thread the flight is bit-identical run to run (trajectory, map, report), and on a
shared 2-core machine no slower (29-40 s single-threaded vs ~51 s with the pools, one tiny world).

:func:`deterministic_numerics` pins them for the duration of a ``with`` block and restores the previous
settings after; every simulated flight runs in one (:func:`mission.simulated.fly.fly_mission`). Before,
only the suite's worlds did, and ``sylvan fly`` was not repeatable: a 20 m x 20 m survey of the default
world ended at path ratio 1.0571 in some runs and 1.0568 in others; pinned, 1.0568 in each of 10 runs.
It pins the BLAS and OpenMP pools too (threadpoolctl): a BLAS call splits its work by the thread count,
which is fixed, but a flight calls BLAS from several threads at once (the Spotter's, the stereo matcher's and
the main loop), and a flight's own parallelism (those threads, the right image in a second process) is what
uses the second core.
Worker processes of the suite start with ``OPENBLAS_NUM_THREADS=1`` as well (:data:`SINGLE_THREAD_ENV`, in
:mod:`mapping.tasks`' pools and Ray tasks).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from mapping.tasks import SINGLE_THREAD_ENV

__all__ = ["SINGLE_THREAD_ENV", "deterministic_numerics"]


@contextlib.contextmanager
def deterministic_numerics(enabled: bool = True) -> Iterator[None]:
    """Within the block OpenCV, open3d and the BLAS and OpenMP libraries loaded (threadpoolctl) run on one
    thread (see the module docstring); restored after. Also a decorator.

    Args:
        enabled: False leaves the pools as they are (a no-op block).
    """
    if not enabled:
        yield
        return
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    cv_threads, o3d_threads = cv2.getNumThreads(), o3d.utility.get_max_threads()
    cv2.setNumThreads(1)
    o3d.utility.set_max_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        cv2.setNumThreads(cv_threads)
        o3d.utility.set_max_threads(o3d_threads)

"""Map one function over session tasks: in this process, a local process pool, or Dask.

Every executor yields ``(index, outcome)`` pairs in completion order, where ``outcome`` is the
function's return value or the exception that prevented the task from returning (a dead worker
process, a lost Dask worker). The function itself is expected to catch its own errors; these
exceptions are infrastructure failures only.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

logger = logging.getLogger("pipeline.runner")

# Several worker processes on few cores: one BLAS/OpenMP thread each avoids oversubscription and
# keeps floating-point reductions identical whichever executor ran the task.
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_init() -> None:
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def default_jobs() -> int:
    """Number of CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def map_serial(fn: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
    """Run the tasks one after the other in this process."""
    for i, task in enumerate(tasks):
        yield i, fn(task)


def map_processes(fn: Callable, tasks: Sequence, *, jobs: int) -> Iterator[tuple[int, object]]:
    """Run the tasks in a pool of ``jobs`` spawned worker processes.

    A worker that dies (killed, out of memory, a crash in native code) breaks the whole pool and
    every task still in it. Those tasks are then retried one by one, each in a fresh
    single-worker pool, so that only the task that kills its worker fails (with the pool error).
    """
    context = multiprocessing.get_context("spawn")

    def pool(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=n, mp_context=context, initializer=_worker_init)

    broken: list[int] = []
    with pool(min(jobs, len(tasks))) as executor:
        futures = {executor.submit(fn, task): i for i, task in enumerate(tasks)}
        for future in as_completed(futures):
            try:
                outcome = future.result()
            except BrokenProcessPool:
                broken.append(futures[future])
                continue
            yield futures[future], outcome
    if broken:
        logger.warning("a worker process died; retrying its %d task(s) one at a time",
                       len(broken))
    for i in sorted(broken):
        with pool(1) as solo:
            try:
                outcome = solo.submit(fn, tasks[i]).result()
            except BrokenProcessPool as exc:
                outcome = exc
        yield i, outcome


def map_dask(
    fn: Callable, tasks: Sequence, *, jobs: int, scheduler: str | None
) -> Iterator[tuple[int, object]]:
    """Submit one Dask task per session.

    Parameters
    ----------
    scheduler : str or None
        Address of a running scheduler (``tcp://host:8786``); without one, a ``LocalCluster`` of
        ``jobs`` single-threaded worker processes is started and closed around the run.
    """
    from distributed import Client, LocalCluster
    from distributed import as_completed as dask_as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(
            n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        if cluster is not None:
            # The workers are up but have not imported numpy yet: the thread limits still apply.
            client.run(_worker_init)
        futures = client.map(fn, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for future in dask_as_completed(futures):
            i = index[future.key]
            try:
                yield i, future.result()
            except Exception as exc:  # a lost worker or a task the scheduler gave up on
                yield i, exc
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

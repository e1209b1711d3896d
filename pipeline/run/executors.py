"""Run tasks in this process, in a local process pool, or on Dask, for the whole of one run.

:class:`Executor` starts its workers on first use and keeps them for the rest of the run, so the
session stages and the cohort's per-volunteer report pages share one pool (or one Dask client).
:meth:`Executor.map` submits every task at once and yields ``(index, outcome)`` pairs in
completion order; ``outcome`` is the function's return value or the exception that prevented the
task from returning (a dead worker process, a lost Dask worker). The functions are expected to
catch their own errors; these exceptions are infrastructure failures.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

logger = logging.getLogger("pipeline.run")

# Several worker processes on few cores: one BLAS/OpenMP thread each avoids oversubscription and
# keeps floating-point reductions identical whichever executor ran the task.
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_init() -> None:
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def default_jobs() -> int:
    """Return the number of CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Executor:
    """Where the tasks of one run execute.

    Parameters
    ----------
    kind : {"local", "dask"}
        ``local``: ``jobs`` spawned worker processes (or this process when ``jobs == 1`` or a
        map has a single task). ``dask``: a distributed cluster.
    jobs : int
        Local worker processes, or the workers of the LocalCluster started when ``scheduler`` is
        None.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``).
    """

    def __init__(self, kind: str, *, jobs: int, scheduler: str | None = None):
        self.kind = kind
        self.jobs = jobs
        self.scheduler = scheduler
        self._pool: ProcessPoolExecutor | None = None
        self._client = None
        self._cluster = None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers this executor started."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def map(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        """Submit ``fn(task)`` for every task now; yield ``(index, outcome)`` as they finish."""
        if not tasks:
            return iter(())
        if self.kind == "dask":
            return self._map_dask(fn, tasks)
        if self.jobs == 1 or len(tasks) == 1:
            return ((i, fn(task)) for i, task in enumerate(tasks))
        return self._map_processes(fn, tasks)

    # local processes ------------------------------------------------------------------------

    def _new_pool(self, n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init)

    def _map_processes(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        if self._pool is None:
            self._pool = self._new_pool(self.jobs)
        futures = {self._pool.submit(fn, task): i for i, task in enumerate(tasks)}
        return self._collect(fn, tasks, futures)

    def _collect(self, fn, tasks, futures) -> Iterator[tuple[int, object]]:
        """Yield the outcomes; retry the tasks of a broken pool one by one.

        A worker that dies (killed, out of memory, a crash in native code) breaks the pool and
        every task still in it. Those tasks are retried one by one, each in a fresh single-worker
        pool, so that only the task that kills its worker fails (with the pool error).
        """
        broken: list[int] = []
        for future in as_completed(futures):
            try:
                outcome = future.result()
            except BrokenProcessPool:
                broken.append(futures[future])
                continue
            yield futures[future], outcome
        if not broken:
            return
        logger.warning("a worker process died; retrying its %d task(s) one at a time",
                       len(broken))
        self._pool.shutdown()
        self._pool = None  # the next map starts a fresh pool
        for i in sorted(broken):
            with self._new_pool(1) as solo:
                try:
                    outcome = solo.submit(fn, tasks[i]).result()
                except BrokenProcessPool as exc:
                    outcome = exc
            yield i, outcome

    # Dask -----------------------------------------------------------------------------------

    def _map_dask(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        from distributed import as_completed as dask_as_completed

        client = self._dask_client()
        futures = client.map(fn, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}

        def collect():
            for future in dask_as_completed(futures):
                try:
                    outcome = future.result()
                except Exception as exc:  # a lost worker or a task the scheduler gave up on
                    outcome = exc
                yield index[future.key], outcome

        return collect()

    def _dask_client(self):
        if self._client is None:
            from distributed import Client, LocalCluster

            if self.scheduler is None:
                # Its nanny logs a warning for every worker it stops at close: noise on stderr.
                self._cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1,
                                             processes=True, dashboard_address=None,
                                             silence_logs=logging.ERROR)
                self._client = Client(self._cluster)
                # The workers are up but have not imported numpy yet: the limits still apply.
                self._client.run(_worker_init)
            else:
                self._client = Client(self.scheduler)
        return self._client

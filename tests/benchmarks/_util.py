"""Timing shared by the benchmarks (imported by name: ``conftest.py`` puts this folder on
``sys.path``, and running a benchmark as a script does the same)."""

from __future__ import annotations

import time


def wall_time(fn, repeats: int = 1) -> tuple[float, object]:
    """Shortest wall time of ``repeats`` calls of ``fn()`` (s), and the last call's result.

    The minimum, not the mean: on a shared machine the other runs only add time.
    """
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out

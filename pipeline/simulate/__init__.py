"""Session simulator: ground-truth limbs, the Souza (2019) stimulator, instruments, file writers.

A ground-truth leg (or arm), the stimulator and instruments, and writers of the real file formats
(``fes simulate``).

The one public entry point is :func:`simulate_cohort`; the modules hold the pieces
(``leg``, ``elbow``, ``arm``, ``stimulator``, ``instruments``, ``engine``, ``writers``, ``truth``,
``cohorts``, ``twin`` and its calibration ``calibrate``).
"""

from __future__ import annotations

__all__ = ["simulate_cohort"]


def simulate_cohort(cohort: str, out_dir, *, seed: int = 0, law: str | None = None):
    """Write a simulated cohort; see :func:`pipeline.simulate.cohorts.simulate_cohort`."""
    from pipeline.simulate.cohorts import simulate_cohort as _simulate

    return _simulate(cohort, out_dir, seed=seed, law=law)

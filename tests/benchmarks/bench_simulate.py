"""Simulator integration: all trials of a cohort side by side vs one trial at a time.

``run_batch`` integrates every trial on one 1 ms grid, vectorised over trials (a Python loop over
time steps only). The baseline is the same engine run once per trial (the cost a per-trial
simulator pays: the same loop, one element wide). Both give identical angles. 46 trials of 32 s
(the souza2019 closed-loop protocol at 30 s each). Target: ratio >= 10.

Run with ``make bench`` or ``python tests/benchmarks/bench_simulate.py``. Prints, never asserts a
time.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from _util import wall_time

from pipeline.simulate.engine import BatchSpec, run_batch
from pipeline.simulate.leg import KneeBatch, ShankParams

TS = 0.05
N_ROWS = 640
SOURCE = Path(__file__).resolve().parents[2] / "pipeline/simulate/data/souza2019_tests.csv"


def _spec(kc, tc) -> BatchSpec:
    n = len(kc)
    return BatchSpec(
        ts_s=np.full(n, TS), n_rows=np.full(n, N_ROWS, np.int64), k_on=np.full(n, 20, np.int64),
        n_stim_rows=np.full(n, 600, np.int64), closed=np.ones(n, bool), kc=np.asarray(kc),
        tc=np.asarray(tc), target_deg=np.full(n, 30.0), v_ol_vpp=np.zeros(n), ratio=np.zeros(n),
        ramp_s=np.full(n, 1.0), max_vpp=np.full(n, 242.0), delay_s=np.full(n, 0.1),
        f0=np.ones(n), fatigue_min=np.full(n, 0.5), fatigue_tau_s=np.full(n, 120.0),
        noise_deg=np.zeros((N_ROWS, n)), slip_deg=np.zeros((N_ROWS, n)), mount_deg=np.zeros(n),
        deg_per_count=np.full(n, 270 / 1024), force_noise=np.zeros((1, n)))


def test_bench_batched_simulation():
    rows = list(csv.DictReader(SOURCE.open(encoding="utf-8")))
    kc = [float(r["Kc"]) for r in rows]
    tc = [float(r["Tc"]) for r in rows]
    leg = ShankParams(b_nms=3.0, tau_act_s=1.5, m_max_nm=18.0)
    t_batch, batch = wall_time(lambda: run_batch(KneeBatch([leg] * len(kc)), _spec(kc, tc)))
    t_single, single = wall_time(lambda: [run_batch(KneeBatch([leg]), _spec([k], [t]))
                                          for k, t in zip(kc, tc, strict=True)])
    diff = max(float(np.max(np.abs(batch.angle_true_deg[:, i] - s.angle_true_deg[:, 0])))
               for i, s in enumerate(single))
    print(f"\nsimulate: {len(kc)} trials x {N_ROWS * TS:.0f} s: batched {t_batch:.2f} s, "
          f"one at a time {t_single:.2f} s, ratio {t_single / t_batch:.1f}x "
          f"(max angle difference {diff:.1e} deg; target >= 10x)")


if __name__ == "__main__":
    test_bench_batched_simulation()

"""ARX order/delay scan: ``select_arx`` against the same scan through SIPPY.

160 candidates (na, nb in 1..4, nk in 1..10, MATLAB total delay) on 10^5 samples of a
second-order plant driven by a random binary input with equation noise. Ours: the whole scan
(one QR of the largest regressor, every candidate solved from a column subset of its triangular
factor, plus each candidate's simulation fit through ``scipy.signal.lfilter``, which SIPPY's scan
does not compute). SIPPY (sippy-unipi 1.0.1): its scan ``arx.select_order_ARX`` loops over the
candidates calling ``ARX_id`` (a Python loop per sample) and ``information_criterion``. The whole
SIPPY scan takes minutes, so we time that same per-candidate work on SUBSET candidates spread over
the grid and extrapolate linearly to 160 (each candidate's cost is the same per-row loop),
and check that the coefficients agree to 1e-8. Target: ratio >= 100.

The analysis selects ARX models delay first (``select_arx_delay_first``: ARX(2, 1) over nk = 1..10,
then the 16 (na, nb) at the chosen nk, each simulated on a validation record). It is timed too,
against SIPPY's per-candidate cost on those same 26 candidates (the linear extrapolation above).

Run with ``make bench`` or ``python tests/benchmarks/bench_arx_scan.py``. Prints, never asserts a
time.
"""

from __future__ import annotations

from itertools import product

import numpy as np
from _util import wall_time
from scipy import signal

from pipeline.identify import fit_arx, select_arx
from pipeline.identify.delay_arx import select_arx_delay_first
from pipeline.identify.pooled import Experiment

N_SAMPLES = 100_000
GRID = {"na": range(1, 5), "nb": range(1, 5), "nk": range(1, 11)}
SUBSET = [(1, 1, 1), (4, 4, 10), (2, 3, 4), (3, 2, 7), (1, 4, 9), (4, 1, 2), (2, 2, 5),
          (3, 4, 8)]
REPEATS = 3


def make_data(n: int = N_SAMPLES, seed: int = 0):
    rng = np.random.default_rng(seed)
    u = np.sign(rng.standard_normal(n))
    a = [1.0, -1.5, 0.7]
    y = signal.lfilter([0.0, 0.0, 0.0, 1.0, 0.5], a, u) + signal.lfilter(
        [1.0], a, 0.1 * rng.standard_normal(n))
    return u, y


def _sippy_candidate(u, y, na, nb, nk):
    """What SIPPY's select_order_ARX does per candidate (its delay is nk - 1)."""
    from sippy_unipi.arx import ARX_id
    from sippy_unipi.functionset import information_criterion

    num, den, _, vn, _ = ARX_id(y, u, na, nb, nk - 1)
    ic = information_criterion(na + nb, y.size - max(na, nb + nk - 1), vn * 2, "AIC")
    return num, den, ic


def run(n: int = N_SAMPLES) -> dict:
    u, y = make_data(n)
    n_models = len(list(product(*GRID.values())))
    t_ours, sel = wall_time(lambda: select_arx(u, y, **GRID, dt_s=0.01), REPEATS)
    t_subset, sippy = wall_time(lambda: [_sippy_candidate(u, y, *c) for c in SUBSET])
    t_sippy = t_subset * n_models / len(SUBSET)
    worst = 0.0
    for (na, nb, nk), (num, den, _) in zip(SUBSET, sippy, strict=True):
        fit = fit_arx(u, y, na, nb, nk)
        worst = max(worst, float(np.max(np.abs(fit.a - den[: na + 1]))),
                    float(np.max(np.abs(fit.b - num[nk - 1: nk - 1 + nb]))))
    half = n // 2
    est, val = Experiment(u[:half], y[:half], 0.01), Experiment(u[half:], y[half:], 0.01)
    t_delay_first, sel_df = wall_time(
        lambda: select_arx_delay_first(est, val, nk=GRID["nk"], na=GRID["na"], nb=GRID["nb"]),
        REPEATS)
    n_df = len(sel_df.delay_scan) + len(sel_df.candidates)
    # SIPPY on the same candidates, at its per-candidate cost on the full record scaled to half.
    t_sippy_df = t_subset / len(SUBSET) * n_df * 0.5
    return {"n_samples": n, "n_models": n_models, "ours_s": t_ours, "sippy_subset_s": t_subset,
            "delay_first_s": t_delay_first, "delay_first_models": n_df,
            "delay_first_ratio": t_sippy_df / t_delay_first,
            "delay_first_best": (sel_df.plant.a.size - 1, sel_df.plant.b.size, sel_df.nk),
            "sippy_subset_models": len(SUBSET), "sippy_extrapolated_s": t_sippy,
            "ratio": t_sippy / t_ours, "max_coef_diff": worst,
            "best": (sel.best.na, sel.best.nb, sel.best.nk)}


def test_bench_arx_scan():
    r = run()
    print(f"\nARX scan, {r['n_models']} models on {r['n_samples']} samples: "
          f"ours {r['ours_s']:.3f} s (best of {REPEATS}, incl. simulation fits); SIPPY "
          f"{r['sippy_subset_s']:.1f} s for {r['sippy_subset_models']} models -> "
          f"{r['sippy_extrapolated_s']:.0f} s extrapolated linearly to {r['n_models']}; "
          f"ratio {r['ratio']:.0f}x (target >= 100x); max |coef diff| on the subset "
          f"{r['max_coef_diff']:.1e}; best (na, nb, nk) = {r['best']}")
    print(f"delay-first selection ({r['delay_first_models']} candidates on half the record, each "
          f"simulated on the other half): {r['delay_first_s']:.3f} s; SIPPY on the same "
          f"candidates ~{r['delay_first_ratio'] * r['delay_first_s']:.0f} s; ratio "
          f"{r['delay_first_ratio']:.0f}x (target >= 100x); chosen (na, nb, nk) = "
          f"{r['delay_first_best']}")


if __name__ == "__main__":
    test_bench_arx_scan()

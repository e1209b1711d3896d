"""Acceptance over 100 seeds: synthetic sessions at the simulator's noise and ADC levels.

Each session: a 5 s open-loop step, then 30 s closed-loop PI trials (the source's I-P law, on the
noisy quantised angle), 50 ms rows, 0.15 deg noise, 270/1024 deg ADC step. Targets (issue 14):
parameters within 5 % (threshold within 3 Vpp, delay within one log period) in at least 95 of
100 seeds; the ARX delay scan's nk within one sample of 1 + delay/dt, and A stable, in all 100.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.identify.delay_arx import select_arx_delay_first
from pipeline.identify.plant import FirstOrderPlant, HammersteinPlant, SecondOrderPlant
from pipeline.identify.pooled import fit_pooled
from pipeline.identify.synthetic import simulate_sessions

N = 100
DT = 0.05


def _rel(est, true):
    return np.abs(np.asarray(est) / np.asarray(true) - 1.0)


def _first_order_draws(rng):
    kp, tp, d = rng.uniform(0.2, 0.6, N), rng.uniform(0.5, 3.0, N), rng.uniform(0.05, 0.5, N)
    # PI zero on the plant's pole, crossover kept well inside the delay's phase budget.
    wc = np.minimum(0.5 / d, 2.0)
    return kp, tp, d, (wc / kp, tp, 30.0)


@pytest.fixture(scope="module")
def first_order_sessions():
    rng = np.random.default_rng(14)
    kp, tp, d, pi = _first_order_draws(rng)
    plants = [FirstOrderPlant(*x) for x in zip(kp, tp, d, strict=True)]
    return (kp, tp, d), simulate_sessions(plants, dt_s=DT, seed=1, closed_loop=(pi,))


def test_first_order_pooled_over_100_seeds(first_order_sessions):
    (kp, tp, d), sessions = first_order_sessions
    est = np.array([fit_pooled(s).plant.theta for s in sessions])
    ok = (_rel(est[:, 0], kp) < 0.05) & (_rel(est[:, 1], tp) < 0.05) & (np.abs(est[:, 2] - d) < DT)
    assert ok.sum() >= 95, f"{ok.sum()} of {N} within tolerance"


def test_arx_delay_and_stability_in_all_100(first_order_sessions):
    (_, _, d), sessions = first_order_sessions
    nk, stable = [], []
    for s, dd in zip(sessions, d, strict=True):
        sel = select_arx_delay_first(s[1], s[0], first_order_delay_s=float(dd))
        nk.append(sel.nk)
        stable.append(sel.plant is not None and sel.plant.stable)
        assert sel.arx_delay_s == pytest.approx((sel.nk - 1) * DT)
    off = np.abs(np.array(nk) - (1.0 + d / DT))
    assert np.all(off <= 1.0), f"nk off by more than one sample in {np.sum(off > 1)} seeds"
    assert all(stable)


def test_second_order_over_100_seeds():
    rng = np.random.default_rng(15)
    kp, wn = rng.uniform(0.2, 0.6, N), rng.uniform(1.5, 4.0, N)
    zeta, d = rng.uniform(0.3, 1.2, N), rng.uniform(0.05, 0.4, N)
    plants = [SecondOrderPlant(*x) for x in zip(kp, wn, zeta, d, strict=True)]
    wc = np.minimum(0.4 / d, 0.4 * wn)
    sessions = simulate_sessions(plants, dt_s=DT, seed=2,
                                 closed_loop=((wc / kp, 2 * zeta / wn, 30.0),))
    est = np.array([fit_pooled(s, "second_order").plant.theta for s in sessions])
    ok = ((_rel(est[:, 0], kp) < 0.05) & (_rel(est[:, 1], wn) < 0.05)
          & (_rel(est[:, 2], zeta) < 0.05) & (np.abs(est[:, 3] - d) < DT))
    assert ok.sum() >= 95, f"{ok.sum()} of {N} within tolerance"


def test_hammerstein_threshold_over_100_seeds():
    rng = np.random.default_rng(16)
    kp, tp, d, pi = _first_order_draws(rng)
    th = rng.uniform(20.0, 40.0, N)
    plants = [HammersteinPlant(FirstOrderPlant(*x[:3]), x[3])
              for x in zip(kp, tp, d, th, strict=True)]
    sessions = simulate_sessions(plants, dt_s=DT, seed=3, closed_loop=(pi,), ol_vpp=100.0)
    fits = [fit_pooled(s, "hammerstein") for s in sessions]
    est = np.array([f.plant.theta for f in fits])
    ok = ((_rel(est[:, 0], kp) < 0.05) & (_rel(est[:, 1], tp) < 0.05)
          & (np.abs(est[:, 2] - d) < DT) & (np.abs(est[:, 3] - th) < 3.0))
    assert ok.sum() >= 95, f"{ok.sum()} of {N} within tolerance"
    assert all(f.plant.se["threshold_vpp"] > 0 for f in fits)


def test_fatigue_trend_over_100_seeds():
    rng = np.random.default_rng(17)
    kp, tp, d, pi = _first_order_draws(rng)
    plants = [FirstOrderPlant(*x) for x in zip(kp, tp, d, strict=True)]
    # -30 % of the gain over 60 s of stimulation: -0.3 per minute.
    sessions = simulate_sessions(plants, dt_s=DT, seed=4, closed_loop=(pi, pi),
                                 drift_per_min=-0.3)
    fits = [fit_pooled(s, drift=True) for s in sessions]
    trend = np.array([f.gain_trend_per_min for f in fits])
    kp_est = np.array([f.plant.kp_deg_per_v for f in fits])
    ok = (np.abs(trend / -0.3 - 1.0) < 0.05) & (_rel(kp_est, kp) < 0.05)
    assert ok.sum() >= 95, f"{ok.sum()} of {N} within tolerance"
    # The per-minute SE covers the truth as an interval should (not a timed or tuned check).
    se = np.array([f.gain_trend_se_per_min for f in fits])
    assert np.mean(np.abs(trend + 0.3) <= 1.96 * se) >= 0.8

"""Fit percent and residual tests against direct (loop) implementations of their formulas."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal, stats

from pipeline.identify import fit_percent, input_residual_xcorr_test, whiteness_test


def test_fit_percent_definition():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, y.mean())) == pytest.approx(0.0)
    yhat = y + np.array([0.1, -0.1, 0.2, 0.0])
    expected = 100 * (1 - np.sqrt(0.06) / np.sqrt(5.0))
    assert fit_percent(y, yhat) == pytest.approx(expected)
    assert np.isnan(fit_percent(np.ones(4), np.ones(4)))
    assert np.isnan(fit_percent(y, np.array([0, np.inf, 0, 0])))


def test_ljung_box_matches_loop_formula():
    e = np.random.default_rng(0).standard_normal(300)
    res = whiteness_test(e, max_lag=10, alpha=0.05)
    ec = e - e.mean()
    n = e.size
    r = [sum(ec[t] * ec[t - k] for t in range(k, n)) / (ec @ ec) for k in range(1, 11)]
    q = n * (n + 2) * sum(rk**2 / (n - k) for k, rk in zip(range(1, 11), r, strict=True))
    assert res.statistic == pytest.approx(q, rel=1e-10)
    assert res.p_value == pytest.approx(stats.chi2.sf(q, 10))
    np.testing.assert_allclose(res.correlations, r, atol=1e-12)
    assert res.passed and res.dof == 10 and res.lags == tuple(range(1, 11))
    assert res.bound == pytest.approx(stats.norm.ppf(0.975) / np.sqrt(300))


def test_whiteness_rejects_ar_noise():
    e = signal.lfilter([1.0], [1.0, -0.6], np.random.default_rng(1).standard_normal(500))
    res = whiteness_test(e)
    assert not res.passed and res.p_value < 1e-10 and res.alpha == 0.01


def test_xcorr_white_input_statistic():
    """For a white input R_u = I, so S = N sum r_eu(tau)^2."""
    rng = np.random.default_rng(2)
    u, e = rng.standard_normal(2000), rng.standard_normal(2000)
    res = input_residual_xcorr_test(e, u, max_lag=5)
    uc, ec = u - u.mean(), e - e.mean()
    r = np.array([sum(ec[t] * uc[t - k] for t in range(k, 2000)) for k in range(6)])
    r /= np.sqrt((ec @ ec) * (uc @ uc))
    np.testing.assert_allclose(res.correlations, r, atol=1e-12)
    ru = np.array([uc[k:] @ uc[: 2000 - k] for k in range(6)]) / (uc @ uc)
    from scipy.linalg import toeplitz

    s = 2000 * r @ np.linalg.solve(toeplitz(ru), r)
    assert res.statistic == pytest.approx(s, rel=1e-8)
    assert res.dof == 6 and res.passed


def test_xcorr_detects_missed_input_dynamics():
    rng = np.random.default_rng(3)
    u = rng.standard_normal(1000)
    e = 0.5 * np.roll(u, 3) + 0.1 * rng.standard_normal(1000)
    res = input_residual_xcorr_test(e, u)
    assert not res.passed and abs(res.correlations[3]) > 0.9


def test_xcorr_constant_input_has_no_information():
    res = input_residual_xcorr_test(np.random.default_rng(4).standard_normal(100), np.ones(100))
    assert res.dof == 0 and res.p_value == 1.0 and res.passed

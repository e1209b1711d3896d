"""ARX least squares: exact recovery, covariance calibration, SIPPY cross-check, order scan."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal, stats

from pipeline.identify import (
    DELAY_CONVENTION,
    ArxFit,
    arx_validation_fit_pct,
    fit_arx,
    persistent_excitation_order,
    select_arx,
    simulate_arx,
)

# (a, b, nk): A(q) y = B(q) q^-nk u, MATLAB total delay
SYSTEMS = {
    "2nd-order-1-sample-delay": ([1.0, -1.5, 0.7], [1.0, 0.5], 1),
    "1st-order-4-sample-delay": ([1.0, -0.966], [0.066], 4),
    "3rd-order-nb3-nk2": ([1.0, -1.8, 1.07, -0.21], [0.2, -0.1, 0.05], 2),
    "fir-direct-feedthrough": ([1.0], [0.5, 0.25, 0.125], 0),
}


def _prbs(n, seed):
    return np.sign(np.random.default_rng(seed).standard_normal(n))


def _simulate(a, b, nk, u, e=None):
    """A y = B q^-nk u + e, from rest."""
    y = signal.lfilter(np.concatenate([np.zeros(nk), b]), a, u)
    if e is not None:
        y = y + signal.lfilter([1.0], a, e)
    return y


@pytest.mark.parametrize("name", list(SYSTEMS), ids=list(SYSTEMS))
def test_noise_free_recovers_coefficients(name):
    a, b, nk = SYSTEMS[name]
    u = _prbs(600, 1)
    y = _simulate(a, b, nk, u)
    fit = fit_arx(u, y, len(a) - 1, len(b), nk, dt_s=0.1)
    np.testing.assert_allclose(fit.a, a, atol=1e-8, rtol=0)
    np.testing.assert_allclose(fit.b, b, atol=1e-8, rtol=0)
    assert fit.nk == nk and fit.delay_convention == DELAY_CONVENTION
    assert "total" in fit.delay_convention and "SIPPY" in fit.delay_convention
    assert fit.fit_pct > 99.9999 and fit.fit_pred_pct > 99.9999
    assert fit.warnings == ()
    assert fit.a[0] == 1.0


def test_wrong_delay_is_not_exact():
    a, b, nk = SYSTEMS["1st-order-4-sample-delay"]
    u = _prbs(600, 2)
    y = _simulate(a, b, nk, u)
    off = fit_arx(u, y, 1, 1, 3)
    assert off.fit_pct < 99.0
    assert not off.input_residual_xcorr.passed


def test_covariance_matches_error_over_seeds():
    """sum over seeds of err^T cov^-1 err is chi-square with (seeds * d) degrees of freedom."""
    a, b, nk = SYSTEMS["2nd-order-1-sample-delay"]
    theta = np.concatenate([a[1:], b])
    d, seeds, stat = theta.size, 50, 0.0
    sigma = 0.2
    for seed in range(seeds):
        rng = np.random.default_rng(100 + seed)
        u = np.sign(rng.standard_normal(1500))
        y = _simulate(a, b, nk, u, sigma * rng.standard_normal(u.size))
        fit = fit_arx(u, y, 2, 2, 1)
        err = fit.theta - theta
        stat += float(err @ np.linalg.solve(fit.cov, err))
        assert fit.sigma2 == pytest.approx(sigma**2, rel=0.15)
    lo, hi = stats.chi2.ppf([0.001, 0.999], seeds * d)
    assert lo < stat < hi, (stat, seeds * d)


def test_covariance_is_sigma2_times_inverse_gram():
    a, b, nk = SYSTEMS["1st-order-4-sample-delay"]
    rng = np.random.default_rng(7)
    u = rng.standard_normal(400)
    y = _simulate(a, b, nk, u, 0.01 * rng.standard_normal(400))
    fit = fit_arx(u, y, 1, 1, 4)
    t = np.arange(4, 400)
    phi = np.column_stack([-y[t - 1], u[t - 4]])
    resid = y[t] - phi @ fit.theta
    sigma2 = resid @ resid / (t.size - 2)
    np.testing.assert_allclose(fit.cov, sigma2 * np.linalg.inv(phi.T @ phi), rtol=1e-9)
    assert fit.n_samples == t.size


@pytest.mark.parametrize("orders", [(2, 2, 1), (1, 1, 4), (3, 2, 2), (2, 3, 6)],
                         ids=["na2nb2nk1", "na1nb1nk4", "na3nb2nk2", "na2nb3nk6"])
def test_identical_to_sippy(orders):
    """SIPPY's delay counts only the delay beyond one sample: theta_sippy = nk - 1."""
    sippy = pytest.importorskip("sippy_unipi")
    na, nb, nk = orders
    rng = np.random.default_rng(11)
    u = rng.standard_normal(1500)
    y = _simulate([1.0, -1.2, 0.35], [0.3, 0.2], 3, u, 0.05 * rng.standard_normal(1500))
    model = sippy.system_identification(y, u, "ARX", ARX_orders=[na, nb, nk - 1], tsample=0.1)
    den = np.asarray(model.DENOMINATOR[0][0])
    num = np.asarray(model.NUMERATOR[0][0])
    ours = fit_arx(u, y, na, nb, nk, dt_s=0.1)
    np.testing.assert_allclose(ours.a, den[: na + 1], atol=1e-8, rtol=0)
    np.testing.assert_allclose(ours.b, num[nk - 1: nk - 1 + nb], atol=1e-8, rtol=0)


def test_fit_percent_labels_simulation_and_prediction():
    """A slow plant with coloured noise: 1-step prediction looks far better than simulation."""
    rng = np.random.default_rng(3)
    u = np.repeat(rng.standard_normal(100), 20)
    a, b = [1.0, -0.98], [0.02]
    y = _simulate(a, b, 1, u) + np.cumsum(rng.standard_normal(u.size)) * 0.02
    fit = fit_arx(u, y, 1, 1, 1)
    ysim = simulate_arx(fit.a, fit.b, 1, u[1:], y_init=(y[:1], u[:1]))
    from pipeline.identify import fit_percent

    assert fit.fit_pct == pytest.approx(fit_percent(y[1:], ysim), abs=1e-12)
    assert fit.fit_pred_pct > fit.fit_pct + 5
    assert "simulation" in fit.params["fit_pct"] and "1-step" in fit.params["fit_pred_pct"]


def test_constant_input_warns_in_result():
    u = np.full(800, 40.0)
    rng = np.random.default_rng(0)
    y = 0.3 * 40 + 0.1 * rng.standard_normal(800)
    fit = fit_arx(u, y, 1, 1, 1)
    assert any("poorly exciting" in w for w in fit.warnings)
    assert fit.pe_order == 1


def test_single_step_warns_in_result():
    u = np.where(np.arange(3000) >= 300, 50.0, 0.0)
    a, b = [1.0, -0.9], [0.03]
    y = _simulate(a, b, 2, u) + 0.01 * np.random.default_rng(1).standard_normal(u.size)
    fit = fit_arx(u, y, 1, 1, 2)
    assert any("poorly exciting" in w for w in fit.warnings)


def test_rich_input_does_not_warn():
    u = _prbs(3000, 4)
    fit = fit_arx(u, _simulate([1.0, -0.9], [0.03], 2, u), 1, 1, 2)
    assert not any("poorly exciting" in w for w in fit.warnings)
    assert persistent_excitation_order(u, 8) == 8


def test_whiteness_rejects_coloured_residuals():
    rng = np.random.default_rng(5)
    u = rng.standard_normal(3000)
    a, b = [1.0, -0.7], [1.0]
    white = _simulate(a, b, 1, u, 0.3 * rng.standard_normal(3000))
    assert fit_arx(u, white, 1, 1, 1).residual_whiteness.passed
    coloured = _simulate(a, b, 1, u) + signal.lfilter([1.0], [1.0, -0.95],
                                                      0.3 * rng.standard_normal(3000))
    test = fit_arx(u, coloured, 1, 1, 1).residual_whiteness
    assert not test.passed and test.p_value < 1e-6 and test.dof == 25


def test_select_arx_scan_matches_individual_fits():
    """Every candidate's criteria equal an individual fit_arx (the shared factor is exact)."""
    rng = np.random.default_rng(8)
    u = np.sign(rng.standard_normal(1200))
    a, b, nk = SYSTEMS["1st-order-4-sample-delay"]
    y = _simulate(a, b, nk, u, 0.005 * rng.standard_normal(1200))
    sel = select_arx(u, y, na=range(1, 4), nb=range(1, 4), nk=range(1, 7), dt_s=0.1)
    assert len(sel.candidates) == 3 * 3 * 6
    for row in sel.candidates:
        single = fit_arx(u, y, row["na"], row["nb"], row["nk"])
        assert row["aic"] == pytest.approx(single.aic, rel=1e-10, abs=1e-8)
        assert row["fpe"] == pytest.approx(single.fpe, rel=1e-9)
        if row["fit_pct"] is not None:
            assert row["fit_pct"] == pytest.approx(single.fit_pct, abs=1e-6)
    assert sel.best.nk == 4
    best = fit_arx(u, y, sel.best.na, sel.best.nb, sel.best.nk, dt_s=0.1)
    np.testing.assert_allclose(sel.best.theta, best.theta, atol=1e-10)
    assert sel.best.aic == min(r["aic"] for r in sel.candidates)


def test_select_arx_fpe_and_cross_validation():
    a, b, nk = SYSTEMS["2nd-order-1-sample-delay"]
    rng = np.random.default_rng(9)
    u1, u2 = rng.standard_normal(2000), rng.standard_normal(2000)
    y1 = _simulate(a, b, nk, u1, 0.05 * rng.standard_normal(2000))
    y2 = _simulate(a, b, nk, u2, 0.05 * rng.standard_normal(2000))
    sel = select_arx(u1, y1, criterion="fpe", validation=(u2, y2))
    assert sel.criterion == "fpe" and sel.best.fpe == min(r["fpe"] for r in sel.candidates)
    assert (sel.best.na, sel.best.nb, sel.best.nk) == (2, 2, 1)
    assert sel.val_fit_pct > 95.0
    assert sel.val_fit_pct == pytest.approx(arx_validation_fit_pct(sel.best, u2, y2))
    row = next(r for r in sel.candidates if (r["na"], r["nb"], r["nk"]) == (2, 2, 1))
    assert row["val_fit_pct"] == pytest.approx(sel.val_fit_pct, abs=1e-9)
    assert all(set(r) == {"na", "nb", "nk", "aic", "fpe", "fit_pct", "val_fit_pct"}
               for r in sel.candidates)


@pytest.mark.parametrize("kwargs, match", [
    ({"na": -1, "nb": 1, "nk": 1}, r"na must be an int >= 0, got -1"),
    ({"na": 1, "nb": 0, "nk": 1}, r"nb must be an int >= 1, got 0"),
    ({"na": 1, "nb": 1, "nk": 1.5}, r"nk must be an int >= 0, got 1.5"),
], ids=["na", "nb", "nk"])
def test_invalid_orders_name_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit_arx(np.ones(50), np.ones(50), **kwargs)


def test_invalid_data():
    with pytest.raises(ValueError, match="same length"):
        fit_arx(np.ones(50), np.ones(49), 1, 1, 1)
    with pytest.raises(ValueError, match="finite"):
        fit_arx(np.r_[np.ones(49), np.nan], np.ones(50), 1, 1, 1)
    with pytest.raises(ValueError, match="criterion"):
        select_arx(np.ones(50), np.ones(50), criterion="bic")


def test_result_checks_invariants():
    fit = fit_arx(_prbs(200, 0), _simulate([1.0, -0.5], [1.0], 1, _prbs(200, 0)), 1, 1, 1)
    fields = {f: getattr(fit, f) for f in fit.__dataclass_fields__}
    with pytest.raises(ValueError, match="a\\[0\\] == 1"):
        ArxFit(**{**fields, "a": np.array([2.0, -0.5])})
    with pytest.raises(ValueError, match="fit_pct must be <= 100"):
        ArxFit(**{**fields, "fit_pct": 101.0})


def test_persistent_excitation_order_of_textbook_inputs():
    assert persistent_excitation_order(np.zeros(100), 4) == 0
    assert persistent_excitation_order(np.full(100, 3.0), 4) == 1
    # a step after 10 % of N samples: order-2 eigenvalue ratio about 1/(0.9 N)
    step = np.where(np.arange(2000) >= 200, 1.0, 0.0)
    assert persistent_excitation_order(step, 4, rtol=1e-3) == 1
    assert persistent_excitation_order(step, 4, rtol=1e-4) >= 2
    # a sinusoid is PE of order 2 exactly (two spectral lines)
    sine = np.sin(0.3 * np.arange(5000))
    assert persistent_excitation_order(sine, 4, rtol=1e-3) == 2


def test_rank_deficient_regressor_reports_true_residual():
    """Constant input: the u lags are collinear; the minimum-norm fit's RSS is the real one."""
    rng = np.random.default_rng(12)
    u = np.full(400, 40.0)
    y = 0.3 * 40 + signal.lfilter([1.0], [1.0, -0.8], rng.standard_normal(400))
    fit = fit_arx(u, y, 1, 2, 1, rank_rtol=1e-6)
    assert fit.cov is None and "rank deficient" in fit.reasons["cov"]
    t = np.arange(2, 400)
    phi = np.column_stack([-y[t - 1], u[t - 1], u[t - 2]])
    theta, *_ = np.linalg.lstsq(phi, y[t], rcond=None)
    np.testing.assert_allclose(phi @ fit.theta, phi @ theta, atol=1e-8)
    rss = float((y[t] - phi @ theta) @ (y[t] - phi @ theta))
    assert fit.sigma2 == pytest.approx(rss / (t.size - 3), rel=1e-9)


@pytest.mark.parametrize("na, nb, nk", [(0, 1, 0), (2, 1, 7), (3, 4, 1), (1, 2, 0)],
                         ids=["static", "long-delay", "na3nb4", "feedthrough"])
def test_simulation_fit_equals_simulate_arx(na, nb, nk):
    from pipeline.identify import fit_percent

    rng = np.random.default_rng(13)
    u = rng.standard_normal(300)
    y = _simulate([1.0, -0.6], [0.5], 2, u, 0.3 * rng.standard_normal(300))
    fit = fit_arx(u, y, na, nb, nk)
    n0 = max(na, nk + nb - 1)
    ysim = simulate_arx(fit.a, fit.b, nk, u[n0:], y_init=(y[:n0], u[:n0]))
    assert fit.fit_pct == pytest.approx(fit_percent(y[n0:], ysim), abs=1e-10)

"""First-order-plus-dead-time fit and the source's rule, against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.identify import FirstOrderFit, fit_first_order, simulate_first_order

KP, TP, DELAY = 0.3, 0.8, 0.37  # deg/Vpp, s, s (7.4 samples at 50 ms: a fractional delay)
DT = 0.05


def _step_closed_form(t, t_on, t_off, amp, kp, tp, delay):
    """Exact response of kp e^{-delay s}/(tp s + 1) to a rectangular pulse of height amp."""
    def rise(t0):
        s = t - t0 - delay
        return np.where(s > 0, kp * amp * (1 - np.exp(-s / tp)), 0.0)
    return rise(t_on) - rise(t_off)


def _ramp_saturating(t, t_on, t_off, slope, top):
    """What a real stimulator does: ramp from switch-on, saturate, switch off."""
    return np.where((t >= t_on) & (t < t_off), np.clip((t - t_on) * slope, 0, top), 0.0)


def test_simulation_equals_closed_form_for_fractional_delay():
    t = np.arange(0, 8, DT)
    u = np.where((t >= 1) & (t < 6), 100.0, 0.0)
    np.testing.assert_allclose(simulate_first_order(u, KP, TP, DELAY, DT),
                               _step_closed_form(t, 1, 6, 100, KP, TP, DELAY), atol=1e-12)


@pytest.mark.parametrize("delay", [0.0, 0.25, DELAY, 1.03], ids=["none", "integer", "frac", "long"])
def test_exact_step_with_delay(delay):
    t = np.arange(0, 8, DT)
    u = np.where((t >= 1) & (t < 6), 100.0, 0.0)
    y = _step_closed_form(t, 1, 6, 100, KP, TP, delay)
    fit = fit_first_order(t, u, y)
    assert fit.kp == pytest.approx(KP, rel=1e-6)
    assert fit.tp == pytest.approx(TP, rel=1e-6)
    assert fit.delay == pytest.approx(delay, abs=1e-6)
    assert fit.fit_pct > 99.9999
    assert fit.warnings == () and fit.success and not fit.resampled
    assert fit.params["delay_bounds_s"] == (0.0, 2.0)


def test_rule_on_long_step_matches_first_order_theory():
    """Kp = delta theta / delta V; Tp = (t90 - t10)/2.2, i.e. Tp ln 9 / 2.2 for a first order."""
    dt = 0.01
    t = np.arange(0, 12, dt)
    u = np.where((t >= 1) & (t < 11), 80.0, 0.0)
    y = _step_closed_form(t, 1, 11, 80, KP, TP, 0.0)
    fit = fit_first_order(t, u, y, plateau_s=0.5)
    assert fit.kp_rule == pytest.approx(KP, rel=1e-4)
    assert fit.tp_rule == pytest.approx(TP * math.log(9) / 2.2, rel=1e-3)
    assert fit.t10_s == pytest.approx(TP * math.log(10 / 9), abs=dt)
    assert fit.t90_s == pytest.approx(TP * math.log(10), abs=dt)
    assert fit.delta_v_vpp == pytest.approx(80.0)
    assert fit.rule_fit_pct > 99.0
    exact = fit_first_order(t, u, y, rise_divisor=math.log(9))
    assert exact.tp_rule == pytest.approx(TP, rel=1e-3)
    assert exact.params["rise_divisor"] == math.log(9)
    rise = fit_first_order(t, u, y, kp_variant="rise")
    assert rise.kp_rule == pytest.approx(0.8 * fit.kp_rule)


def test_ramped_saturating_input():
    """The fit recovers the plant; the rule folds the ramp into Tp (why both are reported)."""
    t = np.arange(0, 9, DT)
    u = _ramp_saturating(t, 1.0, 6.0, slope=60.0, top=150.0)
    y = simulate_first_order(u, KP, TP, DELAY, DT)
    fit = fit_first_order(t, u, y)
    assert fit.kp == pytest.approx(KP, rel=1e-6)
    assert fit.tp == pytest.approx(TP, rel=1e-6)
    assert fit.delay == pytest.approx(DELAY, abs=1e-6)
    assert fit.tp_rule > 1.3 * TP
    assert fit.rule_fit_pct < fit.fit_pct


def test_noisy_data_within_tolerance_and_covariance():
    t = np.arange(0, 9, DT)
    u = _ramp_saturating(t, 1.0, 6.0, slope=60.0, top=150.0)
    clean = simulate_first_order(u, KP, TP, DELAY, DT)
    fit = fit_first_order(t, u, clean + np.random.default_rng(1).normal(0, 0.5, t.size))
    assert fit.kp == pytest.approx(KP, rel=0.02)
    assert fit.tp == pytest.approx(TP, rel=0.05)
    assert fit.delay == pytest.approx(DELAY, abs=0.05)
    std = np.sqrt(np.diag(fit.cov))
    assert np.all(np.abs(np.array([fit.kp, fit.tp, fit.delay]) - [KP, TP, DELAY]) < 4 * std)
    assert 90.0 < fit.fit_pct < 100.0


def test_irregular_sampling_is_resampled():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.03, 0.07, 180))
    u = _ramp_saturating(t, 1.0, 6.0, slope=60.0, top=150.0)
    fine = np.arange(0, t[-1] + 1, 0.001)
    y = np.interp(t, fine, simulate_first_order(
        _ramp_saturating(fine, 1.0, 6.0, 60.0, 150.0), KP, TP, DELAY, 0.001))
    fit = fit_first_order(t, u, y)
    assert fit.resampled and fit.dt_s == pytest.approx(np.median(np.diff(t)))
    assert fit.kp == pytest.approx(KP, rel=0.05)
    assert fit.tp == pytest.approx(TP, rel=0.1)
    assert fit.delay == pytest.approx(DELAY, abs=0.06)


def test_delay_at_bound_warns():
    t = np.arange(0, 10, DT)
    u = np.where(t >= 1, 100.0, 0.0)
    y = simulate_first_order(u, KP, TP, 1.5, DT)
    fit = fit_first_order(t, u, y, delay_bounds_s=(0.0, 1.0))
    assert fit.delay == pytest.approx(1.0)
    assert any("upper bound" in w for w in fit.warnings)


def test_zero_input_gives_none_with_reasons():
    t = np.arange(0, 5, DT)
    fit = fit_first_order(t, np.zeros(t.size), np.random.default_rng(0).normal(0, 0.1, t.size))
    assert fit.kp is None and fit.tp is None and fit.delay is None and fit.fit_pct is None
    assert "zero" in fit.reasons["kp"]
    assert fit.kp_rule is None and "no stimulation" in fit.reasons["kp_rule"]


def test_angle_already_up_at_onset_gives_no_rule_tp():
    t = np.arange(0, 4, DT)
    u = np.where(t >= 1, 100.0, 0.0)
    y = np.where(t >= 1, 30.0, 0.0)  # the angle moved with (not after) the stimulus
    fit = fit_first_order(t, u, y)
    assert fit.kp_rule == pytest.approx(0.3)
    assert fit.tp_rule is None and "onset" in fit.reasons["tp_rule"]


@pytest.mark.parametrize("kwargs, match", [
    ({"delay_bounds_s": (-0.1, 1.0)}, "delay_bounds_s"),
    ({"tp_bounds_s": (0.0, 1.0)}, "tp_bounds_s"),
    ({"kp_variant": "x"}, "kp_variant"),
    ({"rise_divisor": 0.0}, "rise_divisor"),
    ({"plateau_s": 0.0}, "plateau_s must be > 0 s, got 0.0"),
    ({"baseline_s": -1.0}, "baseline_s must be >= 0 s"),
], ids=["delay", "tp", "variant", "divisor", "plateau", "baseline"])
def test_invalid_parameters(kwargs, match):
    t = np.arange(0, 2, DT)
    with pytest.raises(ValueError, match=match):
        fit_first_order(t, np.ones(t.size), np.ones(t.size), **kwargs)


def test_invalid_arrays():
    t = np.arange(0, 2, DT)
    with pytest.raises(ValueError, match="strictly increasing"):
        fit_first_order(t[::-1], np.ones(t.size), np.ones(t.size))
    with pytest.raises(ValueError, match="same length"):
        fit_first_order(t, np.ones(t.size - 1), np.ones(t.size))


def test_result_checks_invariants():
    t = np.arange(0, 8, DT)
    u = np.where((t >= 1) & (t < 6), 100.0, 0.0)
    fit = fit_first_order(t, u, _step_closed_form(t, 1, 6, 100, KP, TP, DELAY))
    fields = {f: getattr(fit, f) for f in fit.__dataclass_fields__}
    with pytest.raises(ValueError, match="without a reason"):
        FirstOrderFit(**{**fields, "kp": None})
    with pytest.raises(ValueError, match="delay_bounds_s"):
        FirstOrderFit(**{**fields, "delay": 5.0})
    d = fit.to_dict()
    assert d["kp_deg_per_v"] == fit.kp and d["tp_rule_s"] == fit.tp_rule


def test_covariance_matches_error_over_seeds():
    """sum over seeds of err^T cov^-1 err for (kp, tp, delay) is chi-square with 3 * seeds dof."""
    from scipy import stats

    t = np.arange(0, 9, DT)
    u = _ramp_saturating(t, 1.0, 6.0, slope=60.0, top=150.0)
    clean = simulate_first_order(u, KP, TP, DELAY, DT)
    seeds, stat = 30, 0.0
    for seed in range(seeds):
        fit = fit_first_order(t, u, clean + np.random.default_rng(seed).normal(0, 0.5, t.size))
        err = np.array([fit.kp - KP, fit.tp - TP, fit.delay - DELAY])
        stat += float(err @ np.linalg.solve(fit.cov, err))
    lo, hi = stats.chi2.ppf([0.001, 0.999], 3 * seeds)
    assert lo < stat < hi, (stat, 3 * seeds)

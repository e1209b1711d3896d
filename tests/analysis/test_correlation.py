"""Trial correlation: Pearson on onset-aligned, resampled, truncated trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.analysis.correlation import TrialCorrelation, correlation_matrix, trial_correlation


def _traj(dt, t_end, tp, seed=None, noise=0.0, t_start=-0.5):
    t = np.round(np.arange(round(t_start / dt), round(t_end / dt) + 1) * dt, 12)
    y = 30 * (1 - np.exp(-np.clip(t, 0, None) / tp)) + 3 * np.sin(t)
    if seed is not None:
        y = y + np.random.default_rng(seed).normal(0, noise, t.size)
    return t, y


def test_pearson_of_aligned_truncated_samples():
    ta, ya = _traj(0.1, 30.0, 1.0, seed=1, noise=1.0)
    tb, yb = _traj(0.1, 45.0, 2.0, seed=2, noise=1.0)
    c = trial_correlation(ta, ya, tb, yb)
    # Grid 0, 0.1, ... up to the shorter record (30 s): the source's onset-aligned truncation.
    n = 301
    assert c.n == n and c.dt_s == pytest.approx(0.1)
    expected = np.corrcoef(ya[ta >= 0][:n], yb[tb >= 0][:n])[0, 1]
    assert c.r == pytest.approx(expected, abs=1e-12)
    assert trial_correlation(tb, yb, ta, ya).r == pytest.approx(c.r, abs=1e-15)


def test_invariant_to_gain_and_offset_and_resamples_different_periods():
    ta, ya = _traj(0.1, 20.0, 1.0)
    tb, yb = _traj(0.05, 25.0, 1.0)
    c = trial_correlation(ta, 2.5 * ya - 4.0, tb, yb)
    assert c.dt_s == pytest.approx(0.1)  # the coarser of the two periods
    assert c.n == 201
    assert c.r == pytest.approx(1.0, abs=1e-12)
    anti = trial_correlation(ta, -ya, tb, yb)
    assert anti.r == pytest.approx(-1.0, abs=1e-12)


def test_explicit_grid_and_nan_samples():
    ta, ya = _traj(0.1, 10.0, 1.0)
    ya = ya.copy()
    ya[40] = np.nan
    c = trial_correlation(ta, ya, ta, ya, dt_s=0.2)
    assert c.n == 51 and c.r == pytest.approx(1.0)


def test_undefined_cases_give_none_with_reason():
    t = np.arange(0, 50) * 0.1
    c = trial_correlation(t, np.ones(50), t, np.sin(t))
    assert c.r is None and c.reason == "a trajectory is constant over the common span"
    short = trial_correlation(t[:2], np.array([0.0, 1.0]), t, np.sin(t))
    assert short.r is None and short.n == 2
    with pytest.raises(ValueError, match="exactly one of r and reason"):
        TrialCorrelation(0.5, 10, 0.1, "both")


def test_trajectory_must_cover_onset():
    t = np.arange(10, 60) * 0.1
    with pytest.raises(ValueError, match="starts 1 s after onset"):
        trial_correlation(t, np.sin(t), t - 1.0, np.sin(t))


def test_matrix_equals_pairwise():
    trajs = {
        ("V01", "t01"): _traj(0.1, 30.0, 1.0, seed=1, noise=0.5),
        ("V01", "t02"): _traj(0.1, 32.0, 1.5, seed=2, noise=0.5),
        ("V02", "t01"): _traj(0.05, 20.0, 3.0, seed=3, noise=0.5),
        ("V02", "t02"): _traj(0.1, 95.0, 0.7, seed=4, noise=0.5),
        ("V03", "flat"): (np.arange(0, 100) * 0.1, np.zeros(100)),
    }
    keys, r, n = correlation_matrix(trajs)
    assert keys == list(trajs)
    assert r.shape == n.shape == (5, 5)
    for i, a in enumerate(keys):
        for j, b in enumerate(keys):
            c = trial_correlation(*trajs[a], *trajs[b], dt_s=0.1)
            assert n[i, j] == c.n
            if c.r is None:
                assert np.isnan(r[i, j])
            else:
                assert r[i, j] == pytest.approx(c.r, abs=1e-10)
    np.testing.assert_allclose(np.diag(r)[:4], 1.0)
    assert np.array_equal(r[:4, :4], r[:4, :4].T)


# ---------------------------------------------------------------------------------------------
# Common stimulation window, shape-only concordance, effective N (issue 16)


def _leg_trial(stim_s, relax_s=2.0, dt=0.05, tau=1.2, target=30.0, t_start=-0.5):
    """One leg's response: first-order rise to ``target`` while stimulated, then relaxation."""
    t = np.round(np.arange(round(t_start / dt), round((stim_s + relax_s) / dt) + 1) * dt, 12)
    tt = np.clip(t, 0, None)
    rise = target * (1 - np.exp(-tt / tau)) + 1.5 * np.sin(0.7 * tt)
    at_off = target * (1 - np.exp(-stim_s / tau)) + 1.5 * np.sin(0.7 * stim_s)
    relax = at_off * np.exp(-(t - stim_s) / 0.4)
    return t, np.where(t <= stim_s, rise, relax)


def test_identical_legs_stimulated_30_and_93_s_correlate_at_1_on_the_common_window():
    ta, ya = _leg_trial(30.0)
    tb, yb = _leg_trial(93.0)
    # The record-end rule sets the short trial's relaxation (30-32 s) against the long one's
    # stimulation: r drops although the legs are identical.
    old = trial_correlation(ta, ya, tb, yb)
    assert old.n == int(round(32.0 / 0.05)) + 1 and old.r < 0.9
    new = trial_correlation(ta, ya, tb, yb, window_a_s=30.0, window_b_s=93.0)
    assert new.r == pytest.approx(1.0, abs=1e-12)
    assert new.window_s == pytest.approx(30.0) and new.n == 601
    # Onset alignment: the same curves with one record starting earlier are still identical.
    early = trial_correlation(ta - 0.0, ya, tb, yb, window_a_s=93.0, window_b_s=30.0)
    assert early.r == pytest.approx(1.0, abs=1e-12)


def test_shape_concordance_sees_targets_where_pearson_cannot():
    ta, ya = _leg_trial(30.0, target=30.0)
    tb, yb = _leg_trial(30.0, target=22.0)
    same = trial_correlation(ta, ya, tb, yb, window_a_s=30.0, window_b_s=30.0,
                             target_a_deg=30.0, target_b_deg=22.0)
    # The rises are the same fraction of each target but the 1.5 deg sine is not, so r_shape is
    # Lin's coefficient of the two normalised curves, written out here.
    a = ya[(ta >= 0) & (ta <= 30.0 + 1e-9)] / 30.0
    b = yb[(tb >= 0) & (tb <= 30.0 + 1e-9)] / 22.0
    ccc = 2 * np.mean((a - a.mean()) * (b - b.mean())) / (a.var() + b.var() + (a.mean()
                                                                             - b.mean()) ** 2)
    assert same.r_shape == pytest.approx(ccc, abs=1e-12)
    # A leg at 60 % of the other's amplitude: Pearson r = 1, concordance (x, 0.6 x) closed form.
    half = trial_correlation(ta, ya, ta, 0.6 * ya, window_a_s=30.0, window_b_s=30.0,
                             target_a_deg=30.0, target_b_deg=30.0)
    x = ya[(ta >= 0) & (ta <= 30.0 + 1e-9)]
    expected = 2 * 0.6 * x.var() / (x.var() * (1 + 0.36) + (0.4 * x.mean()) ** 2)
    assert half.r == pytest.approx(1.0, abs=1e-12)
    assert half.r_shape == pytest.approx(expected, abs=1e-12) and half.r_shape < 0.9
    scaled = trial_correlation(ta, ya, ta, 0.6 * ya, window_a_s=30.0, window_b_s=30.0,
                               target_a_deg=30.0, target_b_deg=18.0)
    assert scaled.r_shape == pytest.approx(1.0, abs=1e-12)
    assert trial_correlation(ta, ya, tb, yb).notes["r_shape"] == "a target is not given"


def _bartlett_loop(a, b):
    """The Bartlett/Pyper-Peterman formula written out term by term (independent check)."""
    n = len(a)

    def acf(x, j):
        x = x - x.mean()
        return float(np.sum(x[: n - j] * x[j:]) / np.sum(x * x))

    total = sum((n - j) / n * acf(a, j) * acf(b, j) for j in range(1, n // 5 + 1))
    return min(n, 1.0 / (1.0 / n + 2.0 / n * total))


def test_effective_n_formula_white_noise_and_ar1():
    from pipeline.analysis.correlation import effective_n

    rng = np.random.default_rng(5)
    a, b = rng.normal(size=200), rng.normal(size=200)
    assert effective_n(a, b) == pytest.approx(_bartlett_loop(a, b), rel=1e-10)
    # Independent white noise: n_eff ~ n; two AR(1) with phi: n (1 - phi^2) / (1 + phi^2).
    n = 6000
    assert effective_n(rng.normal(size=n), rng.normal(size=n)) == pytest.approx(n, rel=0.15)
    phi = 0.9
    e = rng.normal(size=(2, n))
    x = np.zeros((2, n))
    for k in range(1, n):
        x[:, k] = phi * x[:, k - 1] + e[:, k]
    assert effective_n(x[0], x[1]) == pytest.approx(n * (1 - phi**2) / (1 + phi**2), rel=0.2)
    # A step response holds a few tens of independent samples, not 601 grid points.
    ta, ya = _leg_trial(30.0)
    c = trial_correlation(ta, ya, ta, ya + 0.1 * np.sin(3 * ta), window_a_s=30, window_b_s=30)
    assert c.n == 601 and 2 < c.n_eff < 60
    if c.p_eff is not None:
        from scipy import stats

        t = c.r * np.sqrt((c.n_eff - 2) / (1 - c.r**2))
        assert c.p_eff == pytest.approx(2 * stats.t.sf(t, c.n_eff - 2), rel=1e-9)


def test_pairwise_matrix_with_windows_and_targets_equals_pairwise_calls():
    from pipeline.analysis.correlation import pairwise_correlations

    trajs = {"a": _leg_trial(30.0), "b": _leg_trial(93.0, tau=2.0), "c": _leg_trial(20.0, dt=0.1),
             "d": _leg_trial(45.0, target=22.0)}
    windows = {"a": 30.0, "b": 93.0, "c": 20.0, "d": 45.0}
    targets = {"a": 30.0, "b": 30.0, "c": 30.0, "d": 22.0}
    res = pairwise_correlations(trajs, windows_s=windows, targets_deg=targets)
    assert res.dt_s == pytest.approx(0.1)
    for i, a in enumerate(res.keys):
        for j, b in enumerate(res.keys):
            c = trial_correlation(*trajs[a], *trajs[b], dt_s=0.1, window_a_s=windows[a],
                                  window_b_s=windows[b], target_a_deg=targets[a],
                                  target_b_deg=targets[b])
            assert res.n[i, j] == c.n
            assert res.window_s[i, j] == pytest.approx(c.window_s)
            assert res.r[i, j] == pytest.approx(c.r, abs=1e-10)
            assert res.r_shape[i, j] == pytest.approx(c.r_shape, abs=1e-10)
            assert res.n_eff[i, j] == pytest.approx(c.n_eff, rel=1e-9)
            if c.p_eff is None:
                assert np.isnan(res.p_eff[i, j])
            else:
                assert res.p_eff[i, j] == pytest.approx(c.p_eff, rel=1e-9)
    with pytest.raises(ValueError, match="every trajectory key"):
        pairwise_correlations(trajs, windows_s={"a": 30.0})

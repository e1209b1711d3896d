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

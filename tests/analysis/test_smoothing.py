"""Kalman/RTS smoother: fast path against filterpy, noise and q estimation, gaps, validation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from pipeline.analysis import smoothing
from pipeline.analysis.smoothing import estimate_measurement_noise, smooth_angle


def _trial(n=600, dt=0.1, noise=0.2, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    truth = 30 * (1 - np.exp(-np.clip(t - 2.0, 0, None) / 0.9)) + 2 * np.sin(t / 3)
    return t, truth, truth + rng.normal(0, noise, n)


def _simulate_cv(n, dt, q, r, seed):
    """Exact samples of the CV model itself (white acceleration of density q)."""
    rng = np.random.default_rng(seed)
    F = smoothing._transition(dt, 2)
    L = np.linalg.cholesky(smoothing._process_noise(dt, 2, q))
    x = np.zeros(2)
    out = np.empty(n)
    for k in range(n):
        x = F @ x + L @ rng.standard_normal(2)
        out[k] = x[0]
    return np.arange(n) * dt, out + rng.normal(0, np.sqrt(r), n)


CASES = {
    "cv-regular": ("cv", False, False),
    "ca-regular": ("ca", False, False),
    "cv-gaps": ("cv", True, False),
    "ca-gaps": ("ca", True, False),
    "cv-irregular": ("cv", True, True),
    "ca-irregular": ("ca", True, True),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_fast_equals_filterpy_reference(case):
    model, gaps, irregular = CASES[case]
    t, _, y = _trial(n=800)
    if gaps:
        y = y.copy()
        y[[0, 250, 251, 252, 600]] = np.nan
        y[-2:] = np.nan
    if irregular:
        t = t.copy()
        t[400:] += 0.037  # one long step, then regular again
        t[700:720] += np.linspace(0, 0.05, 20)  # a jittered stretch
    q = 40.0 if model == "cv" else 800.0
    fast = smooth_angle(t, y, model=model, q=q, r_deg2=0.04, method="fast")
    ref = smooth_angle(t, y, model=model, q=q, r_deg2=0.04, method="reference")
    # Agreement from the very first sample, not only after the transient.
    np.testing.assert_allclose(fast.angle, ref.angle, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.velocity, ref.velocity, rtol=0, atol=1e-5)
    if model == "ca":
        np.testing.assert_allclose(fast.acceleration, ref.acceleration, rtol=0, atol=1e-4)
    assert fast.loglik == pytest.approx(ref.loglik, rel=1e-9)
    assert fast.params["method_used"] == "fast" and ref.params["method_used"] == "reference"


def test_fast_path_runs_steady_state_on_long_regular_records():
    t, _, y = _trial(n=20_000, dt=0.01)
    sm = smooth_angle(t, y, q=40.0, r_deg2=0.04)
    # Only the start-up transient goes through the per-sample recursion.
    assert sm.params["exact_steps"] < 500
    ref = smooth_angle(t[:3000], y[:3000], q=40.0, r_deg2=0.04, method="reference")
    fast = smooth_angle(t[:3000], y[:3000], q=40.0, r_deg2=0.04)
    assert np.max(np.abs(fast.angle - ref.angle)) < 1e-6


@pytest.mark.parametrize("dim", [2, 3], ids=["cv", "ca"])
@pytest.mark.parametrize("ratio", [1e-8, 1e-3, 1.0, 1e5], ids=lambda v: f"qdt/r={v:g}")
def test_doubling_dare_equals_scipy(dim, ratio):
    dt, r = 0.1, 0.01
    q = ratio * r / dt ** (2 * dim - 1)
    F = smoothing._transition(dt, dim)
    Q = smoothing._process_noise(dt, dim, q)
    H = np.zeros((dim, 1))
    H[0, 0] = 1.0
    expected = scipy.linalg.solve_discrete_are(F.T, H, Q, np.array([[r]]))
    got = smoothing._solve_filter_dare(F, Q, r)
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.max(np.abs(got - expected) / scale) < 1e-11


def test_linear_recursion_equals_loop():
    rng = np.random.default_rng(3)
    M = np.array([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.05], [0.0, 0.1, 0.7]])
    G = rng.normal(size=(3, 2))
    x = rng.normal(size=(2, 50))
    v = rng.normal(size=3)
    y = np.empty((3, 50))
    prev = v
    for m in range(50):
        prev = (M @ prev if m else prev) + G @ x[:, m]
        y[:, m] = prev
    np.testing.assert_allclose(smoothing._linear_recursion(M, G, x, v), y, rtol=0, atol=1e-12)


def test_process_noise_matches_textbook_forms():
    dt, q = 0.2, 3.0
    cv = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    np.testing.assert_allclose(smoothing._process_noise(dt, 2, q), cv)
    ca = q * np.array(
        [
            [dt**5 / 20, dt**4 / 8, dt**3 / 6],
            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
            [dt**3 / 6, dt**2 / 2, dt],
        ]
    )
    np.testing.assert_allclose(smoothing._process_noise(dt, 3, q), ca)
    np.testing.assert_allclose(
        smoothing._transition(dt, 3), [[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]]
    )


def test_q_maximises_the_innovations_likelihood():
    q_true, r_true = 50.0, 0.04
    t, y = _simulate_cv(6000, 0.05, q_true, r_true, seed=11)
    sm = smooth_angle(t, y, r_deg2=r_true)
    assert sm.params["q_source"] == "max_loglik"
    assert q_true / 1.5 < sm.q < q_true * 1.5
    for factor in (0.5, 2.0):
        other = smooth_angle(t, y, r_deg2=r_true, q=sm.q * factor)
        assert other.loglik < sm.loglik


def test_smoothing_reduces_noise_and_estimates_velocity():
    t, truth, y = _trial(n=1200, dt=0.05, noise=0.3, seed=5)
    sm = smooth_angle(t, y, baseline_window=(0.0, 2.0))
    rms_raw = np.sqrt(np.mean((y - truth) ** 2))
    rms_sm = np.sqrt(np.mean((sm.angle - truth) ** 2))
    assert rms_sm < 0.5 * rms_raw
    true_velocity = np.gradient(truth, t)
    core = slice(100, -100)
    assert np.sqrt(np.mean((sm.velocity[core] - true_velocity[core]) ** 2)) < 1.5


def test_measurement_noise_from_baseline_floored_at_quantisation():
    rng = np.random.default_rng(2)
    t = np.arange(400) * 0.1
    y = 5.0 + rng.normal(0, 0.3, 400)
    y[200:] += 20.0
    r, source = estimate_measurement_noise(t, y, baseline_window=(0.0, 20.0), quantisation_deg=0.35)
    assert source == "baseline"
    # 0.3 deg of noise against a 0.35 deg step: the variance is above step^2 / 12 and is R.
    assert r == pytest.approx(np.var(y[:200], ddof=1), rel=1e-12)
    # A baseline on one count (variance 0) gets the rounding's variance.
    r1, _ = estimate_measurement_noise(t, np.full(400, 5.25), baseline_window=(0.0, 20.0),
                                       quantisation_deg=0.35)
    assert r1 == pytest.approx(0.35**2 / 12, rel=1e-12)
    # No window: robust second differences ignore the step and find the white-noise level.
    r2, source2 = estimate_measurement_noise(t, y)
    assert source2 == "second_difference"
    assert r2 == pytest.approx(0.09, rel=0.25)
    # A window with fewer than 3 samples falls back to the second differences.
    assert estimate_measurement_noise(t, y, baseline_window=(0.0, 0.15))[1] == "second_difference"
    # Noise-free data are floored, not zero.
    assert estimate_measurement_noise(t, np.zeros(400), r_min_deg2=1e-6) == (
        1e-6,
        "second_difference",
    )


def _still_baselines(sigma_counts, n_windows=20_000, n_samples=10, step=0.264, seed=0):
    """Still, quantised baselines: each at its own true angle (uniform over a count) + noise.

    Returns (true angles (n_windows, 1), quantised readings (n_windows, n_samples)), degrees;
    10 samples as the analysis' 0.5 s baseline of a 50 ms log, the twin's 0.264 deg a count.
    """
    rng = np.random.default_rng(seed)
    theta = 30.0 + rng.uniform(0.0, step, (n_windows, 1))
    noise = rng.normal(0.0, sigma_counts * step, (n_windows, n_samples))
    return theta, step * np.round((theta + noise) / step)


def _baseline_estimates(readings, step):
    t = 0.05 * np.arange(readings.shape[1])
    return np.array([estimate_measurement_noise(t, y, baseline_window=(0.0, 1.0),
                                                quantisation_deg=step)[0] for y in readings])


@pytest.mark.parametrize("sigma_counts", [0.5, 0.57, 1.0, 3.0])
def test_baseline_noise_is_the_quantised_error_variance_once_dithered(sigma_counts):
    # The known answer: the variance of reading minus true angle, by Monte Carlo over the same
    # draws, which is Widrow's sigma^2 + step^2 / 12 for a true angle uniform over a count.
    # Counting the step twice (var + step^2 / 12, the rule before) overstated it by +25, +20,
    # +7.7 and +0.9 %: beyond 4 standard errors (2.6 %) of the first three.
    step = 0.264
    theta, y = _still_baselines(sigma_counts, n_windows=10_000, step=step)
    err2 = (y - theta) ** 2
    truth = float(np.mean(err2))
    widrow = (sigma_counts * step) ** 2 + step**2 / 12
    assert truth == pytest.approx(widrow, abs=4 * np.std(err2) / np.sqrt(err2.size))
    r = _baseline_estimates(y, step)
    se = np.hypot(np.std(r) / np.sqrt(r.size), np.std(err2) / np.sqrt(err2.size))
    assert abs(np.mean(r) - truth) < 4 * se


def test_baseline_noise_at_a_third_of_a_count():
    # 0.38 count (V06/2019-05-03_left's goniometer in seed 3, docs/ACCURACY.md): a still baseline at one offset holds the quantisation
    # less the square of the rounding's mean there (0.07 % of R), and the floor at step^2 / 12
    # lifts the windows that read low: +1.8 % in the mean (Monte Carlo, 200 000 windows), 0.31 %
    # its standard error here. Counting the step twice gave +37 %.
    step = 0.264
    theta, y = _still_baselines(0.38, step=step, seed=1)
    truth = float(np.mean((y - theta) ** 2))
    bias = np.mean(_baseline_estimates(y, step)) / truth - 1.0
    assert 0.0 < bias < 0.035


def test_undithered_baseline_gets_the_rounding_variance():
    # Noise far below a count: every sample on one count, variance 0. The record misses the
    # quantisation, and step^2 / 12 is the error variance over a trial whose angle moves
    # (Widrow at sigma -> 0). The variance alone would give 0 (floored at r_min_deg2).
    step = 0.264
    theta, y = _still_baselines(0.02, n_windows=50, step=step, seed=2)
    on_one_count = np.ptp(y, axis=1) == 0
    assert on_one_count.sum() >= 45
    r = _baseline_estimates(y[on_one_count], step)
    np.testing.assert_allclose(r, step**2 / 12, rtol=1e-12)


def test_second_difference_noise_does_not_add_the_quantisation_again():
    rng = np.random.default_rng(4)
    t = 0.05 * np.arange(4000)
    moving = 30.0 + 8.0 * np.sin(2 * np.pi * t / 10.0)
    step = 0.264
    # Dithered (1 count of noise): the second differences already hold the rounding, so the
    # estimate is theirs alone, the same as without a quantisation step given.
    y = step * np.round((moving + rng.normal(0.0, step, t.size)) / step)
    r, source = estimate_measurement_noise(t, y, quantisation_deg=step)
    assert source == "second_difference"
    assert r == estimate_measurement_noise(t, y)[0] > step**2 / 12
    # Not dithered: a moving angle read without noise has second differences of 0 (MAD 0)
    # and gets the rounding's variance, the error variance of that record (to 2 %).
    y0 = step * np.round(moving / step)
    assert estimate_measurement_noise(t, y0, quantisation_deg=step)[0] == step**2 / 12
    assert np.mean((y0 - moving) ** 2) == pytest.approx(step**2 / 12, rel=0.02)


def test_nan_in_no_nan_out_and_gaps_reported():
    t, truth, y = _trial(n=300)
    y = y.copy()
    y[[0, 1]] = np.nan
    y[100:108] = np.nan
    y[-1] = np.nan
    sm = smooth_angle(t, y, q=40.0, r_deg2=0.04)
    assert np.all(np.isfinite(sm.angle)) and np.all(np.isfinite(sm.velocity))
    assert sm.gaps == ((t[0], t[1]), (t[100], t[107]), (t[-1], t[-1]))
    # Inside the gap the smoother interpolates the motion, it does not hold or drop out.
    assert np.max(np.abs(sm.angle[100:108] - truth[100:108])) < 1.0


def test_result_echoes_settings():
    t, _, y = _trial(n=200)
    sm = smooth_angle(t, y, model="ca", q=500.0, quantisation_deg=0.1, baseline_window=(0, 2))
    assert sm.params["model"] == "ca" and sm.acceleration is not None
    assert sm.params["q_source"] == "given" and sm.q == 500.0
    assert sm.params["r_source"] == "baseline"
    assert sm.params["baseline_window"] == (0, 2)
    assert sm.params["initial_sd"] == (10.0, 100.0, 1000.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"model": "cj"}, "model must be one of"),
        ({"method": "slow"}, "method must be one of"),
        ({"q": -1.0}, "q must be > 0"),
        ({"r_deg2": 0.0}, "r_deg2 must be > 0"),
        ({"initial_sd": (1.0,)}, "initial_sd needs 2"),
    ],
    ids=["model", "method", "q", "r", "initial_sd"],
)
def test_invalid_parameters_name_the_parameter(kwargs, message):
    t, _, y = _trial(n=50)
    with pytest.raises(ValueError, match=message):
        smooth_angle(t, y, **kwargs)


def test_invalid_inputs():
    t, _, y = _trial(n=50)
    with pytest.raises(ValueError, match="strictly increasing; sample 10"):
        smooth_angle(np.r_[t[:10], t[9], t[11:]], y)
    with pytest.raises(ValueError, match="equal length"):
        smooth_angle(t, y[:-1])
    with pytest.raises(ValueError, match="at least 4 finite"):
        smooth_angle(t, np.where(np.arange(50) < 47, np.nan, 1.0))


@pytest.mark.parametrize("model, q", [("cv", 1e-3), ("ca", 1e-2)], ids=["cv", "ca"])
def test_fast_equals_reference_with_poles_near_one(model, q):
    """Small q: slow steady-state poles and a long transient, where roundoff would show."""
    t, _, y = _trial(n=3000, dt=0.01, noise=0.1, seed=8)
    fast = smooth_angle(t, y, model=model, q=q, r_deg2=0.01)
    ref = smooth_angle(t, y, model=model, q=q, r_deg2=0.01, method="reference")
    assert fast.params["exact_steps"] < 2000
    np.testing.assert_allclose(fast.angle, ref.angle, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.velocity, ref.velocity, rtol=0, atol=1e-6)

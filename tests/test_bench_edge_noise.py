"""The accuracy benchmark's ``noise-limited`` cause of a crossing time, on known answers.

``_edge_cause`` in ``tests/benchmarks/bench_accuracy.py`` (docs/ACCURACY.md, "Causes") calls a
first passage, rise time or settling time noise-limited when the truth lies within our estimate
re-measured (``response_metrics``, the analysis' own definition) with the edge moved by -+ the
level uncertainty of our relative angle, widened by the tolerance. That level counts the
baseline's error, ``2 sqrt(R / 10)`` = 0.1 deg (``R = 0.025``, 10 baseline samples of 50 ms),
and the smoothed angle's own error at the crossing, two posterior SDs of the RTS smoother for
the trial's ``q`` and ``R`` (``_smoothed_sd_deg``: 0.070 deg at ``q = 20 deg^2/s^3``, checked
against filterpy's RTS smoother and the straight-line limit), in quadrature: 0.173 deg.
Synthetic trials, noise-free, target 30 deg:

- a first-order approach ``30 (1 - exp(-t))``, in the 5 % band (28.5 deg) from ln 20 = 2.996 s,
  with a dip at 20 s that leaves the band by 0.5 deg: our final entry is 20.16 s, and with the band
  edge moved by the level it stays there, so a truth of 2.996 s (the approach without the dip) is
  not explained. The rule this one replaced ("the angle within the level uncertainty of the
  edge between the two times") called it noise-limited, since our own crossing is one of them.
- the same dip leaving the band by 0.02 deg only: with the band widened by the level the final
  entry is the approach's (2.89 s), so the truth is within the range: noise-limited.
- a dip leaving the band by 0.13 deg (more than the baseline's 0.1 deg, less than 0.173 deg;
  V06/2019-05-03_left/t32 of seed 3 leaves it by 0.119 deg against 0.085 and 0.155): noise-limited,
  unexplained if the level counted the baseline alone. A first peak 0.13 deg above the 90 % level
  where the truth's stays 0.10 deg below it (seed 1's V06 t34: 0.139 against 0.085 and 0.150):
  the same for the rise time.
- a first passage on a steep rise (truth 0.5 s before ours, bracket +-0.03 s): not explained; on
  a tangent approach that tops out 0.05 deg below the target, crossing it only on a 0.1 deg bump:
  noise-limited.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.analysis.metrics import response_metrics

DT, TARGET, OFF_S = 0.05, 30.0, 30.0
R = 0.025  # the baseline's level uncertainty 2 sqrt(R / 10) = 0.1 deg
Q = 20.0  # deg^2/s^3, q dt^3 / R = 0.1 as in the souza2019 trials (25.5 and 18.4 in V06 t32, t34)
T = np.round(np.arange(-1.0, OFF_S + 1.0 + DT / 2, DT), 6)
ENTRY_S = math.log(20.0)  # 30 (1 - exp(-t)) = 28.5


def _approach(dip_deg: float) -> np.ndarray:
    """First-order approach to the target with a dip at 20 s leaving the band by ``dip_deg``."""
    theta = np.where(T > 0, TARGET * (1.0 - np.exp(-np.clip(T, 0, None))), 0.0)
    depth = theta[T == 20.0][0] - (0.95 * TARGET - dip_deg)
    return theta - depth * np.exp(-(((T - 20.0) / 0.3) ** 2))


def _reentry_s(dip_deg: float) -> float:
    """Closed-form final entry after the dip of :func:`_approach` (30 deg there to 1e-8)."""
    half = 0.05 * TARGET
    return 20.0 + 0.3 * math.sqrt(math.log((half + dip_deg) / half))


def _classified(bench, theta: np.ndarray, metric: str, truth: float):
    """The benchmark's cause for ``truth`` against our ``metric`` of the noise-free ``theta``."""

    def remeasure(target_deg=None, **metrics_params):
        target = TARGET if target_deg is None else target_deg
        return response_metrics(T, theta, np.zeros_like(T), target, 0.0, OFF_S,
                                smoothed_deg=theta, **metrics_params)

    ours = getattr(remeasure(), metric)
    tj = _trajectory(bench, theta)
    c = bench.Comparison("V/s/t01", "closed_loop", metric, truth, ours)
    found = bench._classify(c, tj, {}, TARGET, [], 0.0, OFF_S, {}, remeasure=remeasure)
    # the same comparison with the level of the baseline alone (the rule before 2026-12-17;
    # None where only one side measures it, which that rule never classified)
    alone = (None if truth is None or ours is None
             else bench._edge_cause(c, remeasure, tj.baseline_level_deg, TARGET))
    return found, alone


def _trajectory(bench, theta: np.ndarray):
    tj = bench._Trajectory({"trajectory": {"t_s": T.tolist(), "smoothed_deg": theta.tolist(),
                                           "command_vpp": [0.0] * T.size},
                            "log_period_s": DT,
                            "smoothing": {"model": "cv", "q": Q, "r": R}}, 0.5)
    assert tj.baseline_level_deg == pytest.approx(0.1)
    assert tj.level_deg == pytest.approx(math.hypot(0.1, 2 * _rts_posterior_sd(Q, R, T.size)),
                                         rel=1e-9)
    return tj


def _rts_posterior_sd(q: float, r: float, n: int) -> float:
    """filterpy's RTS smoother covariance of the angle in the middle of ``n`` samples (deg)."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.zeros((2, 1))
    kf.P = np.diag([10.0**2, 100.0**2])  # smooth_angle's default initial_sd
    kf.F = np.array([[1.0, DT], [0.0, 1.0]])
    kf.Q = q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[r]])
    means, covs, _, _ = kf.batch_filter([0.0] * n)
    _, P, _, _ = kf.rts_smoother(means, covs)
    return math.sqrt(P[n // 2, 0, 0])


def test_a_final_entry_after_a_clear_exit_is_not_noise_limited(bench_accuracy):
    r, alone = _classified(bench_accuracy, _approach(0.5), "settling_s", ENTRY_S)
    # back in the band where the dip's depth (2.0 deg below 30) falls to the half-band 1.5 deg
    assert r.ours == pytest.approx(_reentry_s(0.5), abs=0.005)
    assert r.cause == "unexplained", r
    assert alone is None


def test_a_final_entry_after_an_exit_within_the_level_is_noise_limited(bench_accuracy):
    theta = _approach(0.02)
    r, alone = _classified(bench_accuracy, theta, "settling_s", ENTRY_S)
    assert r.ours == pytest.approx(_reentry_s(0.02), abs=0.015)  # tangent: linear crossing
    assert r.cause == "noise-limited", r
    assert alone is not None  # within the baseline's level too
    # widened by the level: the approach's own entry, 30 (1 - exp(-t)) = 28.5 - level
    level = _trajectory(bench_accuracy, theta).level_deg
    assert level == pytest.approx(0.173, abs=5e-4)
    assert f"{math.log(30.0 / (1.5 + level)):.3f} .. " in r.detail
    assert f"level uncertainty {level:.3f} deg (baseline 0.100, smoother 0.141" in r.detail


def test_a_first_entry_on_a_steep_approach_is_not_noise_limited(bench_accuracy):
    r, alone = _classified(bench_accuracy, _approach(0.5), "settling_first_entry_s", ENTRY_S + 1.0)
    assert r.ours == pytest.approx(ENTRY_S, abs=0.01)
    assert r.cause == "unexplained", r
    assert alone is None


def test_a_first_passage_on_a_steep_rise_is_not_noise_limited(bench_accuracy):
    theta = np.where(T > 0, np.minimum(T / 10.0, 1.0) * 2 * TARGET, 0.0)  # 6 deg/s
    r, alone = _classified(bench_accuracy, theta, "ppm_s", 4.5)
    assert r.ours == pytest.approx(5.0)
    assert r.cause == "unexplained", r
    assert alone is None


def test_a_first_passage_on_a_tangent_approach_is_noise_limited(bench_accuracy):
    theta = np.where(T > 0, (TARGET - 0.05) * (1.0 - np.exp(-np.clip(T, 0, None) / 2.0)), 0.0)
    theta = theta + 0.1 * np.exp(-(((T - 20.0) / 0.5) ** 2))  # crosses the target at ~20 s only
    r, alone = _classified(bench_accuracy, theta, "ppm_s", 15.0)
    assert 19.0 < r.ours < 20.0
    assert r.cause == "noise-limited", r


def test_a_rise_time_far_from_the_bracket_is_not_noise_limited(bench_accuracy):
    r, alone = _classified(bench_accuracy, _approach(0.5), "rise_time_s", 3.0)
    assert r.ours == pytest.approx(math.log(9.0), abs=0.01)  # 10 % at ln(10/9), 90 % at ln 10
    assert r.cause == "unexplained", r
    assert alone is None


def test_within_tolerance_is_not_classified(bench_accuracy):
    r, alone = _classified(bench_accuracy, _approach(0.5), "settling_s", 20.1)
    assert r.cause is None


@pytest.mark.parametrize("q", [2.0, 20.0, 200.0])
def test_the_smoothers_sd_is_its_rts_posterior(bench_accuracy, q):
    # R times the smoother's response to a unit impulse at the same sample (the hat matrix's
    # diagonal) against filterpy's RTS covariance in the middle of the same record
    assert bench_accuracy._smoothed_sd_deg(q, R, DT, 201, "cv") == pytest.approx(
        _rts_posterior_sd(q, R, 201), rel=1e-6)


def test_the_smoothers_sd_in_the_straight_line_limit(bench_accuracy):
    # q -> 0: the constant-velocity smoother fits one straight line through the record; its
    # value in the middle of n samples has the variance R / n
    assert bench_accuracy._smoothed_sd_deg(1e-9, R, DT, 11, "cv") == pytest.approx(
        math.sqrt(R / 11), rel=1e-4)


def test_an_exit_beyond_the_baseline_level_within_the_smoothers_is_noise_limited(bench_accuracy):
    # V06/2019-05-03_left/t32 (seed 3): out by 0.119 deg, baseline level 0.085, with the
    # smoother's error at the crossing 0.155
    r, alone = _classified(bench_accuracy, _approach(0.13), "settling_s", ENTRY_S)
    assert r.ours == pytest.approx(_reentry_s(0.13), abs=0.015)
    assert r.cause == "noise-limited", r
    assert alone is None  # the baseline's level alone (0.1 deg) leaves the dip outside


def _peaked(peak_deg: float) -> np.ndarray:
    """A first peak of ``peak_deg`` at 2.5 s, a dip to 25.5 deg, then 30 deg from 12 s (PCHIP)."""
    from scipy.interpolate import PchipInterpolator

    knots = PchipInterpolator([0.0, 2.5, 4.0, 8.0, 12.0, OFF_S + 1.0],
                              [0.0, peak_deg, 25.5, 28.5, 30.0, 30.0])
    return np.where(T > 0, knots(np.clip(T, 0.0, None)), 0.0)


def test_a_first_peak_beyond_the_baseline_level_within_the_smoothers_is_noise_limited(
        bench_accuracy):
    # V06/2019-05-03_left/t34 (seed 1): our first peak 0.139 deg above the 90 % level, the
    # true one 0.10 below it (PCHIP keeps the peak at its knot)
    truth = response_metrics(T, _peaked(26.9), np.zeros_like(T), TARGET, 0.0, OFF_S,
                             smoothed_deg=_peaked(26.9)).rise_time_s
    assert truth > 4.0  # the true 90 % crossing is the late one
    r, alone = _classified(bench_accuracy, _peaked(27.13), "rise_time_s", truth)
    assert r.ours < 2.5  # ours crosses 27.0 deg on the first peak
    assert r.cause == "noise-limited", r
    assert alone is None
    # a peak 0.25 deg above the level is out of the bracket
    assert _classified(bench_accuracy, _peaked(27.25), "rise_time_s", truth)[0].cause \
        == "unexplained"


def test_a_held_entry_only_the_truth_has_is_noise_limited_when_the_level_lengthens_the_stay(
        bench_accuracy):
    # 0.1 deg of rise over 23 s to the band's edge at 26 s: in the band for 4 s, under the 5 s
    # hold; with the band widened by the level (0.17 deg) the stay starts on the first rise, 2.99 s
    theta = np.interp(T, [-1.0, 0.0, 3.0, 26.0, 30.0, 31.0], [0.0, 0.0, 28.4, 28.5, 28.9, 28.9])
    r, _alone = _classified(bench_accuracy, theta, "settling_held_s", 21.4)
    assert r.ours is None and r.cause == "noise-limited", r
    assert "2.9" in r.detail and "undefined s)" in r.detail


def test_a_held_entry_only_the_truth_has_on_a_steep_short_stay_is_unexplained(bench_accuracy):
    # a clear step into the band at 26.75 s: 3.25 s in it, and no edge within the level gives 5 s
    theta = np.interp(T, [-1.0, 0.0, 2.0, 26.0, 27.0, 31.0], [0.0, 0.0, 27.0, 27.0, 29.0, 29.0])
    r, _alone = _classified(bench_accuracy, theta, "settling_held_s", 20.0)
    assert r.ours is None and r.cause == "unexplained", r


def test_a_held_entry_only_we_have_is_noise_limited_when_the_level_shortens_the_stay(
        bench_accuracy):
    # in the band from 24.75 s (2 deg per s through 28.5) to the end: 5.25 s; narrowed by the
    # level the edge is crossed later, on the 0.1 deg-per-s creep, and the stay falls under 5 s
    creep = np.interp(T, [-1.0, 0.0, 2.0, 24.0, 24.75, 31.0], [0.0, 0.0, 27.0, 27.0, 28.5, 29.1])
    r, _alone = _classified(bench_accuracy, creep, "settling_held_s", None)
    assert r.ours == pytest.approx(24.75, abs=1e-6) and r.cause == "noise-limited", r
    # the same stay entered on a steep rise all the way: no edge within the level undoes it
    steep = np.interp(T, [-1.0, 0.0, 2.0, 24.0, 24.75, 31.0], [0.0, 0.0, 27.0, 27.0, 30.0, 30.0])
    r, _alone = _classified(bench_accuracy, steep, "settling_held_s", None)
    assert r.ours == pytest.approx(24.375, abs=1e-6) and r.cause == "unexplained", r

"""The accuracy benchmark's ``noise-limited`` cause of a crossing time, on known answers.

``_edge_cause`` in ``tests/benchmarks/bench_accuracy.py`` (docs/ACCURACY.md, "Causes") calls a
first passage, rise time or settling time noise-limited when the truth lies within our estimate
re-measured (``response_metrics``, the analysis' own definition) with the edge moved by -+ the
baseline's level uncertainty, widened by the tolerance. Synthetic trials, noise-free, target
30 deg, level uncertainty 0.1 deg (``R = 0.025``, 10 baseline samples of 50 ms):

- a first-order approach ``30 (1 - exp(-t))``, in the 5 % band (28.5 deg) from ln 20 = 2.996 s,
  with a dip at 20 s that leaves the band by 0.5 deg: our final entry is 20.16 s, and with the band
  edge moved by 0.1 deg it stays there, so a truth of 2.996 s (the approach without the dip) is
  not explained. The rule this one replaced ("the angle within the level uncertainty of the
  edge between the two times") called it noise-limited, since our own crossing is one of them.
- the same dip leaving the band by 0.02 deg only: with the band widened by 0.1 deg the final
  entry is the approach's (2.93 s), so the truth is within the range: noise-limited.
- a first passage on a steep rise (truth 0.5 s before ours, bracket +-0.01 s): not explained; on
  a tangent approach that tops out 0.05 deg below the target, crossing it only on a 0.1 deg bump:
  noise-limited.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.analysis.metrics import response_metrics

DT, TARGET, OFF_S = 0.05, 30.0, 30.0
R = 0.025  # level uncertainty 2 sqrt(R / 10) = 0.1 deg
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
    tj = bench._Trajectory({"trajectory": {"t_s": T.tolist(), "smoothed_deg": theta.tolist(),
                                           "command_vpp": [0.0] * T.size},
                            "log_period_s": DT, "smoothing": {"r": R}}, 0.5)
    assert tj.level_deg == pytest.approx(0.1)
    c = bench.Comparison("V/s/t01", "closed_loop", metric, truth, ours)
    return bench._classify(c, tj, {}, TARGET, [], 0.0, OFF_S, {}, remeasure=remeasure)


def test_a_final_entry_after_a_clear_exit_is_not_noise_limited(bench_accuracy):
    r = _classified(bench_accuracy, _approach(0.5), "settling_s", ENTRY_S)
    # back in the band where the dip's depth (2.0 deg below 30) falls to the half-band 1.5 deg
    assert r.ours == pytest.approx(_reentry_s(0.5), abs=0.005)
    assert r.cause == "unexplained", r


def test_a_final_entry_after_an_exit_within_the_level_is_noise_limited(bench_accuracy):
    theta = _approach(0.02)
    r = _classified(bench_accuracy, theta, "settling_s", ENTRY_S)
    assert r.ours == pytest.approx(_reentry_s(0.02), abs=0.015)  # tangent: linear crossing
    assert r.cause == "noise-limited", r
    # widened by the level: the approach's own entry, 30 (1 - exp(-t)) = 28.4 at ln(30 / 1.6)
    assert f"{math.log(30.0 / 1.6):.3f} .. " in r.detail
    assert "level uncertainty 0.100 deg" in r.detail


def test_a_first_entry_on_a_steep_approach_is_not_noise_limited(bench_accuracy):
    r = _classified(bench_accuracy, _approach(0.5), "settling_first_entry_s", ENTRY_S + 1.0)
    assert r.ours == pytest.approx(ENTRY_S, abs=0.01)
    assert r.cause == "unexplained", r


def test_a_first_passage_on_a_steep_rise_is_not_noise_limited(bench_accuracy):
    theta = np.where(T > 0, np.minimum(T / 10.0, 1.0) * 2 * TARGET, 0.0)  # 6 deg/s
    r = _classified(bench_accuracy, theta, "ppm_s", 4.5)
    assert r.ours == pytest.approx(5.0)
    assert r.cause == "unexplained", r


def test_a_first_passage_on_a_tangent_approach_is_noise_limited(bench_accuracy):
    theta = np.where(T > 0, (TARGET - 0.05) * (1.0 - np.exp(-np.clip(T, 0, None) / 2.0)), 0.0)
    theta = theta + 0.1 * np.exp(-(((T - 20.0) / 0.5) ** 2))  # crosses the target at ~20 s only
    r = _classified(bench_accuracy, theta, "ppm_s", 15.0)
    assert 19.0 < r.ours < 20.0
    assert r.cause == "noise-limited", r


def test_a_rise_time_far_from_the_bracket_is_not_noise_limited(bench_accuracy):
    r = _classified(bench_accuracy, _approach(0.5), "rise_time_s", 3.0)
    assert r.ours == pytest.approx(math.log(9.0), abs=0.01)  # 10 % at ln(10/9), 90 % at ln 10
    assert r.cause == "unexplained", r


def test_within_tolerance_is_not_classified(bench_accuracy):
    r = _classified(bench_accuracy, _approach(0.5), "settling_s", 20.1)
    assert r.cause is None

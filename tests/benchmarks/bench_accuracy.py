"""Accuracy of the whole pipeline against the simulator's ground truth (souza2019 cohort).

Generates the ``souza2019`` cohort (16 sessions, 46 closed-loop trials plus one open-loop test
per session; ``--cohort souza2019-trials``: the same protocol with every trial on a leg of its
own, ``docs/ACCURACY.md``, "On the per-trial twin") with a fixed seed into a temporary folder, runs ``fes run`` on it in a subprocess
(timed), and compares every trial of ``OUT/analysis/<volunteer>/<session>.json`` with the
session's ``truth.json``:

- response metrics (``emd_s, ppm_s, overshoot_deg, settling_s, delta_v_vpp, rise_time_s,
  steady_error_deg``) against ``trials[i].metrics``. The truth computes them with the same
  ``response_metrics`` on the noise-free angle, so a difference is the cost of the noise, the
  quantisation, the smoothing and the baseline estimate; open-loop tests have ``emd_s`` only;
- the open-loop test's first-order fit (Kp, Tp relative; delay absolute) against
  ``trials[i].first_order`` where the truth marks it ``valid`` (noise-free fit >= 90 %);
- the distribution of the replay r (recorded controller on the session's identified plant) and
  of the ARX fit % (simulation; also the cross-validation fit on the next trial);
- ``OUT/tables/trials.csv`` against analysis.json (the table must carry the same numbers);
- the **physical truth** (``trials[i].physical`` where truth.json has it): every trial's own
  first-order-plus-delay fit (Kp, Tp, delay; the open-loop test's is the session plant) against the
  leg's true transport delay, its tangent small-signal gain at the trial's operating point and the
  first-order equivalent time constant of its linearisation; and, for the open-loop tests, the
  estimator on the noise-free angle against the same physical values (what no noise reduction can
  remove: the structure of a first-order model of this leg).

Per metric it prints N compared, N measured on one side only (truth None vs ours None: a
disagreement on measurability), the median, 95th percentile and worst absolute error with its
trial, and the fraction within the issue tolerance (issues 4, 5, 6). No assertion: the numbers
are the result (``docs/ACCURACY.md``). Run with ``make bench`` or::

    python tests/benchmarks/bench_accuracy.py [--seed 3] [--cohort souza2019] [--jobs N]
    python tests/benchmarks/bench_accuracy.py --root DIR --out DIR

``--cohort`` picks the twin ``simulate_cohort`` writes (``souza2019``, the default, or
``souza2019-trials``). ``--root`` / ``--out`` reuse an existing cohort and run (no generation,
no run); the cohort and seed printed are then truth.json's, whatever ``--cohort`` says.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.constants import SOUZA2019_COHORTS

SEED = 3

# Issue tolerances. Kp and Tp are relative (fraction of the truth), the rest absolute.
TOLERANCES = {
    "emd_s": 0.15,
    "ppm_s": 0.1,
    "overshoot_deg": 0.5,
    "settling_s": 0.5,
    "delta_v_vpp": 2.0,
    "rise_time_s": None,
    "steady_error_deg": None,
    "kp_deg_per_v": 0.10,
    "tp_s": 0.15,
    "delay_s": 0.15,
    # Compared only where truth.json has them (OPTIONAL_METRICS).
    "overshoot_first_peak_deg": 0.5,
    "settling_first_entry_s": 0.5,
    "settling_held_s": 0.5,
    "delta_v_measured_vpp": None,
    "late_oscillation_s": None,
}
# No issue gives a tolerance for these two; these values only decide which trials are listed and
# explained (printed as "review" thresholds, never as acceptance).
REVIEW = {"rise_time_s": 0.1, "steady_error_deg": 0.5, "late_oscillation_s": 0.5,
          "delta_v_measured_vpp": 2.0}
RELATIVE = ("kp_deg_per_v", "tp_s")
RESPONSE_METRICS = ("emd_s", "ppm_s", "overshoot_deg", "settling_s", "delta_v_vpp",
                    "rise_time_s", "steady_error_deg")
#: Metrics scored only where truth.json's ``trials[i].metrics`` has them (the source's UM, the
#: first settling, the held settling (the source's TA), the measured ΔV the source compares, the
#: late oscillation).
OPTIONAL_METRICS = ("overshoot_first_peak_deg", "settling_first_entry_s", "settling_held_s",
                    "delta_v_measured_vpp", "late_oscillation_s")
FIT_METRICS = ("kp_deg_per_v", "tp_s", "delay_s")
UNITS = {"emd_s": "s", "ppm_s": "s", "overshoot_deg": "deg", "settling_s": "s",
         "delta_v_vpp": "V", "rise_time_s": "s", "steady_error_deg": "deg",
         "kp_deg_per_v": "rel", "tp_s": "rel", "delay_s": "s",
         "overshoot_first_peak_deg": "deg", "settling_first_entry_s": "s",
         "settling_held_s": "s", "delta_v_measured_vpp": "V", "late_oscillation_s": "s"}
REPLAY_R_MIN = 0.95
#: Largest clock error of a capture (our alignment offset minus the truth's, s) under which the
#: ``capture clock`` cause of a measured voltage rise applies (:func:`_burst_timing_cause`). The
#: alignment matches the burst envelope to the logged command, so it puts the capture on the
#: command's clock: it cannot see the stimulator's latency from a command to its bursts (5-30 ms
#: on the twin, recorded by neither file) and resolves the offset only to the plateau where the
#: bursts fall in the same log rows (10 ms for 50 ms rows and 20 ms bursts). Two burst periods
#: cover both; a larger error is a failed alignment, not this limit.
CAPTURE_CLOCK_MAX_S = 0.04
#: Our first-order keys -> the keys of ``truth.json``'s ``trials[i].physical``.
PHYSICAL = {"kp_deg_per_v": "kp_deg_per_v", "tp_s": "tp_equivalent_s", "delay_s": "delay_s"}


@dataclass(frozen=True)
class Comparison:
    """One metric of one trial: truth, ours, and the reason when ours is None."""

    trial: str
    kind: str
    metric: str
    truth: float | None
    ours: float | None
    reason: str | None = None
    cause: str | None = None
    detail: str = ""

    @property
    def error(self) -> float | None:
        """Absolute error (relative for Kp, Tp); None unless both sides are measured."""
        if self.truth is None or self.ours is None:
            return None
        if self.metric in RELATIVE:
            return abs(self.ours - self.truth) / abs(self.truth)
        return abs(self.ours - self.truth)


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _tolerance(metric: str) -> float:
    tol = TOLERANCES[metric]
    return REVIEW[metric] if tol is None else tol


def _smoothed_sd_deg(q: float, r: float, dt_s: float, n_samples: int, model: str = "cv") -> float:
    """Posterior SD of the smoothed angle in the middle of a regular record, degrees.

    The Kalman/RTS smoother (``pipeline.analysis.smoothing``) is linear in the measurements for
    a given ``q`` and ``R``, and its response at a sample to that sample's own measurement is
    ``P_s / R`` (the diagonal of the hat matrix of a linear Gaussian smoother), so ``P_s`` is
    ``R`` times its response to a unit impulse there. It is computed with the analysis' own
    ``smooth_angle`` on ``n_samples`` samples ``dt_s`` apart (a trial's length and log period),
    impulse in the middle: the steady state wherever the smoother's memory is shorter than half
    the record (a few samples on the souza2019 trials), as at a crossing in mid-trial.

    Parameters
    ----------
    q : float
        Process-noise spectral density, deg^2/s^3 ("cv") or deg^2/s^5 ("ca").
    r : float
        Measurement-noise variance R, deg^2.
    dt_s : float
        Sampling period, seconds.
    n_samples : int
        Record length, samples (>= 5).
    model : {"cv", "ca"}
        The smoother's kinematic model.

    Returns
    -------
    float
        ``sqrt(P_s[0, 0])``, degrees.
    """
    from pipeline.analysis.smoothing import smooth_angle

    mid = n_samples // 2
    impulse = np.zeros(n_samples)
    impulse[mid] = 1.0
    w = smooth_angle(dt_s * np.arange(n_samples), impulse, model=model, q=q, r_deg2=r).angle
    return math.sqrt(r * float(w[mid]))


class _Trajectory:
    """A trial's analysis.json trajectory (onset-relative grid) and the level uncertainty.

    ``level_deg``: two standard errors of our relative angle (smoothed angle minus baseline) at
    a crossing, ``2 sqrt(R / n_pre + P_s)``: the baseline, averaged over the ``n_pre``
    pre-stimulus samples (``baseline_level_deg`` = ``2 sqrt(R / n_pre)`` alone), and the
    smoothed angle at the crossing itself, ``P_s`` the smoother's posterior variance there
    (:func:`_smoothed_sd_deg`, ``smoother_sd_deg``), with the trial's own ``R`` and ``q``. The
    two are independent for a crossing more than the smoother's memory (a few samples) after
    the baseline window; both come from the goniometer's white noise and quantisation (docs/
    ACCURACY.md, "Causes").
    """

    def __init__(self, trial_doc: dict, baseline_s: float):
        tj = trial_doc["trajectory"]
        self.t = np.array(tj["t_s"], float)
        self.theta = np.array(tj["smoothed_deg"], float)
        self.u = np.array(tj["command_vpp"], float)
        dt = float(trial_doc["log_period_s"])
        n_pre = max(1, int(round(baseline_s / dt)))
        sm = trial_doc["smoothing"]
        r = float(sm["r"])
        self.baseline_level_deg = 2.0 * math.sqrt(r / n_pre)
        self.smoother_sd_deg = _smoothed_sd_deg(float(sm["q"]), r, dt, self.t.size,
                                                sm["model"])
        self.level_deg = 2.0 * math.sqrt(r / n_pre + self.smoother_sd_deg**2)

    def parts_text(self) -> str:
        """The two parts of ``level_deg`` (two standard errors each), for a cause's detail."""
        return (f" (baseline {self.baseline_level_deg:.3f}, smoother "
                f"{2.0 * self.smoother_sd_deg:.3f}, in quadrature)")

    def first_up(self, level: float) -> float | None:
        """First up-crossing of ``level`` after onset, interpolated (s)."""
        i = np.flatnonzero((self.t >= 0) & (self.theta >= level))
        if i.size == 0:
            return None
        k = int(i[0])
        if k == 0 or self.t[k - 1] < 0:
            return float(max(self.t[k], 0.0))
        y0, y1 = self.theta[k - 1], self.theta[k]
        return float(self.t[k - 1] + (level - y0) / (y1 - y0) * (self.t[k] - self.t[k - 1]))


def _threshold_shift(tj: _Trajectory, h_ours: float, h_truth: float) -> float | None:
    """Time our smoothed angle takes from the truth's onset threshold to ours (s)."""
    if abs(h_ours - h_truth) <= 1e-3:
        return 0.0
    a, b = tj.first_up(h_truth), tj.first_up(h_ours)
    return None if a is None or b is None else b - a


def _emd_cause(c: Comparison, tj: _Trajectory, m: dict, truth_h: float) -> Comparison | None:
    """The EMD causes of :func:`_classify` (threshold shift, noise-limited), or None."""
    from dataclasses import replace

    h = float(m.get("emd_threshold_deg") or 0.5)
    shift = _threshold_shift(tj, h, truth_h)
    if shift:
        left = abs(c.ours - shift - c.truth)
        if left <= TOLERANCES["emd_s"]:
            return replace(c, cause="emd threshold", detail=(
                f"h {h:.2f} deg vs the truth's {truth_h:.2f}: angle takes {shift:.3f} s "
                f"between them; error at the truth's threshold {left:.3f} s"))
    lo = tj.first_up(min(h, truth_h) - tj.level_deg)
    hi = tj.first_up(max(h, truth_h) + tj.level_deg)
    tol = TOLERANCES["emd_s"]
    if lo is not None and hi is not None and lo - tol <= c.truth <= hi + tol:
        return replace(c, cause="noise-limited", detail=(
            f"truth within the times our angle takes to cross both thresholds -+ the level "
            f"uncertainty {tj.level_deg:.3f} deg{tj.parts_text()} ({lo:.3f}-{hi:.3f} s)"))
    return None


#: Crossing-time metrics whose ``noise-limited`` cause is decided by re-measuring with the
#: definition's edge moved by the level uncertainty (:func:`_edge_cause`).
EDGE_METRICS = ("ppm_s", "rise_time_s", "settling_s", "settling_first_entry_s",
                "settling_held_s")


def _edge_bracket(metric: str, remeasure, level_deg: float, target: float):
    """Our estimate with the definition's edge moved by -level and +level (s; None: undefined).

    The edge: the target (first passage), the 10 % and 90 % levels (rise time: both moved so
    the rise is shortest, then longest) or the settling band's half-width (final, first and
    held entry: widened, then narrowed). Returns (edge moved to make the time earlier, later).
    """
    p = remeasure().params
    if metric == "ppm_s":
        return tuple(remeasure(target_deg=target + d).ppm_s for d in (-level_deg, level_deg))
    if metric == "rise_time_s":
        d = level_deg / target
        lo, hi = p["rise_limits"]
        short = (min(lo + d, hi), max(hi - d, lo + d))
        long = (max(lo - d, 1e-6), min(hi + d, 1.0))
        return tuple(remeasure(rise_limits=lim).rise_time_s for lim in (short, long))
    band = p["settling_band"] * target
    wide = min(band + level_deg, 0.999 * target) / target
    narrow = max(band - level_deg, 1e-6 * target) / target
    return tuple(getattr(remeasure(settling_band=b), metric) for b in (wide, narrow))


def _edge_cause(c: Comparison, remeasure, level_deg: float, target: float,
                parts: str = "") -> Comparison | None:
    """The noise-limited cause of a crossing-time metric (:data:`EDGE_METRICS`), or None.

    ``remeasure(target_deg=None, **metrics_params)`` computes our metrics again, as the
    analysis does, with the trial's target or ``[metrics]`` parameters replaced. With the
    definition's edge moved by -+ the level uncertainty ``level_deg`` (:class:`_Trajectory`:
    the baseline's and the smoothed angle's own error at the crossing; ``parts`` describes
    it in the detail) our estimate spans a range
    (:func:`_edge_bracket`; an estimate undefined at a moved edge leaves that side open): the
    crossing is noise-limited when the truth lies within it, widened by the tolerance (as
    ``tests/analysis/test_cohort_accuracy.py`` accepts it). None without ``remeasure`` or
    when it does not reproduce our estimate. (It replaces "the angle within the level
    uncertainty of the edge between the two times", which our own crossing of the edge, at
    one of the two times, always met.)
    """
    from dataclasses import replace

    if c.ours is None or not _reproduces(c, remeasure):
        return None
    early, late = _edge_bracket(c.metric, remeasure, level_deg, target)
    lo = -math.inf if early is None else early
    hi = math.inf if late is None else late
    lo, hi = min(lo, hi, c.ours), max(lo, hi, c.ours)
    tol = _tolerance(c.metric)
    if not lo - tol <= c.truth <= hi + tol:
        return None
    what = {"ppm_s": "target", "rise_time_s": "10 % and 90 % levels"}.get(c.metric, "band edge")
    return replace(c, cause="noise-limited", detail=(
        f"truth within ours with the {what} moved by -+ the level uncertainty "
        f"{level_deg:.3f} deg{parts} ({_span_text(early, late)} s)"))


def _reproduces(c: Comparison, remeasure) -> bool:
    """Whether ``remeasure()`` gives our estimate back (both undefined, or equal to 1e-6)."""
    if remeasure is None:
        return False
    again = getattr(remeasure(), c.metric)
    if again is None or c.ours is None:
        return again is None and c.ours is None
    return math.isclose(again, c.ours, rel_tol=0.0, abs_tol=1e-6)


def _span_text(early, late) -> str:
    """The bracket of :func:`_edge_bracket` as text, an undefined side as "undefined"."""
    return " .. ".join("undefined" if x is None else f"{x:.3f}" for x in (early, late))


def _one_sided_held_cause(c: Comparison, remeasure, level_deg: float, target: float,
                          parts: str = "") -> Comparison | None:
    """The noise-limited cause of a held entry only one side measures, or None.

    The held entry is undefined where the angle never stays ``settled_hold_s`` in the band: a
    stay that the band's edge, moved by -+ the level uncertainty, lengthens past the hold or
    shortens below it. Undefined counts as later than any time (not settled within the record),
    so our estimates with the edge moved span [earliest defined, +inf) when one of them, or
    ours, is undefined: the comparison is noise-limited when the side that is undefined on one
    side is defined at a moved edge (ours None: some moved estimate brackets the truth from
    below, within the tolerance) or the side that is defined becomes undefined (truth None).
    """
    from dataclasses import replace

    if not _reproduces(c, remeasure):
        return None
    early, late = _edge_bracket(c.metric, remeasure, level_deg, target)
    moved = [x for x in (early, late) if x is not None]
    if c.ours is None:
        ok = bool(moved) and min(moved) - _tolerance(c.metric) <= c.truth
    else:
        ok = len(moved) < 2
    if not ok:
        return None
    return replace(c, cause="noise-limited", detail=(
        f"held entry {'undefined' if c.ours is None else 'defined'} on our side, "
        f"{'defined' if c.ours is None else 'undefined'} with the band edge moved by -+ the level "
        f"uncertainty {level_deg:.3f} deg{parts} ({_span_text(early, late)} s)"))


@dataclass(frozen=True)
class _Capture:
    """A trial's measured agonist bursts on our trial clock, and the electrode's true clock.

    ``t_s``, ``vpp``: burst onsets (our trial clock) and amplitudes as the MCAP holds them;
    ``end_s``: end of the capture (our clock); ``our_offset_s`` / ``true_offset_s``: our alignment
    offset and truth.json's ``scope.alignment_offset_s``; ``first_burst_s``: the electrode's first
    burst on the trial clock (``scope.first_burst_trial_s``); ``burst_hz``; ``silence_periods``:
    the ``[metrics] envelope_silence_periods`` of the run.
    """

    t_s: np.ndarray
    vpp: np.ndarray
    end_s: float
    our_offset_s: float
    true_offset_s: float
    first_burst_s: float
    burst_hz: float
    silence_periods: float


def _burst_timing_cause(c: Comparison, cap: _Capture, ppm: Comparison, on_s: float,
                        off_s: float) -> Comparison | None:
    """The ``capture clock`` or ``follows ppm`` cause of a measured voltage rise, or None.

    The measured rise reads one burst at the first passage and the last burst before the end
    of stimulation. Our bursts carry our alignment's clock, which is the command's clock within
    the alignment plateau, not the electrode's (:data:`CAPTURE_CLOCK_MAX_S`), and each onset is
    the first capture sample of its burst (up to one sample early). Where the amplitude changes
    within a burst period of a read time (the command swings at the first passage; bursts of
    one command differ by the electrode's burst-to-burst variation), a few milliseconds of
    clock, or the first-passage error, read another burst. Our own amplitudes are put at the
    electrode's burst times (truth.json's first burst plus ``k / burst_hz``, each to the
    nearest) and read as the analysis reads them (``held_envelope``, then the held
    difference). ``capture clock``: read at our first passage they give the truth's rise
    within tolerance, so the burst times alone make the difference. ``follows ppm``: they give
    it only at the truth's first passage, so the rest is where our first passage falls among
    the bursts. Neither when the alignment is further than :data:`CAPTURE_CLOCK_MAX_S` off (a
    failed alignment) or the amplitudes themselves disagree.
    """
    from dataclasses import replace

    from pipeline.analysis.metrics import _held_difference
    from pipeline.ingest.envelope import held_envelope

    clock_s = cap.our_offset_s - cap.true_offset_s
    if c.truth is None or c.ours is None or ppm.truth is None or ppm.ours is None \
            or abs(clock_s) > CAPTURE_CLOCK_MAX_S or cap.t_s.size == 0:
        return None
    k = np.rint((cap.t_s - clock_s - cap.first_burst_s) * cap.burst_hz)
    if np.any(np.diff(k) <= 0):
        return None  # two of our bursts on one electrode burst: not a clock shift
    ht, hv = held_envelope(cap.first_burst_s + k / cap.burst_hz, cap.vpp, burst_hz=cap.burst_hz,
                           end_s=cap.end_s - clock_s, silence_periods=cap.silence_periods)
    ours_t, truth_t = (_held_difference(ht, hv, on_s + x, off_s, "envelope", {}, c.metric)
                       for x in (ppm.ours, ppm.truth))
    tol = _tolerance(c.metric) + 1e-12
    read = (f"our bursts at the electrode's times read {ours_t:.3f} V at our first passage, "
            f"{truth_t:.3f} V at the truth's" if None not in (ours_t, truth_t) else "")
    clock = f"alignment {1e3 * clock_s:+.1f} ms off the electrode's clock"
    if ours_t is not None and abs(ours_t - c.truth) <= tol:
        return replace(c, cause="capture clock", detail=f"{clock}; {read}")
    if truth_t is not None and abs(truth_t - c.truth) <= tol:
        return replace(c, cause="follows ppm", detail=(
            f"first-passage error {ppm.error:.3f} s; {read} ({clock})"))
    return None


def _delta_v_cause(c: Comparison, tj: _Trajectory, related: dict, capture, on_s: float,
                   off_s: float) -> Comparison | None:
    """The ``follows ppm`` and ``capture clock`` causes of a two-sided voltage rise, or None."""
    from dataclasses import replace

    ppm = related.get("ppm_s")
    if ppm is None or ppm.truth is None or ppm.ours is None:
        return None
    if c.metric == "delta_v_measured_vpp":
        cap = None if capture is None else capture()
        return None if cap is None else _burst_timing_cause(c, cap, ppm, on_s, off_s)
    held = [tj.u[max(int(np.searchsorted(tj.t, x, side="right")) - 1, 0)]
            for x in (ppm.truth, ppm.ours)]
    jump = abs(held[1] - held[0])
    if abs(jump - c.error) <= 0.01 + 1e-6 * abs(c.truth):
        why = ppm.cause or "within tolerance"
        return replace(c, cause="follows ppm", detail=(
            f"first-passage error {ppm.error:.3f} s ({why}); the held command differs "
            f"by {jump:.2f} V between the two times"))
    return None


def _classify(c: Comparison, tj: _Trajectory, m: dict, target: float | None, slips: list,
              on_s: float, off_s: float, related: dict, truth_h: float = 0.5,
              capture=None, remeasure=None) -> Comparison:
    """Attach the cause of an out-of-tolerance or one-sided comparison (None when fine).

    Causes: ``slip`` (a goniometer slip, listed in truth.json, falls inside what the metric
    reads: the recording is no longer the angle); ``noise-limited`` (a crossing time the data
    do not fix: with the definition's edge moved by -+ the level uncertainty of our relative
    angle (``tj.level_deg``: the baseline's and the smoother's own error at the crossing) our
    estimate spans the truth, :func:`_edge_cause`, which calls ``remeasure``; for EMD, the
    truth within the times our angle takes to cross both thresholds -+ that uncertainty; a
    one-sided comparison whose peak or end is within it of the edge); ``emd threshold`` (the truth's onset
    threshold differs from ours, ``max(0.5, 3 sigma)`` of the recording: a truth.json without
    ``emd_threshold_deg`` used 0.5 deg, sigma being 0 on the noise-free angle; the error is the
    time our angle takes between the two levels); ``follows ppm`` (delta V reads the command held at the
    first passage: within the first-passage error the command moves by the difference);
    ``capture clock`` (the measured delta V: our bursts at the electrode's burst times give the
    truth's rise; at the truth's first passage only: ``follows ppm``, :func:`_burst_timing_cause`). ``capture`` is a callable returning the
    trial's :class:`_Capture` (or None), called only for a measured delta V left unexplained;
    ``remeasure`` (:func:`_remeasurer`) only for a crossing time out of tolerance.
    """
    from dataclasses import replace

    tol = _tolerance(c.metric)
    one_sided = (c.truth is None) != (c.ours is None)
    if not one_sided and (c.error is None or c.error <= tol + 1e-12):
        return c
    rel = [s - on_s for s in slips if on_s <= s <= off_s]
    ref = max(v for v in (c.truth, c.ours, 0.0) if v is not None)
    if rel:
        reads_to = {"emd_s": ref + 0.2, "ppm_s": ref, "rise_time_s": ref}.get(c.metric, math.inf)
        if min(rel) <= reads_to:
            return replace(c, cause="slip", detail=f"slip at {min(rel):.2f} s after onset")
    if c.metric == "emd_s" and c.ours is not None and c.truth is not None:
        found = _emd_cause(c, tj, m, truth_h)
        if found is not None:
            return found
    if target is not None and c.metric in EDGE_METRICS and (
            not one_sided or c.metric == "settling_held_s"):
        rule = _one_sided_held_cause if one_sided else _edge_cause
        found = rule(c, remeasure, tj.level_deg, target, tj.parts_text())
        if found is not None:
            return found
    if one_sided and target is not None:
        window = tj.theta[(tj.t >= 0) & (tj.t <= off_s - on_s)]  # the last sample at offset too
        if c.metric in ("ppm_s", "overshoot_deg", "overshoot_first_peak_deg", "delta_v_vpp",
                        "delta_v_measured_vpp") and window.size \
                and abs(float(window.max()) - target) <= tj.level_deg:
            return replace(c, cause="noise-limited", detail="peak within the level uncertainty "
                           "of the target")
        if c.metric == "settling_s" and window.size \
                and abs(abs(float(window[-1]) - target) - 0.05 * target) <= tj.level_deg:
            return replace(c, cause="noise-limited", detail="end of stimulation within the level "
                           "uncertainty of the band edge")
        # A first entry one side sees and the other does not: an approach that tops out at the
        # band's lower edge (the twin's tangential approaches to targets it misses).
        if c.metric == "settling_first_entry_s" and window.size \
                and abs(float(window.max()) - 0.95 * target) <= tj.level_deg:
            return replace(c, cause="noise-limited", detail="peak within the level uncertainty "
                           "of the band's lower edge")
    if c.metric in ("delta_v_vpp", "delta_v_measured_vpp") and not one_sided:
        found = _delta_v_cause(c, tj, related, capture, on_s, off_s)
        if found is not None:
            return found
    return replace(c, cause="unexplained")


def _capture_reader(mcap: Path, tt: dict, mine: dict, metrics_params: dict):
    """A callable reading the trial's :class:`_Capture` from its MCAP (None without one)."""

    def read() -> _Capture | None:
        from pipeline.store import read_session

        scope = tt.get("scope") or {}
        offset = (mine.get("alignment") or {}).get("offset_s")
        if not mcap.exists() or offset is None or "first_burst_trial_s" not in scope:
            return None
        session = read_session(mcap, trials=[tt["id"]])
        trial = session.trials[tt["id"]]
        env = trial.envelope
        rows = env[env["muscle"] == trial.agonist] if not env.empty else env
        end = trial.capture_end_s
        if rows.empty or end is None:
            return None
        return _Capture(rows["t_s"].to_numpy(float), rows["vpp"].to_numpy(float), float(end),
                        float(offset), float(scope["alignment_offset_s"]),
                        float(scope["first_burst_trial_s"]), session.stimulator("burst_hz"),
                        float(metrics_params["envelope_silence_periods"]))

    return read


def _remeasurer(mcap: Path, trial_id: str, params: dict):
    """A callable re-measuring the trial's metrics as the analysis does (None without its MCAP).

    ``remeasure(target_deg=None, **metrics_params)`` returns the
    :class:`~pipeline.analysis.metrics.ResponseMetrics` of ``pipeline.analyze`` on the trial
    read back from the run's MCAP, with the run's ``params`` and the given ``[metrics]``
    parameters (or the target) replaced; the trial is prepared (onset, smoothing) once.
    """
    if not mcap.exists():
        return None
    prepared = []

    def remeasure(target_deg: float | None = None, **metrics_params):
        from pipeline.analyze import _metrics, _Prepared
        from pipeline.store import read_session

        if not prepared:
            session = read_session(mcap, trials=[trial_id])
            prepared.append(_Prepared(session.trials[trial_id], session, params))
        moved = {**params, "metrics": {**params["metrics"], **metrics_params}}
        return _metrics(prepared[0], moved, target_deg=target_deg)

    return remeasure


def compare_cohort(root: Path, out: Path) -> tuple[list[Comparison], list[dict]]:
    """Every compared metric, and one record per trial (replay r, ARX fit, slips).

    Sessions are the folders under ``root`` holding ``truth.json``; the analysis document is
    ``out/analysis/<volunteer>/<session folder>.json`` (a missing one raises: the run failed).
    """
    rows: list[Comparison] = []
    extras: list[dict] = []
    for truth_path in sorted(Path(root).rglob("truth.json")):
        truth = _load(truth_path)
        doc_path = Path(out) / "analysis" / truth["volunteer"] / f"{truth_path.parent.name}.json"
        doc = _load(doc_path)
        ours = {t["trial"]: t for t in doc["trials"]}
        for tt in truth["trials"]:
            name = f"{truth['volunteer']}/{truth_path.parent.name}/{tt['id']}"
            mine = ours.get(tt["id"])
            if mine is None:
                raise AssertionError(f"{doc_path}: trial {tt['id']!r} missing")
            kind = tt["kind"]
            m = mine.get("metrics") or {}
            reasons = m.get("reasons") or {}
            tj = _Trajectory(mine, float(doc["params"]["metrics"]["baseline_s"]))
            slips = [sl["t_s"] for sl in tt.get("slips", ())]
            truth_h = float(tt.get("emd_threshold_deg", 0.5))
            on_s, off_s = float(tt["stim_on_s"]), float(tt["stim_off_s"])
            truth_metrics = dict(tt["metrics"])
            if (tt.get("measured") or {}).get("delta_v_vpp") is not None:
                # Since 7df5b3e the measured voltage rise is kept apart in trials[].measured.
                truth_metrics["delta_v_measured_vpp"] = tt["measured"]["delta_v_vpp"]
            names = ("emd_s",) if kind == "open_loop" else (
                *RESPONSE_METRICS, *(k for k in OPTIONAL_METRICS if k in truth_metrics))
            related: dict[str, Comparison] = {}
            mcap = Path(out) / "mcap" / truth["volunteer"] / f"{truth_path.parent.name}.mcap"
            capture = _capture_reader(mcap, tt, mine, doc["params"]["metrics"])
            remeasure = _remeasurer(mcap, tt["id"], doc["params"])
            for metric in names:
                c = Comparison(name, kind, metric, truth_metrics.get(metric), m.get(metric),
                               reasons.get(metric))
                c = _classify(c, tj, m, mine.get("target_deg"), slips, on_s, off_s, related,
                              truth_h=truth_h, capture=capture, remeasure=remeasure)
                related[metric] = c
                rows.append(c)
            fo_truth = tt.get("first_order")
            fo = mine.get("first_order") or {}
            if kind == "open_loop" and fo_truth and not fo_truth.get("valid"):
                extras_fo = {k: (fo_truth[k], fo.get(k)) for k in (*FIT_METRICS, "fit_pct")}
            else:
                extras_fo = None
            if kind == "open_loop" and fo_truth and fo_truth.get("valid"):
                for metric in FIT_METRICS:
                    c = Comparison(name, kind, metric, fo_truth[metric], fo.get(metric),
                                   (fo.get("reasons") or {}).get(metric))
                    rows.append(_classify(c, tj, m, None, slips, on_s, off_s, related))
            arx = mine.get("arx") or {}
            replay = mine.get("replay") or {}
            emd = related["emd_s"]
            emd_at_truth_h = None
            if emd.truth is not None and emd.ours is not None:
                shift = _threshold_shift(tj, float(m.get("emd_threshold_deg") or 0.5), truth_h)
                emd_at_truth_h = abs(emd.ours - (shift or 0.0) - emd.truth)
            extras.append({
                "trial": name, "kind": kind,
                "replay_r": replay.get("r"),
                "replay_reason": (replay.get("reasons") or {}).get("r"),
                "arx_fit_pct": arx.get("fit_pct"),
                "arx_val_fit_pct": (arx.get("validation") or {}).get("fit_pct"),
                "arx_order": (arx.get("na"), arx.get("nb"), arx.get("nk")),
                "slips": [s.get("t_s") for s in tt.get("slips", ())],
                "saturated_fraction": tt.get("command_saturated_fraction"),
                "first_order_not_valid": extras_fo,
                "emd_at_truth_threshold_error": emd_at_truth_h,
                "truth_emd_threshold_deg": truth_h,
                "truth_has_threshold": "emd_threshold_deg" in tt,
            })
    return rows, extras


def compare_physical(root: Path, out: Path) -> list[dict]:
    """Every trial's first-order fit against the leg's physical truth (module docstring).

    One record per (trial, parameter): ``kind``, ``metric``, ``physical``, ``ours`` (the fit of
    the noisy record), ``noise_free`` (the open-loop estimator on the noise-free angle, None for
    closed-loop trials) and ``operating_point_deg``. Trials whose truth.json has no ``physical``
    entry (written before it existed, or an elbow) are skipped.
    """
    records = []
    for truth_path in sorted(Path(root).rglob("truth.json")):
        truth = _load(truth_path)
        doc = _load(Path(out) / "analysis" / truth["volunteer"] / f"{truth_path.parent.name}.json")
        ours = {t["trial"]: t for t in doc["trials"]}
        for tt in truth["trials"]:
            phys = tt.get("physical")
            if not phys:
                continue
            fo = (ours.get(tt["id"]) or {}).get("first_order") or {}
            free = tt.get("first_order") or {}
            for metric, key in PHYSICAL.items():
                records.append({
                    "trial": f"{truth['volunteer']}/{truth_path.parent.name}/{tt['id']}",
                    "kind": tt["kind"], "metric": metric, "physical": phys.get(key),
                    "ours": fo.get(metric), "noise_free": free.get(metric),
                    "operating_point_deg": phys.get("operating_point_deg")})
    return records


def summarize_physical(records: list[dict]) -> list[dict]:
    """Per kind, parameter and estimate (ours / noise-free): N, signed median, |error| quantiles.

    Kp and Tp errors are relative (``(estimate - physical) / physical``), the delay's absolute
    (seconds); ``within`` counts |error| within the issue tolerance.
    """
    out = []
    for kind in ("open_loop", "closed_loop"):
        for metric in PHYSICAL:
            for which in ("ours", "noise_free"):
                errs = []
                for r in records:
                    if r["kind"] != kind or r["metric"] != metric:
                        continue
                    if r[which] is None or r["physical"] is None:
                        continue
                    e = r[which] - r["physical"]
                    errs.append(e / abs(r["physical"]) if metric in RELATIVE else e)
                if not errs:
                    continue
                a = np.abs(errs)
                out.append({"kind": kind, "metric": metric, "estimate": which, "n": len(errs),
                            "median_signed": float(np.median(errs)),
                            "median_abs": float(np.median(a)),
                            "p95_abs": float(np.percentile(a, 95)),
                            "within": int(np.sum(a <= TOLERANCES[metric] + 1e-12))})
    return out


def _stats(mine: list[Comparison]) -> dict:
    both = [r for r in mine if r.error is not None]
    errs = np.array([r.error for r in both])
    worst = max(both, key=lambda r: r.error) if both else None
    tol = _tolerance(mine[0].metric) if mine else None
    return {
        "n_trials": len(mine),
        "n_compared": len(both),
        "n_both_none": sum(r.truth is None and r.ours is None for r in mine),
        "n_truth_none": sum(r.truth is None and r.ours is not None for r in mine),
        "n_ours_none": sum(r.truth is not None and r.ours is None for r in mine),
        "median": float(np.median(errs)) if both else None,
        "p95": float(np.percentile(errs, 95)) if both else None,
        "worst": worst.error if worst else None,
        "worst_trial": worst.trial if worst else None,
        "worst_truth": worst.truth if worst else None,
        "worst_ours": worst.ours if worst else None,
        "within": int(np.sum(errs <= tol + 1e-12)) if both else None,
    }


def summarize(rows: list[Comparison]) -> dict[str, dict]:
    """Per metric: counts, error quantiles, worst trial, fraction within tolerance, for every
    trial and for the trials without a goniometer slip in what the metric reads; and the
    number of out-of-tolerance (or one-sided) comparisons per cause."""
    out = {}
    for metric in (*RESPONSE_METRICS, *OPTIONAL_METRICS, *FIT_METRICS):
        mine = [r for r in rows if r.metric == metric]
        if not mine:
            continue
        causes: dict[str, int] = {}
        for r in mine:
            if r.cause:
                causes[r.cause] = causes.get(r.cause, 0) + 1
        out[metric] = {**_stats(mine), "tolerance": TOLERANCES[metric],
                       "review": REVIEW.get(metric), "causes": causes,
                       "no_slip": _stats([r for r in mine if r.cause != "slip"])}
    return out


def distribution(values) -> dict:
    v = np.array([x for x in values if x is not None], float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [0, 5, 50, 95, 100])
    return {"n": int(v.size), "min": q[0], "p5": q[1], "median": q[2], "p95": q[3], "max": q[4]}


def check_table(out: Path) -> list[str]:
    """Differences between ``trials.csv`` and analysis.json (rounded to the column's digits)."""
    from pipeline.columns import COLUMNS

    digits = {c.key: c.digits for c in COLUMNS}
    problems = []
    table = Path(out) / "tables" / "trials.csv"
    if not table.is_file():
        return [f"{table} missing"]
    docs = {}
    for p in (Path(out) / "analysis").rglob("*.json"):
        d = _load(p)
        docs[(d["volunteer"], d["session"])] = {t["trial"]: t for t in d["trials"]}
    with table.open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            t = docs[(row["volunteer"], row["session"])][row["trial"]]
            pairs = [(k, (t.get("metrics") or {}).get(k)) for k in RESPONSE_METRICS]
            pairs += [(k, (t.get("first_order") or {}).get(k)) for k in FIT_METRICS]
            pairs += [("replay_r", (t.get("replay") or {}).get("r"))]
            for col, want in pairs:
                cell = row.get(col, "")
                got = float(cell) if cell not in ("", None) else None
                if want is not None and digits.get(col) is not None:
                    want = round(want, digits[col])  # trials.csv rounds to the column's digits
                if (got is None) != (want is None) or (
                        got is not None and not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-12)):
                    problems.append(f"{row['volunteer']}/{row['session']}/{row['trial']} {col}: "
                                    f"csv {cell!r}, analysis.json {want!r}")
    return problems


def _fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def format_report(summary: dict, extras: list[dict]) -> str:
    lines = ["metric            unit  N  one-sided  median     p95   worst  tol    within  "
             "worst trial (truth -> ours)",
             "                            truth/ours"]
    for metric, s in summary.items():
        for label, st in (("", s), ("  no slip", s["no_slip"])):
            if label and st["n_compared"] == s["n_compared"]:
                continue
            tol = s["tolerance"] if s["tolerance"] is not None else s["review"]
            mark = "" if s["tolerance"] is not None else "*"
            within = "-" if st["within"] is None else f"{st['within']}/{st['n_compared']}"
            worst = ("" if st["worst_trial"] is None else
                     f"{st['worst_trial']} ({_fmt(st['worst_truth'])} -> {_fmt(st['worst_ours'])})")
            lines.append(
                f"{(label or metric):17s} {UNITS[metric]:4s} {st['n_compared']:2d}  "
                f"{st['n_truth_none']:2d}/{st['n_ours_none']:<2d}     {_fmt(st['median']):>6s}  "
                f"{_fmt(st['p95']):>6s}  {_fmt(st['worst']):>6s}  {_fmt(tol, 2) + mark:6s} "
                f"{within:7s} {worst}")
        if s["causes"]:
            lines.append("    out of tolerance or one-sided, by cause: " + ", ".join(
                f"{k} {v}" for k, v in sorted(s["causes"].items())))
    lines.append("(* no issue tolerance: a review threshold that only lists outliers; rel = "
                 "relative error; one-sided = measured by the truth only / by us only)")
    e05 = [e["emd_at_truth_threshold_error"] for e in extras
           if e["emd_at_truth_threshold_error"] is not None]
    if e05 and not all(e["truth_has_threshold"] for e in extras):
        d = distribution(e05)
        within = sum(x <= TOLERANCES["emd_s"] for x in e05)
        lines.append(
            f"emd_s at the truth's 0.5 deg threshold (ours minus the time our angle takes from "
            f"0.5 deg to our h): median {_fmt(d['median'])}, p95 {_fmt(d['p95'])}, worst "
            f"{_fmt(d['max'])}; {within}/{d['n']} within {TOLERANCES['emd_s']}")
    closed = [e for e in extras if e["kind"] == "closed_loop"]
    r = distribution(e["replay_r"] for e in closed)
    above = sum(e["replay_r"] is not None and e["replay_r"] > REPLAY_R_MIN for e in closed)
    lines.append(
        f"replay_r (closed loop, identified plant): n {r['n']}, min {_fmt(r.get('min'))}, "
        f"p5 {_fmt(r.get('p5'))}, median {_fmt(r.get('median'))}, max {_fmt(r.get('max'))}; "
        f"{above}/{len(closed)} above {REPLAY_R_MIN}")
    for key, label in (("arx_fit_pct", "ARX fit % (simulation, own trial)"),
                       ("arx_val_fit_pct", "ARX fit % (cross-validation, next trial)")):
        d = distribution(e[key] for e in extras)
        lines.append(f"{label}: n {d['n']}, min {_fmt(d.get('min'), 1)}, "
                     f"p5 {_fmt(d.get('p5'), 1)}, median {_fmt(d.get('median'), 1)}, "
                     f"max {_fmt(d.get('max'), 1)}")
    return "\n".join(lines)


def generate(root: Path, *, seed: int = SEED, cohort: str = "souza2019") -> list[Path]:
    from pipeline.simulate import simulate_cohort

    return simulate_cohort(cohort, root, seed=seed)


def run_fes(root: Path, out: Path, *, jobs: int | None = None) -> float:
    """``fes run ROOT --out OUT -q`` in a subprocess; returns its wall time (s)."""
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(root), "--out", str(out), "-q"]
    if jobs:
        cmd += ["--jobs", str(jobs)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"fes run exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    return seconds


def measure(root: Path | None = None, out: Path | None = None, *, seed: int = SEED,
            jobs: int | None = None, cohort: str = "souza2019") -> dict:
    """Generate (unless ``root``), run (unless ``out``), compare; returns everything printed."""
    timings = {}
    with tempfile.TemporaryDirectory(prefix="bench_accuracy_") as tmp:
        if root is None:
            root = Path(tmp) / "cohort"
            t0 = time.perf_counter()
            generate(root, seed=seed, cohort=cohort)
            timings["simulate_s"] = time.perf_counter() - t0
        if out is None:
            out = Path(tmp) / "out"
            timings["fes_run_s"] = run_fes(root, out, jobs=jobs)
        rows, extras = compare_cohort(root, out)
        physical = summarize_physical(compare_physical(root, out))
        table = check_table(out)
        first = _load(next(Path(root).rglob("truth.json")))
        origin = f"{first.get('cohort')} cohort, seed {first.get('seed')}"
    summary = summarize(rows)
    n_sessions = len({r.trial.rsplit("/", 1)[0] for r in rows})
    return {"rows": rows, "extras": extras, "summary": summary, "table_problems": table,
            "timings": timings, "n_sessions": n_sessions, "origin": origin,
            "physical": physical,
            "n_closed": sum(e["kind"] == "closed_loop" for e in extras),
            "n_open": sum(e["kind"] == "open_loop" for e in extras)}


def print_result(res: dict) -> None:
    print(f"\n{res['origin']} (from truth.json): {res['n_sessions']} sessions, "
          f"{res['n_closed']} closed-loop trials, {res['n_open']} open-loop tests")
    if res["timings"]:
        print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in res["timings"].items()))
    print(format_report(res["summary"], res["extras"]))
    if res["physical"]:
        print("against the physical truth (true delay, tangent gain at the operating point, "
              "first-order equivalent Tp; Kp, Tp relative):")
        print("  kind         param         estimate     N  signed median  median |e|  p95 |e|"
              "  within tol")
        for p in res["physical"]:
            print(f"  {p['kind']:12s} {p['metric']:13s} {p['estimate']:10s} {p['n']:3d}  "
                  f"{p['median_signed']:+13.3f}  {p['median_abs']:10.3f}  {p['p95_abs']:7.3f}"
                  f"  {p['within']}/{p['n']}")
    else:
        print("against the physical truth: truth.json has no trials[].physical")
    print("every comparison out of tolerance or measured on one side only, with its cause:")
    for r in res["rows"]:
        if r.cause:
            err = "" if r.error is None else f", error {_fmt(r.error)}"
            why = "" if r.reason is None else f"; ours None: {r.reason}"
            print(f"  {r.metric} {r.trial}: truth {_fmt(r.truth)}, ours {_fmt(r.ours)}{err}: "
                  f"{r.cause} ({r.detail}{why})")
    for e in res["extras"]:
        if e["first_order_not_valid"]:
            fo = e["first_order_not_valid"]
            print(f"  not first order (truth fit {fo['fit_pct'][0]:.1f} % < 90 %, not scored) "
                  f"{e['trial']}: " + ", ".join(f"{k} {_fmt(a)} -> {_fmt(b)}"
                                                for k, (a, b) in fo.items()))
    low = [e for e in res["extras"] if e["kind"] == "closed_loop"
           and (e["replay_r"] is None or e["replay_r"] <= REPLAY_R_MIN)]
    for e in low:
        note = f" (goniometer slip at {e['slips']} s)" if e["slips"] else ""
        if e["replay_reason"]:
            note += f" ({e['replay_reason']})"
        print(f"  replay r {_fmt(e['replay_r'])} {e['trial']}{note}")
    if res["table_problems"]:
        print(f"trials.csv vs analysis.json: {len(res['table_problems'])} differences, e.g.")
        for p in res["table_problems"][:5]:
            print("  " + p)
    else:
        print("trials.csv carries exactly the analysis.json numbers")


def test_bench_accuracy_souza2019():
    print_result(measure(seed=SEED))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--cohort", choices=SOUZA2019_COHORTS, default=SOUZA2019_COHORTS[0],
                    help="the twin to generate (default %(default)s; ignored with --root)")
    ap.add_argument("--root", type=Path, help="existing cohort (skip generation)")
    ap.add_argument("--out", type=Path, help="existing fes run output (skip the run)")
    ap.add_argument("--jobs", type=int)
    ap.add_argument("--json", type=Path, help="also write the per-trial comparison here")
    args = ap.parse_args(argv)
    res = measure(args.root, args.out, seed=args.seed, jobs=args.jobs, cohort=args.cohort)
    print_result(res)
    if args.json:
        args.json.write_text(json.dumps(
            {"summary": res["summary"], "extras": res["extras"], "timings": res["timings"],
             "rows": [{**r.__dict__, "error": r.error} for r in res["rows"]]}, indent=1))


if __name__ == "__main__":
    main()

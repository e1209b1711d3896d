"""Step-response metrics of one FES trial (DOMAIN.md section 2).

Conventions
-----------
- Times are seconds relative to stimulation onset ``t_on`` (``stim_on_s``); inputs use the trial's
  own time base.
- Angles are relative: ``theta = angle - baseline`` with baseline = median angle over
  ``[t_on - baseline_s, t_on)`` (the first 3 finite samples when that window is empty) and
  ``sigma_baseline`` the population standard deviation of the RECORDED angle over the same
  samples. By default (``baseline_signal="smoothed"``) the median is taken of the Kalman-smoothed
  angle, the same signal the metrics use: the smoother pools every pre-stimulus sample, whereas
  the recorded median of 5-10 quantised, noisy samples is off by ~0.1 deg, which shifts slow
  target crossings by tenths of a second (on 16 simulated trials, seeds 1-4: RMS PPM error
  0.078 -> 0.048 s, overshoot 0.108 -> 0.088 deg). ``baseline_signal="recorded"`` is the literal
  source definition.
- The angle metrics (EMD always; PPM, rise, overshoot, settling and steady error by default,
  ``angle_signal="smoothed"``) use the Kalman-smoothed theta: on the raw angle, noise spikes cross
  thresholds early and leave the settling band, biasing every metric. ``angle_signal="raw"``
  computes all but EMD on the recorded angle instead.
- Crossing times are interpolated linearly between the two samples that bracket the level (a
  crossing before ``t_on`` is clamped to ``t_on``). Metrics search the stimulation window
  ``[t_on, t_off]``.
- Amplitudes are zero-order held: the amplitude at time t is that of the last log row (or burst)
  at or before t; the "last stimulation row" is the last row before ``t_off``.
- Settling uses a band relative to the TARGET (``settling_band * target``), not to the final value
  as ``control.step_info`` does (whose default band is 2 %); rise limits are fractions of the
  target too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.analysis.smoothing import smooth_angle

__all__ = ["ResponseMetrics", "response_metrics", "stimulation_window", "METRIC_NAMES"]

METRIC_NAMES = (
    "emd_s",
    "ppm_s",
    "overshoot_deg",
    "overshoot_pct",
    "overshoot_first_peak_deg",
    "settling_s",
    "settling_held_s",
    "settling_first_entry_s",
    "late_oscillation_s",
    "delta_v_vpp",
    "delta_v_measured_vpp",
    "rise_time_s",
    "steady_error_deg",
)
KINDS = ("closed_loop", "open_loop")


@dataclass(frozen=True)
class ResponseMetrics:
    """Metrics of one trial; each is a float or None with its reason in ``reasons``.

    Attributes
    ----------
    emd_s : float or None
        Electromechanical delay (AEM): first time the smoothed theta exceeds
        ``emd_threshold_deg`` and stays above it for ``emd_hold_s``, seconds after t_on.
    ppm_s : float or None
        First passage (PPM): first time theta >= target, seconds after t_on.
    overshoot_deg, overshoot_pct : float or None
        Maximum overshoot: max(theta - target) over [ppm, t_off], floored at 0, degrees and
        percent of target. A trial that oscillates late reports the oscillation here.
    overshoot_first_peak_deg : float or None
        First-peak overshoot, the source's UM ("ultrapassagem da meta"): theta - target at the
        first peak after ppm, floored at 0, degrees. The first peak is the running maximum of
        theta from ppm until theta has fallen ``first_peak_drop * target`` below it (or, if it
        never falls that far before t_off, the maximum over [ppm, t_off]).
    settling_s : float or None
        Settling, final entry: start of the final interval (lasting to t_off) with
        abs(theta - target) <= settling_band * target, seconds after t_on.
    settling_held_s : float or None
        Settling, held entry (the source's TA): start of the first stay in the same band that
        lasts ``settled_hold_s``, seconds after t_on. It differs from ``settling_s`` where the
        angle leaves the band again later (a late oscillation, ``late_oscillation_s``): the
        source reports a TA for trials it says oscillated late (docs/metrics.md).
    settling_first_entry_s : float or None
        Settling, first entry: first entry into the same band, seconds after t_on (the source's
        TA was read off plots; this brackets it from below).
    late_oscillation_s : float or None
        Time the angle leaves the band again after it first settled, seconds after t_on. "First
        settled" is the first stay in the band that lasts ``settled_hold_s``; None with a reason
        when the angle never settles that long or never leaves the band afterwards.
    delta_v_vpp : float or None
        Commanded agonist amplitude of the last stimulation row minus that at ppm, Vpp.
    delta_v_measured_vpp : float or None
        The same from the measured burst envelope, Vpp.
    delta_v_source : str
        Source of ``delta_v_vpp``: "commanded".
    rise_time_s : float or None
        Time from rise_limits[0] to rise_limits[1] of target (first crossings), seconds.
    steady_error_deg : float or None
        mean(theta - target) over the samples in [t_off - steady_window_s, t_off), degrees.
    baseline_deg, sigma_baseline_deg : float
        Baseline angle (median) and its population standard deviation, degrees.
    emd_threshold_deg : float
        ``max(emd_min_deg, emd_sigma_mult * sigma_baseline_deg)``, degrees.
    reasons : dict
        Metric name -> why it is None.
    params : dict
        Every threshold and convention used.
    """

    emd_s: float | None
    ppm_s: float | None
    overshoot_deg: float | None
    overshoot_pct: float | None
    settling_s: float | None
    delta_v_vpp: float | None
    delta_v_measured_vpp: float | None
    rise_time_s: float | None
    steady_error_deg: float | None
    baseline_deg: float
    sigma_baseline_deg: float
    emd_threshold_deg: float
    settling_first_entry_s: float | None = None
    settling_held_s: float | None = None
    overshoot_first_peak_deg: float | None = None
    late_oscillation_s: float | None = None
    delta_v_source: str = "commanded"
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        unknown = set(self.reasons) - set(METRIC_NAMES)
        if unknown:
            raise ValueError(f"reasons for unknown metrics: {sorted(unknown)}")
        for name in METRIC_NAMES:
            value = getattr(self, name)
            if value is None:
                if not self.reasons.get(name):
                    raise ValueError(f"{name} is None without a reason")
            else:
                if not math.isfinite(value):
                    raise ValueError(f"{name} must be finite or None, got {value}")
                if name in self.reasons:
                    raise ValueError(f"{name} has a value and a reason ({self.reasons[name]!r})")
        for name in ("baseline_deg", "sigma_baseline_deg", "emd_threshold_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        for name in ("overshoot_deg", "overshoot_first_peak_deg"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.delta_v_source not in ("commanded", "measured"):
            raise ValueError(
                f"delta_v_source must be 'commanded' or 'measured', got {self.delta_v_source!r}"
            )

    def as_dict(self) -> dict:
        """Metric values, ``delta_v_source`` and ``reasons`` as plain JSON-ready types."""
        out = {name: getattr(self, name) for name in METRIC_NAMES}
        out["delta_v_source"] = self.delta_v_source
        out["baseline_deg"] = self.baseline_deg
        out["sigma_baseline_deg"] = self.sigma_baseline_deg
        out["emd_threshold_deg"] = self.emd_threshold_deg
        out["reasons"] = dict(self.reasons)
        return out


def _crossing_time(t, y, i, level):
    """Interpolated time at which y reaches ``level`` between samples i-1 and i."""
    if i == 0 or y[i] == y[i - 1]:
        return float(t[i])
    frac = (level - y[i - 1]) / (y[i] - y[i - 1])
    return float(t[i - 1] + min(max(frac, 0.0), 1.0) * (t[i] - t[i - 1]))


def _first_up(t, y, i0, i1, level, t_min):
    """First time in samples [i0, i1] with y >= level, interpolated, clamped to >= t_min."""
    hit = np.flatnonzero(y[i0 : i1 + 1] >= level)
    if hit.size == 0:
        return None
    return max(_crossing_time(t, y, i0 + int(hit[0]), level), t_min)


def _held(times, at_s):
    """Index of the last sample at or before ``at_s`` (zero-order hold), or None."""
    i = int(np.searchsorted(times, at_s, side="right")) - 1
    return None if i < 0 else i


def stimulation_window(
    t_s, stim, command_vpp, *, log_period_s: float | None = None, command_threshold_vpp: float = 0.0
) -> tuple[float, float]:
    """Stimulation onset and offset of a controller log.

    ``t_on`` is the time of the first row with stimulation on, ``t_off`` the time of the last such
    row plus one log period (the last row's amplitude is held for one period). A row has
    stimulation on when its ``stim`` flag is non-zero, or, when ``stim`` is None, when its
    commanded amplitude exceeds ``command_threshold_vpp``.

    Parameters
    ----------
    t_s : array_like of shape (n_rows,)
        Row times, seconds.
    stim : array_like of shape (n_rows,) or None
        Stimulation on/off flag per row.
    command_vpp : array_like of shape (n_rows,)
        Commanded agonist amplitude, Vpp.
    log_period_s : float, optional
        Log period, seconds; default the median row spacing.
    command_threshold_vpp : float
        Amplitude above which a row counts as stimulating when ``stim`` is None.

    Returns
    -------
    (stim_on_s, stim_off_s) : tuple of float

    Raises
    ------
    ValueError
        If no row has stimulation on.
    """
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(command_vpp, dtype=float)
    if u.shape != t.shape:
        raise ValueError(f"command_vpp has shape {u.shape}, expected {t.shape} like t_s")
    if stim is None:
        on = np.nan_to_num(u, nan=0.0) > command_threshold_vpp
        what = f"command_vpp > {command_threshold_vpp} Vpp"
    else:
        s = np.asarray(stim, dtype=float)
        if s.shape != t.shape:
            raise ValueError(f"stim has shape {s.shape}, expected {t.shape} like t_s")
        on = np.nan_to_num(s, nan=0.0) != 0
        what = "stim != 0"
    rows = np.flatnonzero(on)
    if rows.size == 0:
        raise ValueError(f"stimulation never starts: none of the {t.size} log rows has {what}")
    if log_period_s is None:
        if t.size < 2:
            raise ValueError("log_period_s is needed for a log with a single row")
        log_period_s = float(np.median(np.diff(t)))
    return float(t[rows[0]]), float(t[rows[-1]] + log_period_s)


def response_metrics(
    t_s,
    angle_deg,
    command_vpp,
    target_deg: float | None,
    stim_on_s: float,
    stim_off_s: float,
    *,
    smoothed_deg=None,
    envelope_t_s=None,
    envelope_vpp=None,
    settling_band: float = 0.05,
    rise_limits: tuple[float, float] = (0.1, 0.9),
    emd_min_deg: float = 0.5,
    emd_sigma_mult: float = 3.0,
    emd_hold_s: float = 0.2,
    baseline_s: float = 0.5,
    steady_window_s: float = 2.0,
    first_peak_drop: float = 0.05,
    settled_hold_s: float = 5.0,
    kind: str = "closed_loop",
    angle_signal: str = "smoothed",
    baseline_signal: str = "smoothed",
    smoothing: dict | None = None,
) -> ResponseMetrics:
    """Response metrics of one trial (DOMAIN.md section 2; conventions in the module docstring).

    Parameters
    ----------
    t_s : array_like of shape (n_samples,)
        Log row times, seconds, strictly increasing.
    angle_deg : array_like of shape (n_samples,)
        Recorded angle, degrees (absolute; NaN = missing).
    command_vpp : array_like of shape (n_samples,)
        Commanded agonist amplitude per row, Vpp.
    target_deg : float or None
        Target angle relative to the baseline, degrees (> 0); may be None for open-loop trials.
    stim_on_s, stim_off_s : float
        Stimulation window in the same time base (see :func:`stimulation_window`).
    smoothed_deg : array_like of shape (n_samples,), optional
        Smoothed angle (absolute, same reference as ``angle_deg``). Default: computed with
        :func:`smooth_angle` (R from the baseline window) using ``smoothing`` keyword arguments.
        For noise-free (simulated) angles pass the angle itself.
    envelope_t_s, envelope_vpp : array_like, optional
        Measured burst envelope (burst onset times in the trial time base, Vpp) for
        ``delta_v_measured_vpp``.
    settling_band : float
        Half-width of the settling band as a fraction of the target (source: 5 %).
    rise_limits : (float, float)
        Rise-time levels as fractions of the target (10 % to 90 %).
    emd_min_deg, emd_sigma_mult : float
        Movement-onset threshold ``h = max(emd_min_deg, emd_sigma_mult * sigma_baseline)``.
    emd_hold_s : float
        Time the smoothed theta must stay above h, seconds.
    baseline_s : float
        Length of the pre-stimulus baseline window, seconds.
    steady_window_s : float
        Length of the steady-state window at the end of stimulation, seconds.
    first_peak_drop : float
        Fall from the running maximum, as a fraction of the target, that ends the first peak
        (``overshoot_first_peak_deg``; 0.05 = the settling band's half-width, 1.5 deg at 30 deg).
    settled_hold_s : float
        Time the angle must stay in the settling band to count as settled: the start of that
        stay is ``settling_held_s`` and a later exit a late oscillation
        (``late_oscillation_s``), seconds.
    kind : {"closed_loop", "open_loop"}
        For open-loop trials only ``emd_s`` is computed.
    angle_signal : {"smoothed", "raw"}
        Signal for the metrics other than EMD (which always uses the smoothed angle).
    baseline_signal : {"smoothed", "recorded"}
        Signal whose median over the baseline window is the baseline (module docstring).
    smoothing : dict, optional
        Keyword arguments for :func:`smooth_angle` when ``smoothed_deg`` is None.

    Returns
    -------
    ResponseMetrics
    """
    t, y, u = _validated(t_s, angle_deg, command_vpp, target_deg, stim_on_s, stim_off_s,
                         kind=kind, angle_signal=angle_signal, baseline_signal=baseline_signal,
                         settling_band=settling_band, rise_limits=rise_limits,
                         nonnegative={"emd_hold_s": emd_hold_s, "baseline_s": baseline_s,
                                      "steady_window_s": steady_window_s,
                                      "emd_min_deg": emd_min_deg,
                                      "emd_sigma_mult": emd_sigma_mult,
                                      "first_peak_drop": first_peak_drop,
                                      "settled_hold_s": settled_hold_s},
                         envelope_given=(envelope_t_s is not None, envelope_vpp is not None))
    t_on, t_off = float(stim_on_s), float(stim_off_s)
    finite = np.isfinite(y)
    base_idx = np.flatnonzero(finite & (t >= t_on - baseline_s) & (t < t_on))
    baseline_source = "pre_stimulus"
    if base_idx.size == 0:
        base_idx, baseline_source = np.flatnonzero(finite)[:3], "first_samples"
    if base_idx.size == 0:
        raise ValueError("angle_deg has no finite sample")
    sigma = float(np.std(y[base_idx]))
    h = max(emd_min_deg, emd_sigma_mult * sigma)

    if smoothed_deg is None:
        sm = smooth_angle(t, y, baseline_window=(t_on - baseline_s, t_on), **(smoothing or {}))
        ys = sm.angle
        smoothing_used = {"q": sm.q, "r": sm.r, **sm.params}
    else:
        ys = np.asarray(smoothed_deg, dtype=float)
        if ys.shape != t.shape or not np.all(np.isfinite(ys)):
            raise ValueError(f"smoothed_deg must be finite with shape {t.shape}")
        smoothing_used = "given"
    baseline = float(np.median((y if baseline_signal == "recorded" else ys)[base_idx]))

    params = {
        "settling_band": settling_band,
        "rise_limits": tuple(rise_limits),
        "emd_min_deg": emd_min_deg,
        "emd_sigma_mult": emd_sigma_mult,
        "emd_hold_s": emd_hold_s,
        "baseline_s": baseline_s,
        "steady_window_s": steady_window_s,
        "first_peak_drop": first_peak_drop,
        "settled_hold_s": settled_hold_s,
        "kind": kind,
        "angle_signal": angle_signal,
        "baseline_signal": baseline_signal,
        "baseline_source": baseline_source,
        "stim_on_s": t_on,
        "stim_off_s": t_off,
        "target_deg": target_deg,
        "smoothing": smoothing_used,
        "crossings": "linear interpolation between bracketing samples",
        "amplitude_hold": "zero-order hold (last row at or before the time)",
    }
    values: dict[str, float | None] = dict.fromkeys(METRIC_NAMES)
    reasons: dict[str, str] = {}

    theta_s = ys - baseline
    i0 = int(np.searchsorted(t, t_on, side="left"))
    i1 = int(np.searchsorted(t, t_off, side="right")) - 1
    if i0 > i1:
        raise ValueError(f"no sample inside the stimulation window [{t_on}, {t_off}] s")

    values["emd_s"] = _emd(t, theta_s, i0, i1, h, emd_hold_s, t_on, reasons)
    if values["emd_s"] is not None:
        values["emd_s"] -= t_on

    if kind == "open_loop":
        for name in METRIC_NAMES[1:]:
            reasons[name] = "open-loop trial"
    else:
        if angle_signal == "smoothed":
            tt, th = t, theta_s
        else:
            tt, th = t[finite], y[finite] - baseline
        j0 = int(np.searchsorted(tt, t_on, side="left"))
        j1 = int(np.searchsorted(tt, t_off, side="right")) - 1
        _closed_loop(
            tt,
            th,
            j0,
            j1,
            float(target_deg),
            (t_on, t_off),
            {"band": settling_band, "rise_limits": rise_limits,
             "steady_window_s": steady_window_s, "first_peak_drop": first_peak_drop,
             "settled_hold_s": settled_hold_s},
            values,
            reasons,
        )
        _delta_v(t, u, envelope_t_s, envelope_vpp, values, reasons, t_on, t_off)

    return ResponseMetrics(
        **values,
        baseline_deg=baseline,
        sigma_baseline_deg=sigma,
        emd_threshold_deg=h,
        delta_v_source="commanded",
        reasons=reasons,
        params=params,
    )


def _validated(t_s, angle_deg, command_vpp, target_deg, stim_on_s, stim_off_s, *, kind,
               angle_signal, baseline_signal, settling_band, rise_limits, nonnegative,
               envelope_given):
    """Check every argument of :func:`response_metrics`; return the three input arrays."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    u = np.asarray(command_vpp, dtype=float)
    if t.ndim != 1 or y.shape != t.shape or u.shape != t.shape:
        raise ValueError(
            f"t_s, angle_deg and command_vpp must be 1-D of equal length, got {t.shape}, "
            f"{y.shape}, {u.shape}"
        )
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("t_s must hold at least 2 strictly increasing times")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if angle_signal not in ("smoothed", "raw"):
        raise ValueError(f"angle_signal must be 'smoothed' or 'raw', got {angle_signal!r}")
    if baseline_signal not in ("recorded", "smoothed"):
        raise ValueError(
            f"baseline_signal must be 'recorded' or 'smoothed', got {baseline_signal!r}"
        )
    if not stim_off_s > stim_on_s:
        raise ValueError(f"stim_off_s ({stim_off_s}) must be after stim_on_s ({stim_on_s})")
    if kind == "closed_loop" and (target_deg is None or not target_deg > 0):
        raise ValueError(f"target_deg must be > 0 for a closed-loop trial, got {target_deg}")
    if not 0 < settling_band < 1:
        raise ValueError(f"settling_band must be in (0, 1), got {settling_band}")
    if not 0 < rise_limits[0] < rise_limits[1] <= 1:
        raise ValueError(f"rise_limits must satisfy 0 < low < high <= 1, got {rise_limits}")
    for name, value in nonnegative.items():
        if not value >= 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if envelope_given[0] != envelope_given[1]:
        raise ValueError("envelope_t_s and envelope_vpp must be given together")

    return t, y, u


def _emd(t, theta, i0, i1, h, hold_s, t_on, reasons):
    above = theta > h
    seg = above[i0 : i1 + 1]
    before = bool(above[i0 - 1]) if i0 > 0 else False
    starts = i0 + np.flatnonzero(seg & ~np.r_[before, seg[:-1]])
    if before and seg[0]:
        # Already above the threshold at onset: the movement started at t_on at the latest.
        starts = np.r_[i0, starts]
    below = np.flatnonzero(~above)
    for i in starts:
        t_up = t_on if (i == i0 and before) else max(_crossing_time(t, theta, i, h), t_on)
        k = np.searchsorted(below, i)
        t_down = _crossing_time(t, theta, int(below[k]), h) if k < below.size else float(t[-1])
        if t_down - t_up >= hold_s - 1e-9:
            return t_up
    if starts.size:
        reasons["emd_s"] = f"smoothed angle never stays above {h:.3g} deg for {hold_s} s"
    else:
        reasons["emd_s"] = f"smoothed angle never exceeds the onset threshold {h:.3g} deg"
    return None


def _closed_loop(t, th, i0, i1, target, window, opts, values, reasons):
    """PPM, overshoots, rise, settling, late oscillation and steady error into ``values``."""
    t_on, t_off = window
    t_ppm = _first_up(t, th, i0, i1, target, t_on)
    if t_ppm is None:
        for name in ("ppm_s", "overshoot_deg", "overshoot_pct", "overshoot_first_peak_deg"):
            reasons[name] = "target never reached"
    else:
        values["ppm_s"] = t_ppm - t_on
        sel = np.flatnonzero((t >= t_ppm) & (t <= t_off))
        over = max(float(np.max(th[sel] - target)), 0.0) if sel.size else 0.0
        values["overshoot_deg"] = over
        values["overshoot_pct"] = 100.0 * over / target
        values["overshoot_first_peak_deg"] = _first_peak(th[sel], target,
                                                         opts["first_peak_drop"] * target)

    rise_limits = opts["rise_limits"]
    t_lo = _first_up(t, th, i0, i1, rise_limits[0] * target, t_on)
    t_hi = _first_up(t, th, i0, i1, rise_limits[1] * target, t_on)
    if t_hi is None:
        reasons["rise_time_s"] = f"{100 * rise_limits[1]:g} % of target never reached"
    else:
        values["rise_time_s"] = t_hi - t_lo

    _settling(t[i0 : i1 + 1], th[i0 : i1 + 1] - target, opts["band"] * target, t_on,
              opts["settled_hold_s"], values, reasons, f"{100 * opts['band']:g} %")

    start = t_off - opts["steady_window_s"]
    if start < t_on:
        reasons["steady_error_deg"] = (
            f"stimulation ({t_off - t_on:.3g} s) shorter than the steady window "
            f"({opts['steady_window_s']} s)"
        )
    else:
        sel = (t >= start) & (t < t_off)
        if not np.any(sel):
            reasons["steady_error_deg"] = "no sample in the steady window"
        else:
            values["steady_error_deg"] = float(np.mean(th[sel] - target))


def _first_peak(theta, target, drop):
    """Overshoot of the first peak of ``theta`` (samples from the first passage on), degrees.

    The first peak is the running maximum up to the first sample at least ``drop`` below it; if
    no sample falls that far, the maximum of all samples.
    """
    if theta.size == 0:
        return 0.0
    running = np.maximum.accumulate(theta)
    fallen = np.flatnonzero(theta <= running - drop)
    peak = running[fallen[0]] if fallen.size else running[-1]
    return max(float(peak - target), 0.0)


def _settling(win_t, win, half, t_on, hold_s, values, reasons, band_text):
    """Store the final entry, first entry, held entry and late exit of the band ``abs(win) <= half``."""
    inside = np.abs(win) <= half
    never = f"never settles within {band_text} of target"
    if not np.any(inside):
        reasons["settling_s"] = never
        for name in ("settling_held_s", "settling_first_entry_s", "late_oscillation_s"):
            reasons[name] = f"never enters the {band_text} band"
        return
    first = int(np.flatnonzero(inside)[0])
    values["settling_first_entry_s"] = _band_entry(win_t, win, first, half) - t_on
    if not inside[-1]:
        reasons["settling_s"] = never + " (outside the band at the end of stimulation)"
    else:
        outside = np.flatnonzero(~inside)
        entry = 0 if outside.size == 0 else int(outside[-1]) + 1
        values["settling_s"] = _band_entry(win_t, win, entry, half) - t_on
    # Runs of consecutive in-band samples: [starts[k], ends[k]) in sample indices.
    edges = np.diff(np.r_[0, inside.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    for s, e in zip(starts, ends, strict=True):
        t_in = _band_entry(win_t, win, int(s), half)
        t_out = float(win_t[-1]) if e == inside.size else _band_exit(win_t, win, int(e), half)
        if t_out - t_in < hold_s - 1e-9:
            continue
        values["settling_held_s"] = t_in - t_on
        if e == inside.size:
            reasons["late_oscillation_s"] = (
                f"stays within the {band_text} band from its first settling "
                f"({t_in - t_on:.3g} s) to the end of stimulation")
        else:
            values["late_oscillation_s"] = t_out - t_on
        return
    held = f"never stays within the {band_text} band for {hold_s:g} s"
    reasons["settling_held_s"] = held
    reasons["late_oscillation_s"] = held


def _band_exit(t, err, i, half):
    """Interpolated time the error leaves [-half, half] between samples i-1 (inside) and i."""
    edge = half if err[i] > half else -half
    return _crossing_time(t, err, i, edge)


def _band_entry(t, err, i, half):
    """Interpolated time the error enters [-half, half] between samples i-1 (outside) and i."""
    if i == 0:
        return float(t[0])
    edge = half if err[i - 1] > half else -half
    return _crossing_time(t, err, i, edge)


def _delta_v(t, u, env_t, env_v, values, reasons, t_on, t_off):
    ppm = values["ppm_s"]
    if ppm is None:
        reasons["delta_v_vpp"] = "target never reached"
        reasons["delta_v_measured_vpp"] = "target never reached"
        return
    t_ppm = ppm + t_on
    values["delta_v_vpp"] = _held_difference(t, u, t_ppm, t_off, "command", reasons, "delta_v_vpp")
    if env_t is None:
        reasons["delta_v_measured_vpp"] = "no scope capture"
        return
    et = np.asarray(env_t, dtype=float)
    ev = np.asarray(env_v, dtype=float)
    if et.shape != ev.shape or et.ndim != 1:
        raise ValueError(
            f"envelope_t_s and envelope_vpp must be 1-D of equal length, got {et.shape}, {ev.shape}"
        )
    values["delta_v_measured_vpp"] = _held_difference(
        et, ev, t_ppm, t_off, "envelope", reasons, "delta_v_measured_vpp"
    )


def _held_difference(t, v, t_ppm, t_off, what, reasons, name):
    at_ppm = _held(t, t_ppm)
    last = int(np.searchsorted(t, t_off, side="left")) - 1
    if at_ppm is None:
        reasons[name] = f"no {what} sample at or before the first passage"
        return None
    if last < at_ppm:
        reasons[name] = f"no {what} sample between the first passage and the end of stimulation"
        return None
    diff = float(v[last] - v[at_ppm])
    if not math.isfinite(diff):
        reasons[name] = f"{what} amplitude missing at the first passage or the last stimulation row"
        return None
    return diff

"""Per-burst peak-to-peak amplitude of a stimulation pulse train, from an oscilloscope capture.

The stimulator emits bursts of biphasic pulses at ``burst_hz`` (50 Hz); only their amplitude is
controlled. A capture is either normal (one value per timestamp) or peak-detect (a min and a max
per timestamp, which is how a long, coarsely sampled capture still shows 300 us pulses). In both
cases a timestamp is *active* when its min or max departs from the baseline by more than
``threshold_v``; active timestamps closer together than ``gap_fraction / burst_hz`` form one burst,
and a run of activity longer than one burst period (the capture too coarse to separate bursts,
or bursts longer than half the period) is cut into consecutive windows of one period from its
first active timestamp. Each burst's amplitude is ``vpp = max(vmax) - min(vmin)`` over it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Envelope", "burst_envelope"]


@dataclass(frozen=True)
class Envelope:
    """Measured amplitude of each stimulation burst.

    Attributes
    ----------
    t_s : ndarray of shape (n_bursts,)
        Burst onsets (first active timestamp), seconds, on the clock of the ``t_s`` given
        (the capture's trigger clock).
    vpp : ndarray of shape (n_bursts,)
        Peak-to-peak amplitude of each burst, in the capture's vertical unit (volts).
    end_s : ndarray of shape (n_bursts,)
        Last active timestamp of each burst, seconds.
    span_s : tuple of float
        First and last timestamp of the capture, seconds (where bursts could have been seen).
    baseline_v : float
        Baseline level (median of the per-timestamp mid-range), volts.
    params : dict
        The settings used: ``burst_hz``, ``threshold_v``, ``gap_fraction``.
    warnings : tuple of str
        Data-quality warnings (a silent channel); the caller adds the file and channel.
    """

    t_s: np.ndarray
    vpp: np.ndarray
    end_s: np.ndarray
    span_s: tuple[float, float]
    baseline_v: float
    params: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def __post_init__(self):
        n = self.t_s.shape
        if self.t_s.ndim != 1 or self.vpp.shape != n or self.end_s.shape != n:
            raise ValueError(f"Envelope arrays must be 1-D of equal length, got t_s {self.t_s.shape}, "
                             f"vpp {self.vpp.shape}, end_s {self.end_s.shape}")
        if n[0] and (np.any(np.diff(self.t_s) <= 0) or np.any(self.end_s < self.t_s)):
            raise ValueError("Envelope burst onsets must increase and each end must follow its onset")
        if n[0] and np.any(self.vpp < 0):
            raise ValueError("Envelope.vpp must be >= 0")

    @property
    def n_bursts(self) -> int:
        return int(self.t_s.shape[0])


def burst_envelope(t_s, vmin, vmax=None, *, burst_hz: float = 50.0, threshold_v: float = 1.0,
                   gap_fraction: float = 0.5) -> Envelope:
    """Find the stimulation bursts in a capture and measure each one's peak-to-peak amplitude.

    Parameters
    ----------
    t_s : array_like of shape (n_times,)
        Timestamps, seconds, strictly increasing.
    vmin : array_like of shape (n_times,)
        Per-timestamp minimum, volts (the samples themselves for a normal capture).
    vmax : array_like of shape (n_times,), optional
        Per-timestamp maximum, volts (peak-detect captures). None: a normal capture, ``vmin``.
    burst_hz : float, default 50.0
        Burst repetition rate, Hz (``[stimulator].burst_hz``).
    threshold_v : float, default 1.0
        A timestamp is active when ``vmax - baseline`` or ``baseline - vmin`` exceeds this, volts:
        the noise threshold below which a channel counts as silent (1 V keeps 2 Vpp bursts, a
        tenth of the antagonist amplitude of a 200 Vpp agonist at the smallest 1 % ratio, and
        rejects scope noise of a few hundred mV).
    gap_fraction : float, default 0.5
        Active timestamps further apart than ``gap_fraction / burst_hz`` seconds belong to
        different bursts (10 ms at 50 Hz: longer than the sub-millisecond rests between the
        pulses of a burst, shorter than the rest between bursts).

    Returns
    -------
    Envelope
        Empty (``n_bursts == 0``) with a warning when no timestamp exceeds the threshold.
    """
    t = np.asarray(t_s, dtype=float)
    lo = np.asarray(vmin, dtype=float)
    hi = lo if vmax is None else np.asarray(vmax, dtype=float)
    if t.ndim != 1 or lo.shape != t.shape or hi.shape != t.shape:
        raise ValueError(f"t_s, vmin and vmax must be 1-D of equal length, got {t.shape}, "
                         f"{lo.shape}, {hi.shape}")
    if t.size == 0:
        raise ValueError("t_s is empty: a capture needs at least one timestamp")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("t_s, vmin and vmax must be finite")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("t_s must be strictly increasing")
    for name, value in (("burst_hz", burst_hz), ("threshold_v", threshold_v),
                        ("gap_fraction", gap_fraction)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value}")
    if gap_fraction >= 1:
        raise ValueError(f"gap_fraction must be < 1 (a fraction of the burst period), got {gap_fraction}")
    params = {"burst_hz": float(burst_hz), "threshold_v": float(threshold_v),
              "gap_fraction": float(gap_fraction)}

    baseline = float(np.median(0.5 * (lo + hi)))
    active = np.flatnonzero(np.maximum(hi - baseline, baseline - lo) > threshold_v)
    span = (float(t[0]), float(t[-1]))
    if active.size == 0:
        empty = np.empty(0)
        return Envelope(empty, empty.copy(), empty.copy(), span, baseline, params,
                        (f"no burst above {threshold_v:g} V from the {baseline:.3g} V baseline: "
                         "silent channel, no envelope",))

    ta = t[active]
    period_s = 1.0 / burst_hz
    new_run = np.empty(ta.size, dtype=bool)
    new_run[0] = True
    new_run[1:] = np.diff(ta) > gap_fraction * period_s
    run_start = ta[new_run][np.cumsum(new_run) - 1]
    # Each onset is only known to within one sample, so the next burst's first active timestamp
    # can come up to a sample *before* one period after the run start: window edges sit 1.5
    # sample intervals early (at most a quarter period, so coarse captures still cut near it).
    dt = (t[-1] - t[0]) / max(t.size - 1, 1)
    early_s = min(1.5 * dt, 0.25 * period_s)
    window = np.floor((ta - run_start + early_s) * burst_hz).astype(np.int64)
    new_burst = new_run.copy()
    new_burst[1:] |= window[1:] != window[:-1]
    starts = np.flatnonzero(new_burst)
    ends = np.append(starts[1:], ta.size) - 1
    vpp = np.maximum.reduceat(hi[active], starts) - np.minimum.reduceat(lo[active], starts)
    return Envelope(ta[starts], vpp, ta[ends], span, baseline, params)

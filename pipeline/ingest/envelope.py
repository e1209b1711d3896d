"""Per-burst peak-to-peak amplitude of a stimulation pulse train, from an oscilloscope capture.

The stimulator emits bursts of biphasic pulses at ``burst_hz`` (50 Hz); only their amplitude is
controlled. A capture is either normal (one value per timestamp) or peak-detect (a min and a max
per timestamp, which is how a long, coarsely sampled capture still shows 300 us pulses).

Detection, in three steps:

1. *noise*: each timestamp's excursion ``e = max(vmax - baseline, baseline - vmin)`` from the
   baseline (median of the per-timestamp mid-range). The capture's quiet part is the fixed point
   of "excursions at most ``level + noise_k * noise``", iterated from its lowest decile (so it holds
   even when stimulation fills most of the capture), where ``level`` is the median and ``noise``
   the scaled median absolute deviation (1.4826 MAD, the standard deviation for Gaussian data) of
   the quiet excursions. ``noise`` is never below ``resolution / sqrt(12)``, the quantisation
   noise of a capture whose values lie on a coarse vertical grid (an 8-bit scope at 50 V/div has
   2 V steps: its noise is mostly 0 with isolated one-step spikes, a MAD of 0).
2. *bursts*: a timestamp is *active* when its excursion exceeds
   ``detect_v = max(threshold_v, level + noise_k * noise)``. Active timestamps closer together
   than ``gap_fraction / burst_hz`` form one burst, and a run of activity longer than one burst
   period (the capture too coarse to separate bursts, or bursts longer than half the period) is
   cut into consecutive windows of one period from its first active timestamp. Each burst's
   amplitude is ``vpp = max(vmax) - min(vmin)`` over it.
3. *trains*: stimulation lasts many burst periods (one control period alone spans 1 to 5
   bursts, and the amplitude changes little from one burst to the next), so a burst is kept
   only when it belongs to a train of at least ``min_train_bursts`` bursts whose onsets follow
   each other one period apart (within the onset timing uncertainty, see
   :func:`burst_envelope`); isolated excursions (an electrical spike, a noise extreme) are
   dropped and counted in ``n_isolated``.

The excursion of noise alone differs between capture kinds (a normal sample is one Gaussian
value; a peak-detect bin holds the extreme of many), which is why the threshold is a location
plus a multiple of the spread of the *measured* quiet excursions rather than a multiple of the
noise standard deviation: with ``noise_k = 10`` and Gaussian noise it lies 6.5 to 7.1 noise
standard deviations out for one sample per timestamp and for peak-detect bins of 2 to 2000
samples alike, a false crossing per timestamp of 4e-11 (one sample) to 1e-7 (2000 samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.constants import DEFAULT_BURST_HZ

__all__ = ["Envelope", "burst_envelope", "held_envelope"]

#: Scale of the median absolute deviation that estimates a Gaussian standard deviation.
MAD_TO_SD = 1.482602218505602
#: Fewest distinct values that make a uniform grid a vertical resolution (a noise-free synthetic
#: train of one or two amplitudes also lies on a grid, of a few levels only).
MIN_GRID_LEVELS = 8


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
        The settings used: ``burst_hz``, ``threshold_v``, ``noise_k``, ``min_train_bursts``,
        ``gap_fraction``.
    warnings : tuple of str
        A silent channel (no burst); the caller adds the file and channel and decides whether
        the silence is expected.
    detect_v : float
        Excursion from the baseline above which a timestamp was active, volts (module docstring).
    noise_level_v : float
        Median excursion of the quiet part, volts.
    noise_v : float
        Robust spread of the quiet part's excursions (1.4826 MAD, at least the quantisation noise),
        volts.
    resolution_v : float
        Vertical resolution of the capture (grid step of its values), volts; 0 when its values lie
        on no coarse grid.
    n_isolated : int
        Bursts above ``detect_v`` dropped for belonging to no train.
    """

    t_s: np.ndarray
    vpp: np.ndarray
    end_s: np.ndarray
    span_s: tuple[float, float]
    baseline_v: float
    params: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    detect_v: float = 0.0
    noise_level_v: float = 0.0
    noise_v: float = 0.0
    resolution_v: float = 0.0
    n_isolated: int = 0

    def __post_init__(self):
        n = self.t_s.shape
        if self.t_s.ndim != 1 or self.vpp.shape != n or self.end_s.shape != n:
            raise ValueError(f"Envelope arrays must be 1-D of equal length, got t_s {self.t_s.shape}, "
                             f"vpp {self.vpp.shape}, end_s {self.end_s.shape}")
        if n[0] and (np.any(np.diff(self.t_s) <= 0) or np.any(self.end_s < self.t_s)):
            raise ValueError("Envelope burst onsets must increase and each end must follow its onset")
        if n[0] and np.any(self.vpp < 0):
            raise ValueError("Envelope.vpp must be >= 0")
        for name in ("detect_v", "noise_level_v", "noise_v", "resolution_v", "n_isolated"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Envelope.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def n_bursts(self) -> int:
        """Number of bursts found."""
        return int(self.t_s.shape[0])


def burst_envelope(t_s, vmin, vmax=None, *, burst_hz: float = DEFAULT_BURST_HZ, threshold_v: float = 1.0,
                   noise_k: float = 10.0, min_train_bursts: int = 2,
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
    burst_hz : float, default :data:`pipeline.constants.DEFAULT_BURST_HZ` (50 Hz)
        Burst repetition rate, Hz (``[stimulator].burst_hz``).
    threshold_v : float, default 1.0
        Smallest detection threshold, volts of excursion from the baseline, whatever the noise:
        the level below which a channel counts as silent (1 V keeps 2 Vpp bursts, a tenth of the
        antagonist amplitude of a 200 Vpp agonist at the smallest 1 % ratio, in a quiet capture).
    noise_k : float, default 10.0
        The threshold is at least the quiet part's median excursion plus ``noise_k`` robust
        spreads of it (module docstring: 6.5-7.1 noise standard deviations, so that noise
        alone crosses it less than once in 1e7 timestamps, while a 20 Vpp burst near motor
        threshold, 10 V out, stays above it for noise up to 1.4 V sd).
    min_train_bursts : int, default 2
        Fewest bursts, one period apart, that make a train; bursts in no such train are dropped.
        1 keeps every burst. Consecutive onsets may differ from ``1 / burst_hz`` by
        ``max(1.5 sample intervals, 5 % of the period)`` (each onset is known to one sample),
        at most half a period.
    gap_fraction : float, default 0.5
        Active timestamps further apart than ``gap_fraction / burst_hz`` seconds belong to
        different bursts (10 ms at 50 Hz: longer than the sub-millisecond rests between the
        pulses of a burst, shorter than the rest between bursts); adjacent timestamps (up to
        1.5 sample intervals apart) never do, and runs of them are cut at one burst period.

    Returns
    -------
    Envelope
        Empty (``n_bursts == 0``) with a warning when no burst train exceeds the threshold.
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
                        ("noise_k", noise_k), ("gap_fraction", gap_fraction)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value}")
    if gap_fraction >= 1:
        raise ValueError(f"gap_fraction must be < 1 (a fraction of the burst period), got {gap_fraction}")
    if isinstance(min_train_bursts, bool) or int(min_train_bursts) != min_train_bursts \
            or min_train_bursts < 1:
        raise ValueError(f"min_train_bursts must be an int >= 1, got {min_train_bursts}")
    params = {"burst_hz": float(burst_hz), "threshold_v": float(threshold_v),
              "noise_k": float(noise_k), "min_train_bursts": int(min_train_bursts),
              "gap_fraction": float(gap_fraction)}

    baseline = float(np.median(0.5 * (lo + hi)))
    excursion = np.maximum(hi - baseline, baseline - lo)
    resolution = _resolution(lo if vmax is None else np.concatenate((lo, hi)))
    level, noise = _quiet_noise(excursion, noise_k, resolution / math.sqrt(12.0))
    detect = max(float(threshold_v), level + noise_k * noise)
    measured = {"detect_v": detect, "noise_level_v": level, "noise_v": noise,
                "resolution_v": resolution}
    span = (float(t[0]), float(t[-1]))
    period_s = 1.0 / burst_hz
    dt = (t[-1] - t[0]) / max(t.size - 1, 1)

    onset, end, vpp = _bursts(t, lo, hi, np.flatnonzero(excursion > detect), period_s, dt,
                              gap_fraction)
    tolerance_s = min(max(1.5 * dt, 0.05 * period_s), 0.5 * period_s)
    keep = _in_train(onset, int(min_train_bursts), period_s, tolerance_s)
    n_isolated = int(keep.size - keep.sum())
    if not keep.any():
        empty = np.empty(0)
        isolated = f" ({n_isolated} isolated, in no train of {min_train_bursts})" if n_isolated else ""
        return Envelope(empty, empty.copy(), empty.copy(), span, baseline, params,
                        (f"no burst train above {detect:.3g} V from the {baseline:.3g} V baseline"
                         f"{isolated}: silent channel, no envelope",),
                        n_isolated=n_isolated, **measured)
    return Envelope(onset[keep], vpp[keep], end[keep], span, baseline, params,
                    n_isolated=n_isolated, **measured)


def held_envelope(t_s, vpp, *, burst_hz: float = DEFAULT_BURST_HZ, end_s: float | None = None,
                  silence_periods: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """Return the stimulation amplitude as a step function of time: 0 Vpp where the bursts stop.

    A burst series says nothing between bursts; held from one burst to the next it is the
    amplitude while the train runs, but held across a silence it keeps the last burst's
    amplitude while the stimulator emits nothing (a controller output clipped to 0 before the
    end of stimulation held a 15 V "envelope" to the end). Where the next burst comes more than
    ``silence_periods`` burst periods after one, and after the last burst where the capture
    continues that long, a 0 Vpp sample is placed ``silence_periods`` burst periods after the
    burst: only there is the silence known (a shorter gap is an undetected burst). Not one
    period after it: a capture aligned to the command's clock, its onsets up to a capture
    sample early, has its last burst up to a sample more than one period before the end of
    stimulation, and a 0 there was read as the amplitude at the end (the measured rise read
    ``-v`` at the first passage instead of the rise).

    Parameters
    ----------
    t_s, vpp : array_like of shape (n,)
        Burst onset times (s, increasing) and amplitudes (Vpp), as :func:`burst_envelope` gives.
    burst_hz : float
        Burst rate, Hz.
    end_s : float, optional
        End of the capture on the same clock (s); None where unknown, and then the last burst
        is held (nothing after it was observed).
    silence_periods : float
        A gap longer than this many burst periods is a silence (> 1), and the 0 Vpp sample
        comes this many periods after the burst. The default 2.5 lets one undetected burst (a
        gap of two periods) pass as the train going on.

    Returns
    -------
    t_s, vpp : ndarray
        The bursts with the 0 Vpp samples inserted, in time order.
    """
    t = np.asarray(t_s, float)
    v = np.asarray(vpp, float)
    if t.shape != v.shape or t.ndim != 1:
        raise ValueError(f"t_s and vpp must be 1-D of equal length, got {t.shape}, {v.shape}")
    if not burst_hz > 0:
        raise ValueError(f"burst_hz must be > 0, got {burst_hz}")
    if not silence_periods > 1:
        raise ValueError(f"silence_periods must be > 1, got {silence_periods}")
    if t.size == 0:
        return t.copy(), v.copy()
    period = 1.0 / burst_hz
    nxt = np.r_[t[1:], np.inf if end_s is None else max(float(end_s), t[-1])]
    off = nxt - t > silence_periods * period
    if end_s is None:
        off[-1] = False
    t_zero = t[off] + silence_periods * period
    out_t = np.concatenate([t, t_zero])
    out_v = np.concatenate([v, np.zeros(t_zero.size)])
    order = np.argsort(out_t, kind="stable")
    return out_t[order], out_v[order]


def _resolution(values: np.ndarray) -> float:
    """Step of the uniform grid all ``values`` lie on (within a thousandth of a step), or 0."""
    levels = np.unique(values)
    if levels.size < MIN_GRID_LEVELS:
        return 0.0
    step = float(np.diff(levels).min())
    steps = (levels - levels[0]) / step
    return step if np.all(np.abs(steps - np.rint(steps)) <= 1e-3) else 0.0


def _quiet_noise(excursion: np.ndarray, noise_k: float, floor_v: float,
                 max_iter: int = 100) -> tuple[float, float]:
    """Median and robust spread (at least ``floor_v``) of the quiet part's excursions."""
    quiet = excursion <= np.quantile(excursion, 0.1)
    for _ in range(max_iter):
        e = excursion[quiet]
        level = float(np.median(e))
        noise = max(MAD_TO_SD * float(np.median(np.abs(e - level))), floor_v)
        grown = excursion <= level + noise_k * noise
        if np.array_equal(grown, quiet):
            break
        quiet = grown
    return level, noise


def _bursts(t, lo, hi, active, period_s, dt, gap_fraction):
    """Onset, last active time and Vpp of each burst from the active timestamp indices."""
    if active.size == 0:
        empty = np.empty(0)
        return empty, empty.copy(), empty.copy()
    ta = t[active]
    new_run = np.empty(ta.size, dtype=bool)
    new_run[0] = True
    # Adjacent samples always belong to one run: where the capture's interval reaches the gap
    # (10 ms peak-detect bins against a 10 ms gap at 50 Hz) the rests between bursts are not
    # sampled, and an interval a rounding error above the gap split one burst in two (a 98 s
    # capture held 5289 bursts for 4900); the period windows below cut such runs instead.
    new_run[1:] = np.diff(ta) > max(gap_fraction * period_s, 1.5 * dt)
    run_start = ta[new_run][np.cumsum(new_run) - 1]
    # Each onset is only known to within one sample, so the next burst's first active timestamp
    # can come up to a sample *before* one period after the run start: window edges sit 1.5
    # sample intervals early (at most a quarter period, so coarse captures still cut near it).
    early_s = min(1.5 * dt, 0.25 * period_s)
    window = np.floor((ta - run_start + early_s) / period_s).astype(np.int64)
    new_burst = new_run.copy()
    new_burst[1:] |= window[1:] != window[:-1]
    starts = np.flatnonzero(new_burst)
    ends = np.append(starts[1:], ta.size) - 1
    vpp = np.maximum.reduceat(hi[active], starts) - np.minimum.reduceat(lo[active], starts)
    return ta[starts], ta[ends], vpp


def _in_train(onset: np.ndarray, m: int, period_s: float, tolerance_s: float) -> np.ndarray:
    """Whether each onset lies in a chain of ``m`` onsets spaced ``period_s +- tolerance_s``."""
    n = onset.size
    if m == 1 or n == 0:
        return np.ones(n, dtype=bool)
    # A burst's successor is the first onset from one period minus the tolerance on; it is
    # linked when it comes no later than one period plus the tolerance. Index n: no successor.
    nxt = np.searchsorted(onset, onset + period_s - tolerance_s, side="left")
    linked = nxt < n
    linked[linked] = onset[nxt[linked]] <= onset[linked] + period_s + tolerance_s
    succ = np.append(np.where(linked, nxt, n), n)
    reach = np.arange(n)
    heads = np.ones(n, dtype=bool)
    for _ in range(m - 1):
        reach = succ[reach]
        heads &= reach < n
    keep = np.zeros(n + 1, dtype=bool)
    reach = np.flatnonzero(heads)
    keep[reach] = True
    for _ in range(m - 1):
        reach = succ[reach]
        keep[reach] = True
    return keep[:n]

"""Clock alignment of an oscilloscope capture with its controller log (DESIGN.md section 4).

The capture's t = 0 is its trigger, the log's t = 0 is the trial start. The offset to add to
capture times to get trial times is found in two steps:

1. *coarse*: the stimulation onset in both, i.e. the first row of the log with stimulation on
   (``stim = 1``, or a non-zero command when the log has no ``stim`` column) against the first
   burst of the capture that starts a train of ``min_train_bursts`` bursts at the burst rate
   (so an isolated noise spike before the train cannot be taken for the onset);
2. *refined*: the measured envelope is zero-order held on the log grid (each log interval
   ``[t_i, t_i+1)`` gets the mean amplitude of the bursts that start in it, 0 when none does)
   and compared with the commanded amplitude, for offsets within ``search_s`` of the coarse one
   in steps of ``step_s``; the offset with the highest cosine similarity
   ``<env, cmd> / (|env| |cmd|)`` over the log intervals lying inside the capture wins (the middle
   of a plateau of equal scores).

Two residuals describe how well the result fits:

- ``residual_s`` (seconds): RMS, over the stimulation on/off transitions of the log that fall
  inside the capture, of the time from each transition to the nearest transition of the same kind
  in the aligned burst train (start of a train; end of a train = last onset + one burst period).
  A run of stimulation is taken from its first to after its last row whose command, times
  ``scale``, the capture can show (above twice the envelope's ``detect_v``, in Vpp): a command
  ramping up from 0 is seen from where it crosses the noise threshold, not from the row where
  stimulation starts;
- ``residual_vpp`` (volts peak-to-peak): RMS of ``env - scale * cmd`` over the compared log
  intervals, ``scale`` being the least-squares gain of measured over commanded amplitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.constants import DEFAULT_BURST_HZ
from pipeline.ingest.envelope import Envelope
from pipeline.ingest.model import ControllerLog

__all__ = ["Alignment", "align_capture", "stimulation_on"]

METHODS = ("onset+xcorr", "onset", "none")


@dataclass(frozen=True)
class Alignment:
    """Offset between a capture's clock and the trial clock, and how well it fits.

    Attributes
    ----------
    offset_s : float or None
        Seconds to add to capture time to get trial time; None when nothing could be aligned
        (see ``reasons["offset_s"]``).
    residual_s : float or None
        RMS time mismatch of the stimulation on/off transitions after alignment, seconds (module
        docstring); None when no transition lies inside the capture.
    method : str
        ``"onset+xcorr"`` (refined), ``"onset"`` (coarse only) or ``"none"``.
    coarse_offset_s : float or None
        The onset-matching offset, seconds.
    correlation : float or None
        Cosine similarity of held envelope and command at ``offset_s`` (1 = proportional).
    scale : float or None
        Least-squares measured Vpp per commanded Vpp at ``offset_s``.
    residual_vpp : float or None
        RMS of ``envelope - scale * command`` over the compared log intervals, Vpp.
    n_edges : int
        Number of log on/off transitions ``residual_s`` was computed from.
    reasons : dict of str to str
        Why a None field is None.
    params : dict
        The settings used.
    warnings : tuple of str
        Poor alignment (large ``residual_s``, low ``correlation``), missing train.
    """

    offset_s: float | None
    residual_s: float | None
    method: str
    coarse_offset_s: float | None = None
    correlation: float | None = None
    scale: float | None = None
    residual_vpp: float | None = None
    n_edges: int = 0
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"Alignment.method must be one of {METHODS}, got {self.method!r}")
        if (self.offset_s is None) != (self.method == "none"):
            raise ValueError("Alignment.offset_s is None exactly when method is 'none'")
        if self.offset_s is not None and not math.isfinite(self.offset_s):
            raise ValueError(f"Alignment.offset_s must be finite, got {self.offset_s}")
        if self.residual_s is not None and not self.residual_s >= 0:
            raise ValueError(f"Alignment.residual_s must be >= 0, got {self.residual_s}")
        for name in ("residual_s", "correlation", "scale", "residual_vpp"):
            if getattr(self, name) is None and self.method != "none" and name not in self.reasons:
                raise ValueError(f"Alignment.{name} is None without a reason")


def stimulation_on(log: ControllerLog) -> np.ndarray:
    """Per-row stimulation flag: the ``stim`` column, else ``command_vpp > 0``."""
    if log.stim is not None:
        return np.asarray(log.stim, dtype=bool)
    return np.asarray(log.command_vpp) > 0


def align_capture(log: ControllerLog, envelope: Envelope, *, burst_hz: float = DEFAULT_BURST_HZ,
                  search_s: float = 1.0, step_s: float | None = None,
                  min_train_bursts: int = 3, edge_gap_periods: float = 2.5,
                  warn_residual_s: float = 0.25, warn_correlation: float = 0.8) -> Alignment:
    """Find the offset that puts a capture on the trial clock of its log.

    Parameters
    ----------
    log : ControllerLog
        The trial's controller log (``t_s`` from trial start, ``command_vpp``, ``stim``).
    envelope : Envelope
        The measured bursts of the agonist channel, on the capture clock.
    burst_hz : float, default :data:`pipeline.constants.DEFAULT_BURST_HZ` (50 Hz)
        Burst repetition rate, Hz.
    search_s : float, default 1.0
        Half-width of the refinement search around the coarse offset, seconds.
    step_s : float, optional
        Step of the refinement search, seconds. Default: a quarter of the shorter of the log
        period and the burst period (the score only changes when a burst crosses a log row).
    min_train_bursts : int, default 3
        Bursts in a row, at the burst rate, that make the capture's stimulation onset.
    edge_gap_periods : float, default 2.5
        A pause longer than this many burst periods ends a burst train (for ``residual_s``).
    warn_residual_s : float, default 0.25
        Warn when ``residual_s`` exceeds this, seconds.
    warn_correlation : float, default 0.8
        Warn when the refined correlation is below this.

    Returns
    -------
    Alignment
    """
    t = np.asarray(log.t_s, dtype=float)
    cmd = np.asarray(log.command_vpp, dtype=float)
    on = stimulation_on(log)
    period_log_s = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    period_burst_s = 1.0 / burst_hz
    if step_s is None:
        step_s = 0.25 * min(period_burst_s, period_log_s if period_log_s > 0 else period_burst_s)
    params = {"burst_hz": float(burst_hz), "search_s": float(search_s), "step_s": float(step_s),
              "min_train_bursts": int(min_train_bursts), "edge_gap_periods": float(edge_gap_periods),
              "warn_residual_s": float(warn_residual_s), "warn_correlation": float(warn_correlation)}
    for name in ("burst_hz", "search_s", "step_s", "edge_gap_periods"):
        if not (math.isfinite(params[name]) and params[name] > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {params[name]}")
    if min_train_bursts < 1:
        raise ValueError(f"min_train_bursts must be an int >= 1, got {min_train_bursts}")

    def unaligned(reason: str) -> Alignment:
        return Alignment(None, None, "none", reasons={"offset_s": reason, "residual_s": reason},
                         params=params, warnings=(f"capture not aligned: {reason}",))

    if not on.any():
        return unaligned("the log has no row with stimulation on")
    if envelope.n_bursts == 0:
        return unaligned("the capture has no stimulation burst")

    warnings = []
    b = envelope.t_s
    train = _first_train(b, min_train_bursts, period_burst_s)
    if train is None:
        train = 0
        warnings.append(f"no train of {min_train_bursts} bursts at {burst_hz:g} Hz in the capture; "
                        "onset taken from its first burst")
    coarse = float(t[np.argmax(on)] - b[train])

    reasons: dict[str, str] = {}
    deltas = coarse + step_s * np.arange(-math.ceil(search_s / step_s),
                                         math.ceil(search_s / step_s) + 1)
    score, scale, rms = _match(t, cmd, period_log_s, envelope, deltas)
    if np.isfinite(score).any():
        best = _plateau_middle(score)
        offset, method = float(deltas[best]), "onset+xcorr"
        correlation, gain, residual_vpp = float(score[best]), float(scale[best]), float(rms[best])
        if correlation < warn_correlation:
            warnings.append(f"poor capture/log match: envelope vs command correlation "
                            f"{correlation:.2f} < {warn_correlation:g}")
    else:
        offset, method = coarse, "onset"
        correlation = gain = residual_vpp = None
        why = "no log interval with a non-zero command lies inside the capture"
        reasons.update(correlation=why, scale=why, residual_vpp=why)

    # A burst only shows once its amplitude clears the capture's detection threshold: a train
    # that starts with a ramp from 0 (the PI command, the stimulator's own start ramp) is seen
    # late by how long the ramp takes to cross it, which says nothing about the clocks.
    visible = on if gain is None else on & (gain * cmd > 2.0 * envelope.detect_v)
    residual_s, n_edges = _edge_residual(t, on, visible, envelope, offset, period_burst_s,
                                         edge_gap_periods * period_burst_s)
    if residual_s is None:
        reasons["residual_s"] = ("no stimulation on/off transition of the log (with an amplitude "
                                 "above the capture's detection threshold) lies inside the capture")
    elif residual_s > warn_residual_s:
        warnings.append(f"poor capture/log alignment: on/off transitions differ by "
                        f"{residual_s:.3f} s RMS (> {warn_residual_s:g} s)")
    return Alignment(offset, residual_s, method, coarse_offset_s=coarse, correlation=correlation,
                     scale=gain, residual_vpp=residual_vpp, n_edges=n_edges, reasons=reasons,
                     params=params, warnings=tuple(warnings))


def _first_train(b: np.ndarray, m: int, period_s: float) -> int | None:
    """Index of the first burst followed by ``m - 1`` more within ``(m - 0.5)`` periods."""
    if b.size < m:
        return None
    ok = np.flatnonzero(b[m - 1:] - b[:b.size - m + 1] <= (m - 0.5) * period_s)
    return int(ok[0]) if ok.size else None


def _match(t, cmd, period_log_s, envelope: Envelope, deltas, *, chunk: int = 64):
    """Cosine similarity, gain and RMS mismatch of held envelope vs command, per candidate offset.

    ``chunk`` candidates at a time (bounding memory to a few ``chunk x n_bursts`` arrays).
    """
    parts = [_match_chunk(t, cmd, period_log_s, envelope, deltas[i:i + chunk])
             for i in range(0, deltas.size, chunk)]
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def _match_chunk(t, cmd, period_log_s, envelope: Envelope, deltas):
    """Run :func:`_match` for a few candidates at once.

    Burst ``k`` shifted by ``deltas[c]`` falls in log interval ``searchsorted(t, b_k + delta_c)
    - 1``; a flat index ``c * n + i`` bins them.
    """
    n, nc = t.size, deltas.size
    last_s = t[-1] + (period_log_s if period_log_s > 0 else 0.0)
    shifted = envelope.t_s[None, :] + deltas[:, None]
    row = np.searchsorted(t, shifted, side="right") - 1
    inside = (row >= 0) & (shifted < last_s)
    flat = (np.arange(nc)[:, None] * n + row)[inside]
    vpp = np.broadcast_to(envelope.vpp, shifted.shape)[inside]
    counts = np.bincount(flat, minlength=nc * n).reshape(nc, n)
    sums = np.bincount(flat, weights=vpp, minlength=nc * n).reshape(nc, n)
    held = sums / np.maximum(counts, 1)
    row_end = np.append(t[1:], last_s)
    valid = (t[None, :] >= envelope.span_s[0] + deltas[:, None]) & \
            (row_end[None, :] <= envelope.span_s[1] + deltas[:, None])
    c = np.where(valid, cmd[None, :], 0.0)
    e = np.where(valid, held, 0.0)
    ec, cc, ee = (e * c).sum(axis=1), (c * c).sum(axis=1), (e * e).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.where((cc > 0) & (ee > 0), ec / np.sqrt(cc * ee), -np.inf)
        scale = np.where(cc > 0, ec / cc, np.nan)
        n_valid = valid.sum(axis=1)
        rms = np.sqrt(((e - scale[:, None] * c) ** 2).sum(axis=1) / np.maximum(n_valid, 1))
    return score, scale, rms


def _plateau_middle(score: np.ndarray) -> int:
    """Middle index of the run of (numerically) maximal scores that holds the first maximum."""
    top = int(np.argmax(score))
    level = score[top] - 1e-9 * max(1.0, abs(score[top]))
    end = top
    while end + 1 < score.size and score[end + 1] >= level:
        end += 1
    return (top + end) // 2


def _edge_residual(t, on, visible, envelope: Envelope, offset_s, period_s, gap_s):
    """RMS time from each log on/off transition to the nearest aligned train start/end.

    The transitions of a stimulation run (rows where ``on``) are taken at its first and after its
    last ``visible`` row (amplitude above the capture's threshold); a run with no visible row
    has none.
    """
    b = envelope.t_s + offset_s
    span0, span1 = envelope.span_s[0] + offset_s, envelope.span_s[1] + offset_s
    gap = np.flatnonzero(np.diff(b) > gap_s)
    starts = np.concatenate(([b[0]], b[gap + 1]))
    ends = np.concatenate((b[gap], [b[-1]])) + period_s
    # A train cut by the start or end of the capture says nothing about the stimulation edge.
    starts = starts[starts - span0 > period_s]
    ends = ends[span1 - ends > period_s]
    first = np.flatnonzero(on & ~np.r_[False, on[:-1]])
    last = np.flatnonzero(on & ~np.r_[on[1:], False])
    rows = np.flatnonzero(visible)
    if rows.size:
        shown_from = rows[np.minimum(np.searchsorted(rows, first), rows.size - 1)]
        shown_to = rows[np.maximum(np.searchsorted(rows, last, side="right") - 1, 0)]
        shown = (shown_from >= first) & (shown_from <= last)
        # Like the transitions themselves: a run on from the first row has no on transition,
        # one still on at the last row no off transition.
        log_on = t[shown_from[shown & (first > 0)]]
        log_off = t[shown_to[shown & (last < t.size - 1)] + 1]
    else:
        log_on = log_off = np.empty(0)
    diffs = []
    for log_edges, capture_edges in ((log_on, starts), (log_off, ends)):
        seen = log_edges[(log_edges > span0 + period_s) & (log_edges < span1 - period_s)]
        if seen.size and capture_edges.size:
            nearest = np.abs(capture_edges[None, :] - seen[:, None]).min(axis=1)
            diffs.append(nearest)
    if not diffs:
        return None, 0
    d = np.concatenate(diffs)
    return float(np.sqrt(np.mean(d ** 2))), int(d.size)

"""Goniometer slip detection (flagging only: the angle and the metrics are left as they are).

A slip is the goniometer's strap sliding on the leg: the recorded angle steps by 1-2 deg between
two consecutive log rows and stays shifted. The leg itself cannot do that: its angle and velocity
are continuous, so across any row boundary the recorded angle is explained by a smooth trend plus
measurement noise of variance ``r``. At each boundary ``k`` (between rows ``k - 1`` and ``k``) a
straight line is fitted to the ``window_rows`` rows before and another to the ``window_rows``
rows after; the step is the difference of the two lines at the boundary's midpoint. Velocity on
either side is thus explained (a fast movement is a slope, a movement onset a change of slope),
and only a level discontinuity remains. On uniformly spaced rows the two extrapolations are fixed
linear combinations of the samples, so every boundary is scored with one correlation (no loop
per sample). The score is the step over its noise standard deviation
``sqrt(r (|h_before|^2 + |h_after|^2))``.

A candidate is kept when

- ``|score| >= z_min`` and ``|step| >= min_step_deg``;
- both sides are locally smooth: the RMS residual of each line is at most ``fit_rms_factor``
  sqrt(r) (a curving transient, which a line does not follow, is not a step);
- it is the largest ``|score|`` within ``window_rows`` rows (one slip is one event).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.params import SLIP_DEFAULTS

__all__ = ["Slip", "detect_slips", "DEFAULT_SLIP_PARAMS"]

DEFAULT_SLIP_PARAMS = SLIP_DEFAULTS


@dataclass(frozen=True)
class Slip:
    """One suspected goniometer slip.

    Attributes
    ----------
    time_s : float
        Time of the first row after the step, seconds (the log's clock).
    step_deg : float
        Estimated step (after minus before), degrees.
    score : float
        Step over its noise standard deviation (signed like the step), dimensionless.
    """

    time_s: float
    step_deg: float
    score: float

    def __post_init__(self):
        for name in ("time_s", "step_deg", "score"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Slip.{name} must be finite")
        if self.step_deg * self.score < 0:
            raise ValueError("Slip.score must have the sign of step_deg")

    def to_dict(self) -> dict:
        """Return the JSON-ready slip (``t_s``, ``step_deg``, ``score``)."""
        return {"t_s": self.time_s, "step_deg": self.step_deg, "score": self.score}


def _side_fit(w: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares polynomial through rows 0..w-1: edge weights and an orthonormal basis.

    ``weights @ y`` is the fitted polynomial read at row ``w - 0.5`` (half a row past the last
    sample: the boundary's midpoint); ``basis`` (w, degree + 1) has orthonormal columns spanning
    the polynomials, so the residual sum of squares is ``|y|^2 - |basis.T @ y|^2``.
    """
    x = (np.arange(w, dtype=float) - (w - 1) / 2) / w
    vander = np.vander(x, degree + 1)
    x0 = (w - 0.5 - (w - 1) / 2) / w
    weights = np.vander([x0], degree + 1)[0] @ np.linalg.pinv(vander)
    basis, _ = np.linalg.qr(vander)
    return weights, basis


def _fit_rms(y: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """RMS residual of the polynomial fit on every window ``y[i:i + w]``, shape (n - w + 1,)."""
    w, p = basis.shape
    rss = np.correlate(y * y, np.ones(w), "valid")
    for j in range(p):
        rss = rss - np.correlate(y, basis[:, j], "valid") ** 2
    return np.sqrt(np.maximum(rss, 0.0) / max(w - p, 1))


def detect_slips(t_s, angle_deg, *, smoothed=None, r_deg2: float | None = None,
                 window_rows: int = DEFAULT_SLIP_PARAMS["window_rows"],
                 z_min: float = DEFAULT_SLIP_PARAMS["z_min"],
                 min_step_deg: float = DEFAULT_SLIP_PARAMS["min_step_deg"],
                 fit_rms_factor: float = DEFAULT_SLIP_PARAMS["fit_rms_factor"],
                 r_floor_deg2: float = DEFAULT_SLIP_PARAMS["r_floor_deg2"],
                 degree: int = DEFAULT_SLIP_PARAMS["degree"]) -> tuple[Slip, ...]:
    """Suspected goniometer slips in one recorded angle.

    Parameters
    ----------
    t_s : array_like of shape (n_rows,)
        Row times, seconds, increasing (regular log rows; the detector works in rows).
    angle_deg : array_like of shape (n_rows,)
        Recorded angle, degrees. NaN rows are dropped (the boundary then spans the gap).
    smoothed : SmoothedAngle, optional
        The smoother's result for the same rows; its ``r`` is used when ``r_deg2`` is None.
    r_deg2 : float, optional
        Measurement noise variance, deg^2 (noise plus quantisation). Default: ``smoothed.r``,
        else ``var(diff(diff(angle))) / 6`` (white noise; the trend's second difference is small).
    window_rows : int
        Rows fitted by a line on each side of a boundary (default 8: 0.16-0.4 s at 20-50 ms rows,
        short enough that the leg's angle is close to a line over it).
    z_min : float
        Minimum ``|step| / sd(step)`` (default 10: on souza2019 seeds 1-3 no clean trial has a
        smooth-sided boundary scoring above it, while 9 of the 19 slips do; see README).
    min_step_deg : float
        Minimum ``|step|``, degrees (default 0.5; the simulated slips are 0.8-2.5 deg).
    fit_rms_factor : float
        Maximum RMS residual of each side's line, in units of ``sqrt(r)`` (default 2.6; pure
        noise exceeds 2 in 5e-4 of the windows, a curving transient often does).
    r_floor_deg2 : float
        Lower bound on ``r``, deg^2 (default 0.005): a baseline on one ADC count reads r ~ 0.
    degree : int
        Degree of the polynomial fitted on each side (default 1, a line: on souza2019 a
        quadratic's larger extrapolation variance lost more slips than its smaller bias saved).

    Returns
    -------
    tuple of Slip
        In time order; empty when the record is shorter than ``2 * window_rows`` rows.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError("t_s and angle_deg must be 1-D arrays of the same length")
    if window_rows < 3:
        raise ValueError("window_rows must be at least 3")
    keep = np.isfinite(y) & np.isfinite(t)
    t, y = t[keep], y[keep]
    w = int(window_rows)
    if y.size < 2 * w:
        return ()
    if r_deg2 is None:
        r_deg2 = smoothed.r if smoothed is not None else float(np.var(np.diff(y, 2)) / 6.0)
    r = max(float(r_deg2), r_floor_deg2)

    h_before, basis = _side_fit(w, degree)
    h_after = h_before[::-1]
    # level_before[j] is the line through y[j:j+w] read at the boundary before row j + w.
    level_before = np.correlate(y, h_before, "valid")
    level_after = np.correlate(y, h_after, "valid")
    rms = _fit_rms(y, basis)
    # Boundary rows k = w .. n - w: before window y[k-w:k] (index k-w), after y[k:k+w] (index k).
    k = np.arange(w, y.size - w + 1)
    step = level_after[k] - level_before[k - w]
    sd = math.sqrt(r * (np.sum(h_before ** 2) + np.sum(h_after ** 2)))
    score = step / sd
    smooth_sides = np.maximum(rms[k - w], rms[k]) <= fit_rms_factor * math.sqrt(r)
    cand = (np.abs(score) >= z_min) & (np.abs(step) >= min_step_deg) & smooth_sides

    slips = []
    abs_score = np.abs(score)
    for i in np.flatnonzero(cand):
        lo, hi = max(0, i - w), min(abs_score.size, i + w + 1)
        if abs_score[i] < abs_score[lo:hi].max():
            continue
        slips.append(Slip(time_s=float(t[k[i]]), step_deg=float(step[i]), score=float(score[i])))
    return tuple(slips)

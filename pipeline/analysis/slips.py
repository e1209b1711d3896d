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

``r`` is by default what the lines themselves leave: a low quantile (0.25) over the record of
every window's residual variance, scaled by the chi-square quantile (``noise_source
"residual"``). It is read from hundreds of windows, where the smoother's ``R`` comes from the
ten baseline rows: on the souza2019 twin (seeds 0-5, 372 trials) the smoother's ``R`` is
0.31-1.94 times the true noise variance (5-95 % of trials, extremes 0.16 and 3.14; 0.41-2.17
while it counted the quantisation twice), the residual estimate 0.85-1.42 (0.65 and 3.87). Windows that the leg's movement curves only raise
their own residual: with a share ``c`` of them curved the estimate is at most
``chi2.ppf(0.25 / (1 - c)) / chi2.ppf(0.25)`` times the noise (1.55 at half, 2.3 at two thirds),
where the median would follow the movement from half on.

A candidate is kept when

- ``|step| >= min_step_deg`` and ``|score| >= z_min``, or ``|score| >= z_min_still`` where the
  leg is still: both side lines slower than ``still_deg_s``. Where the leg moves (the rise
  after onset, the fall after the stimulation stops) a change of acceleration inside the windows
  biases the two extrapolations apart, and slip-free twin trials score up to 9.5 there; where
  it is still they score as noise does (at most 4.9 on seeds 0-5). These are the boundaries
  that are the largest ``|score|`` of their neighbourhood (the last rule): next to a larger,
  rougher one a smooth-sided boundary reaches 10.4 moving and 5.1 still;
- both sides are locally smooth: the RMS residual of each line is at most ``fit_rms_factor``
  sqrt(r) (a curving transient, which a line does not follow, is not a step);
- it is the largest ``|score|`` within ``window_rows`` rows (one slip is one event).

What the detector cannot see: a slip whose step is below about 6 noise standard deviations in a
still phase, or 10 while the leg moves (docs/ACCURACY.md, "Open", Slips).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.params import SLIP_DEFAULTS

__all__ = ["Slip", "detect_slips", "residual_noise", "DEFAULT_SLIP_PARAMS"]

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


def residual_noise(rms: np.ndarray, dof: int, quantile: float = 0.25) -> float:
    """Measurement noise variance from the windows' residuals, deg^2.

    Parameters
    ----------
    rms : ndarray
        RMS residual of every window's fit (``sqrt(RSS / dof)``), degrees.
    dof : int
        Degrees of freedom of each window's residual (rows minus fitted coefficients).
    quantile : float
        Quantile of the windows' ``rms^2`` read (default 0.25).

    Returns
    -------
    float
        ``quantile_q(rms^2) / (chi2_dof.ppf(q) / dof)``: for white noise of variance ``r``
        every ``rms^2`` is ``r chi2_dof / dof``, so this is ``r``. Windows that a movement
        curves only raise their own ``rms``: with a share ``c < 1 - q`` of them curved the
        estimate is at most ``chi2_dof.ppf(q / (1 - c)) / chi2_dof.ppf(q)`` times ``r``.

    Raises
    ------
    ValueError
        No windows, ``dof`` below 1 or ``quantile`` outside (0, 1) (the scale would be NaN,
        infinite or zero).
    """
    from scipy.stats import chi2

    rms = np.asarray(rms, dtype=float)
    if rms.size == 0 or dof < 1 or not 0.0 < quantile < 1.0:
        raise ValueError(f"residual_noise needs windows, dof >= 1 and 0 < quantile < 1; got "
                         f"{rms.size} windows, dof {dof}, quantile {quantile}")
    return float(np.quantile(rms ** 2, quantile) / (chi2.ppf(quantile, dof) / dof))


def _side_slope(y: np.ndarray, w: int) -> np.ndarray:
    """Slope of the least-squares line through every window ``y[i:i + w]``, degrees per row."""
    x = np.arange(w, dtype=float) - (w - 1) / 2
    return np.correlate(y, x / np.sum(x * x), "valid")


def _noise_variance(rms, dof, *, smoothed, r_deg2, noise_source, quantile) -> float:
    """Return the ``r`` of the score, deg^2, before the floor (see :func:`detect_slips`)."""
    if r_deg2 is not None:
        return float(r_deg2)
    if noise_source == "residual":
        return residual_noise(rms, dof, quantile)
    if noise_source == "smoother":
        if smoothed is None:
            raise ValueError("noise_source 'smoother' needs the smoother's result (smoothed=)")
        return float(smoothed.r)
    raise ValueError(f"noise_source must be 'residual' or 'smoother', not {noise_source!r}")


def detect_slips(t_s, angle_deg, *, smoothed=None, r_deg2: float | None = None,
                 window_rows: int = DEFAULT_SLIP_PARAMS["window_rows"],
                 z_min: float = DEFAULT_SLIP_PARAMS["z_min"],
                 z_min_still: float = DEFAULT_SLIP_PARAMS["z_min_still"],
                 still_deg_s: float = DEFAULT_SLIP_PARAMS["still_deg_s"],
                 min_step_deg: float = DEFAULT_SLIP_PARAMS["min_step_deg"],
                 fit_rms_factor: float = DEFAULT_SLIP_PARAMS["fit_rms_factor"],
                 r_floor_deg2: float = DEFAULT_SLIP_PARAMS["r_floor_deg2"],
                 degree: int = DEFAULT_SLIP_PARAMS["degree"],
                 noise_source: str = DEFAULT_SLIP_PARAMS["noise_source"],
                 noise_quantile: float = DEFAULT_SLIP_PARAMS["noise_quantile"]) -> tuple[Slip, ...]:
    """Suspected goniometer slips in one recorded angle.

    Parameters
    ----------
    t_s : array_like of shape (n_rows,)
        Row times, seconds, increasing (regular log rows; the detector works in rows).
    angle_deg : array_like of shape (n_rows,)
        Recorded angle, degrees. NaN rows are dropped (the boundary then spans the gap).
    smoothed : SmoothedAngle, optional
        The smoother's result for the same rows; its ``r`` is used with ``noise_source
        "smoother"`` (required then).
    r_deg2 : float, optional
        Measurement noise variance, deg^2 (noise plus quantisation). When given it is used
        whatever ``noise_source`` says.
    window_rows : int
        Rows fitted by a line on each side of a boundary (default 8: 0.16-0.4 s at 20-50 ms rows,
        short enough that the leg's angle is close to a line over it).
    z_min : float
        Minimum ``|step| / sd(step)`` where the leg moves (default 10: on the souza2019 twin,
        seeds 0-5, slip-free trials score up to 9.5 at smooth-sided moving boundaries that are
        the largest of their neighbourhood, in the rise and the fall, where a line misses the
        change of acceleration).
    z_min_still : float
        Minimum ``|step| / sd(step)`` where the leg is still (default 6). There the score is
        noise over its sd: one boundary in a million exceeds 4.9, and a residual ``r`` as low
        as the twin's lowest (0.65 of the true variance) raises a score by 1.24, to 6.1.
        Slip-free twin trials score at most 4.9 at still boundaries that are the largest of
        their neighbourhood (seeds 0-5).
    still_deg_s : float
        Speed below which the leg counts as still: the slopes of both side lines, deg/s
        (default 3; the twin's holds drift at 0-2 deg/s, its rise moves at 10-45 deg/s).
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
    noise_source : {"residual", "smoother"}
        Where ``r`` comes from when ``r_deg2`` is None (default "residual": the
        ``noise_quantile`` quantile of this record's windows' residual variances, scaled to the
        noise variance, :func:`residual_noise`; "smoother": ``smoothed.r``, estimated from the
        baseline rows).
    noise_quantile : float
        Quantile of the windows' residual variances that "residual" reads (default 0.25: low,
        so that the windows a movement curves raise it little: module docstring).

    Returns
    -------
    tuple of Slip
        In time order; empty when the record is shorter than ``2 * window_rows`` rows.

    Raises
    ------
    ValueError
        Arrays of different shapes, ``window_rows`` below 3 or not above ``degree + 1``, an
        unknown ``noise_source``, or ``noise_source "smoother"`` without ``smoothed``.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError("t_s and angle_deg must be 1-D arrays of the same length")
    if window_rows < 3 or window_rows <= degree + 1:
        raise ValueError("window_rows must be at least 3 and more than degree + 1")
    keep = np.isfinite(y) & np.isfinite(t)
    t, y = t[keep], y[keep]
    w = int(window_rows)
    if y.size < 2 * w:
        return ()
    h_before, basis = _side_fit(w, degree)
    rms = _fit_rms(y, basis)
    r = max(_noise_variance(rms, w - degree - 1, smoothed=smoothed, r_deg2=r_deg2,
                            noise_source=noise_source, quantile=noise_quantile), r_floor_deg2)

    h_after = h_before[::-1]
    # level_before[j] is the line through y[j:j+w] read at the boundary before row j + w.
    level_before = np.correlate(y, h_before, "valid")
    level_after = np.correlate(y, h_after, "valid")
    # Boundary rows k = w .. n - w: before window y[k-w:k] (index k-w), after y[k:k+w] (index k).
    k = np.arange(w, y.size - w + 1)
    step = level_after[k] - level_before[k - w]
    sd = math.sqrt(r * (np.sum(h_before ** 2) + np.sum(h_after ** 2)))
    score = step / sd
    smooth_sides = np.maximum(rms[k - w], rms[k]) <= fit_rms_factor * math.sqrt(r)
    slope = np.abs(_side_slope(y, w)) / float(np.median(np.diff(t)))
    still = np.maximum(slope[k - w], slope[k]) <= still_deg_s
    z_needed = np.where(still, z_min_still, z_min)
    cand = (np.abs(score) >= z_needed) & (np.abs(step) >= min_step_deg) & smooth_sides

    slips = []
    abs_score = np.abs(score)
    for i in np.flatnonzero(cand):
        lo, hi = max(0, i - w), min(abs_score.size, i + w + 1)
        if abs_score[i] < abs_score[lo:hi].max():
            continue
        slips.append(Slip(time_s=float(t[k[i]]), step_deg=float(step[i]), score=float(score[i])))
    return tuple(slips)

"""Trajectory correlation between trials (the source's "fator de correlação").

The source gives no definition; its values are reproduced by the Pearson correlation of the two
angle curves aligned at stimulation onset and truncated to the shorter record
(souza2019-methods.md section 5). Here both curves are resampled by linear interpolation on one
grid ``0, dt, 2 dt, ...`` (seconds after onset) up to the end of the shorter record, so trials
logged at different periods can be compared.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["TrialCorrelation", "trial_correlation", "correlation_matrix"]


@dataclass(frozen=True)
class TrialCorrelation:
    """Pearson correlation of two onset-aligned angle trajectories.

    Attributes
    ----------
    r : float or None
        Pearson r; None (with ``reason``) when it is undefined (fewer than 3 common grid points or
        a constant trajectory).
    n : int
        Number of common grid points used.
    dt_s : float
        Grid step, seconds.
    reason : str or None
        Why ``r`` is None.
    """

    r: float | None
    n: int
    dt_s: float
    reason: str | None = None

    def __post_init__(self):
        if (self.r is None) == (self.reason is None):
            raise ValueError("TrialCorrelation needs exactly one of r and reason")
        if self.r is not None and not -1.0 - 1e-12 <= self.r <= 1.0 + 1e-12:
            raise ValueError(f"r must lie in [-1, 1], got {self.r}")
        if self.n < 0 or not self.dt_s > 0:
            raise ValueError(f"need n >= 0 and dt_s > 0, got n={self.n}, dt_s={self.dt_s}")


def _check(t_s, theta_deg, name):
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(theta_deg, dtype=float)
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(f"trajectory {name}: t and theta must be 1-D of equal length")
    keep = np.isfinite(t) & np.isfinite(y)
    t, y = t[keep], y[keep]
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError(f"trajectory {name}: need >= 2 finite samples at increasing times")
    return t, y


def _resample(t, y, dt, name, length=None):
    """Values on the grid k*dt, k = 0 .. (up to the record end, or ``length`` points)."""
    if t[0] > 0.5 * dt + 1e-9:
        raise ValueError(
            f"trajectory {name} starts {t[0]:.4g} s after onset: times must be relative to "
            "stimulation onset and cover it"
        )
    n = int(math.floor(t[-1] / dt + 1e-9)) + 1 if length is None else length
    return np.interp(np.arange(n) * dt, t, y)


def _median_step(t):
    return float(np.median(np.diff(t)))


def _pearson(a, b):
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return None if den == 0 else float(a @ b) / den


def trial_correlation(t_a_s, theta_a_deg, t_b_s, theta_b_deg, *, dt_s=None) -> TrialCorrelation:
    """Pearson r between two trials' angle trajectories, aligned at stimulation onset.

    Parameters
    ----------
    t_a_s, t_b_s : array_like of shape (n_a,), (n_b,)
        Times relative to each trial's stimulation onset, seconds (must cover t = 0).
    theta_a_deg, theta_b_deg : array_like
        Angles relative to baseline, degrees (NaN samples are dropped).
    dt_s : float, optional
        Common grid step; default the larger of the two median sampling steps.

    Returns
    -------
    TrialCorrelation
    """
    ta, ya = _check(t_a_s, theta_a_deg, "a")
    tb, yb = _check(t_b_s, theta_b_deg, "b")
    dt = max(_median_step(ta), _median_step(tb)) if dt_s is None else float(dt_s)
    if not dt > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    ga = _resample(ta, ya, dt, "a")
    gb = _resample(tb, yb, dt, "b")
    n = min(ga.size, gb.size)
    if n < 3:
        return TrialCorrelation(None, n, dt, "fewer than 3 common grid points")
    r = _pearson(ga[:n], gb[:n])
    if r is None:
        return TrialCorrelation(None, n, dt, "a trajectory is constant over the common span")
    return TrialCorrelation(r, n, dt)


def correlation_matrix(
    trajectories: Mapping[Hashable, tuple], *, dt_s: float | None = None
) -> tuple[list, np.ndarray, np.ndarray]:
    """Pairwise :func:`trial_correlation` of many trajectories at once.

    Every trajectory is resampled once on the grid ``k * dt_s``; the pairwise sums over the
    shorter record come from cumulative sums and one matrix-vector product per trajectory.

    Parameters
    ----------
    trajectories : mapping key -> (t_s, theta_deg)
        Onset-relative times (seconds) and baseline-relative angles (degrees).
    dt_s : float, optional
        Common grid step; default the largest median sampling step over all trajectories (so a
        pair's r equals ``trial_correlation(..., dt_s=dt_s)`` with that step).

    Returns
    -------
    keys : list
        Keys in the order of the matrices' rows.
    r : ndarray of shape (n_keys, n_keys)
        Pearson r (NaN where undefined; 1 on the diagonal of non-constant trajectories).
    n : ndarray of shape (n_keys, n_keys), int
        Number of common grid points per pair.
    """
    keys = list(trajectories)
    checked = [_check(*trajectories[k], repr(k)) for k in keys]
    if not checked:
        return keys, np.empty((0, 0)), np.empty((0, 0), dtype=int)
    dt = max(_median_step(t) for t, _ in checked) if dt_s is None else float(dt_s)
    if not dt > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    grids = [_resample(t, y, dt, repr(k)) for k, (t, y) in zip(keys, checked, strict=True)]
    lengths = np.array([g.size for g in grids])
    m = len(grids)
    Y = np.zeros((m, int(lengths.max())))
    for i, g in enumerate(grids):
        # Pearson r ignores shifts; centring first keeps the running sums free of cancellation.
        Y[i, : g.size] = g - g.mean()
    # S1[i, L] = sum of the first L values of trajectory i, S2 the same for squares.
    S1 = np.concatenate([np.zeros((m, 1)), np.cumsum(Y, axis=1)], axis=1)
    S2 = np.concatenate([np.zeros((m, 1)), np.cumsum(Y * Y, axis=1)], axis=1)
    n = np.minimum.outer(lengths, lengths)
    cross = np.empty((m, m))
    for i in range(m):
        # Pairs in which i is the shorter (or equal) record are summed over i's length.
        L = lengths[i]
        shorter = lengths >= L
        cross[i, shorter] = Y[shorter, :L] @ Y[i, :L]
        cross[shorter, i] = cross[i, shorter]
    rows = np.arange(m)
    sa = S1[rows[:, None], n]
    sb = S1[rows[None, :], n]
    qa = S2[rows[:, None], n]
    qb = S2[rows[None, :], n]
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = cross - sa * sb / n
        var = (qa - sa * sa / n) * (qb - sb * sb / n)
        r = cov / np.sqrt(var)
    r[(n < 3) | ~(var > 0)] = np.nan
    return keys, np.clip(r, -1.0, 1.0), n

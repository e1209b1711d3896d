"""Trajectory correlation between trials (the source's "fator de correlação"), docs/statistics.md.

The source gives no definition; its values are reproduced by the Pearson correlation of the two
angle curves aligned at stimulation onset and truncated to the shorter record
(souza2019-methods.md section 5). Here both curves are resampled by linear interpolation on one
grid ``0, dt, 2 dt, ...`` (seconds after onset; ``dt`` the coarser log period, so the grid is the
log grid) and compared on their **common stimulation window**: from onset to the shorter of the
two stimulation ends (``window_a_s``, ``window_b_s``: stimulation durations). A record runs about
2 s past the end of its stimulation; truncating at the shorter *record* instead would set one
trial's relaxation against the other's stimulation (two identical legs stimulated 30 s and 93 s:
r = 0.669 instead of 1).

Beside r, every pair carries

- ``r_shape``, the shape-only agreement: each trajectory divided by its target, compared by
  Lin's concordance coefficient ``2 s_ab / (s_a^2 + s_b^2 + (m_a - m_b)^2)``. Pearson r is
  unchanged by dividing by a target (it ignores gain and offset), so the shape variant needs a
  measure that sees them: two legs that trace the same fraction-of-target curve get 1, a leg that
  reaches 60 % of its target where the other reaches 100 % gets less even when r is 1;
- ``n_eff``, the effective number of independent samples behind r (Bartlett; Pyper & Peterman
  1998): ``1/n_eff = 1/n + (2/n) sum_{j=1}^{n/5} (n - j)/n rho_a(j) rho_b(j)`` with ``rho`` the
  sample autocorrelations over the window, clamped to ``n``; ``p_eff`` the two-sided p-value of
  r with ``n_eff - 2`` degrees of freedom. Step responses are smooth, so ``n_eff`` is a few
  tens of samples at most, not the hundreds of grid points ``n`` counts.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

#: The comparison rule in one sentence, for the report and the tables' documentation.
CORRELATION_RULE = (
    "Pearson r of the two trials' smoothed angles, aligned at stimulation onset and resampled on "
    "the log grid, over their common stimulation window (from onset to the shorter of the two "
    "stimulation ends; the relaxation after stimulation is left out). r_shape: Lin's concordance "
    "of the trajectories divided by their targets; n_eff: the number of independent samples "
    "behind r (Bartlett's correction for autocorrelation), n: grid points."
)

__all__ = ["CORRELATION_RULE", "TrialCorrelation", "CorrelationMatrix", "trial_correlation", "correlation_matrix",
           "pairwise_correlations", "effective_n"]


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
    window_s : float or None
        End of the common window, seconds after onset (None: the shorter record's end).
    n_eff : float or None
        Effective number of independent samples (module docstring); None with ``r``.
    p_eff : float or None
        Two-sided p-value of r on ``n_eff - 2`` degrees of freedom; None when ``n_eff <= 2``.
    r_shape : float or None
        Concordance of the target-normalised trajectories; None when a target is not given.
    notes : dict
        Why ``p_eff`` or ``r_shape`` is None.
    """

    r: float | None
    n: int
    dt_s: float
    reason: str | None = None
    window_s: float | None = None
    n_eff: float | None = None
    p_eff: float | None = None
    r_shape: float | None = None
    notes: dict = field(default_factory=dict)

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


def _resample(t, y, dt, name, window_s=None):
    """Values on the grid k*dt, k = 0 .. up to the record end or ``window_s``, if earlier."""
    if t[0] > 0.5 * dt + 1e-9:
        raise ValueError(
            f"trajectory {name} starts {t[0]:.4g} s after onset: times must be relative to "
            "stimulation onset and cover it"
        )
    end = t[-1] if window_s is None else min(t[-1], float(window_s))
    if window_s is not None and not window_s > 0:
        raise ValueError(f"trajectory {name}: stimulation window must be > 0 s, got {window_s}")
    n = int(math.floor(end / dt + 1e-9)) + 1
    return np.interp(np.arange(n) * dt, t, y)


def _median_step(t):
    return float(np.median(np.diff(t)))


def _pearson(a, b):
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return None if den == 0 else float(a @ b) / den


def effective_n(a, b) -> float:
    """Effective number of independent samples behind the Pearson r of ``a`` and ``b``.

    Parameters
    ----------
    a, b : array_like of shape (n,)
        The two series on a common grid.

    Returns
    -------
    float
        ``n_eff`` of the module docstring (Bartlett's formula, lags up to ``n // 5``), in
        ``(0, n]``.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or a.size < 3:
        raise ValueError("a and b must be 1-D of equal length >= 3")
    return float(_n_eff(a, b[None, :])[0])


def _acf(x, lags):
    """Biased sample autocorrelation of each row of ``x`` at lags 1..lags (centred per row)."""
    from scipy import fft

    x = x - x.mean(axis=1, keepdims=True)
    n = x.shape[1]
    # Zero padding to n + lags keeps the circular products of lags <= ``lags`` free of wrap-around.
    nfft = fft.next_fast_len(n + lags + 1, real=True)
    f = fft.rfft(x, nfft, axis=1)
    ac = fft.irfft(f * np.conj(f), nfft, axis=1)[:, : lags + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return ac[:, 1:] / ac[:, :1]


def _n_eff(a, rows):
    """Bartlett's effective N of series ``a`` against each row of ``rows`` (same length)."""
    return _n_eff_from_acf(*_acfs(np.vstack([a[None, :], rows])), first=1)[0, 1:]


def _acfs(x):
    """Autocorrelations of each row of ``x`` at lags 1..n//5, and n (the row length)."""
    n = x.shape[1]
    return _acf(x, n // 5), n


def _n_eff_from_acf(rho, n, first):
    """Effective N of rows ``rho[:first]`` (autocorrelations) against every row of ``rho``."""
    lags = rho.shape[1]
    if lags == 0:
        return np.full((first, rho.shape[0]), float(n))
    weights = (n - np.arange(1, lags + 1)) / n
    inv = 1.0 / n + (2.0 / n) * ((rho[:first] * weights) @ rho.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.clip(1.0 / inv, 0.0, float(n))


def _p_from_n_eff(r, n_eff):
    """Two-sided p of r with ``n_eff - 2`` degrees of freedom (NaN where n_eff <= 2)."""
    r = np.asarray(r, dtype=float)
    df = np.asarray(n_eff, dtype=float) - 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.abs(r) * np.sqrt(df / np.clip(1.0 - r * r, 1e-300, None))
        p = 2.0 * stats.t.sf(t, np.where(df > 0, df, np.nan))
    return np.where(df > 0, p, np.nan)


def _concordance(a, b):
    """Lin's concordance coefficient of two equal-length series (population moments)."""
    ma, mb = a.mean(), b.mean()
    va, vb = a.var(), b.var()
    den = va + vb + (ma - mb) ** 2
    return None if den == 0 else float(2 * np.mean((a - ma) * (b - mb)) / den)


def trial_correlation(
    t_a_s,
    theta_a_deg,
    t_b_s,
    theta_b_deg,
    *,
    dt_s=None,
    window_a_s: float | None = None,
    window_b_s: float | None = None,
    target_a_deg: float | None = None,
    target_b_deg: float | None = None,
) -> TrialCorrelation:
    """Pearson r between two trials' angle trajectories on their common stimulation window.

    Parameters
    ----------
    t_a_s, t_b_s : array_like of shape (n_a,), (n_b,)
        Times relative to each trial's stimulation onset, seconds (must cover t = 0).
    theta_a_deg, theta_b_deg : array_like
        Angles relative to baseline, degrees (NaN samples are dropped).
    dt_s : float, optional
        Common grid step; default the larger of the two median sampling steps.
    window_a_s, window_b_s : float, optional
        Stimulation durations (``stim_off_s - stim_on_s``), seconds: the comparison ends at the
        shorter of the two. None: that trajectory's record end (the pre-issue-16 rule).
    target_a_deg, target_b_deg : float, optional
        Targets, degrees, for ``r_shape``.

    Returns
    -------
    TrialCorrelation
    """
    ta, ya = _check(t_a_s, theta_a_deg, "a")
    tb, yb = _check(t_b_s, theta_b_deg, "b")
    dt = max(_median_step(ta), _median_step(tb)) if dt_s is None else float(dt_s)
    if not dt > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    ga = _resample(ta, ya, dt, "a", window_a_s)
    gb = _resample(tb, yb, dt, "b", window_b_s)
    n = min(ga.size, gb.size)
    windows = [w for w in (window_a_s, window_b_s) if w is not None]
    window = (n - 1) * dt if windows else None
    if n < 3:
        return TrialCorrelation(None, n, dt, "fewer than 3 common grid points", window)
    a, b = ga[:n], gb[:n]
    r = _pearson(a, b)
    if r is None:
        return TrialCorrelation(None, n, dt, "a trajectory is constant over the common span",
                                window)
    notes = {}
    n_eff = float(_n_eff(a, b[None, :])[0])
    p_eff = float(_p_from_n_eff(r, n_eff))
    if not math.isfinite(p_eff):
        p_eff = None
        notes["p_eff"] = f"effective N {n_eff:.3g} <= 2: no test"
    r_shape = None
    if target_a_deg is None or target_b_deg is None:
        notes["r_shape"] = "a target is not given"
    elif not (target_a_deg > 0 and target_b_deg > 0):
        raise ValueError(f"targets must be > 0 deg, got {target_a_deg}, {target_b_deg}")
    else:
        r_shape = _concordance(a / target_a_deg, b / target_b_deg)
    return TrialCorrelation(r, n, dt, None, window, n_eff, p_eff, r_shape, notes)


@dataclass(frozen=True)
class CorrelationMatrix:
    """Pairwise trajectory correlations of many trials (:func:`pairwise_correlations`).

    Attributes
    ----------
    keys : list
        Keys in the order of the matrices' rows.
    r, r_shape, n_eff, p_eff, window_s : ndarray of shape (n_keys, n_keys)
        As in :class:`TrialCorrelation`; NaN where undefined (``r_shape`` NaN for all pairs
        without targets; ``window_s`` NaN when no stimulation windows were given).
    n : ndarray of shape (n_keys, n_keys), int
        Number of common grid points per pair.
    dt_s : float
        Grid step, seconds.
    """

    keys: list
    r: np.ndarray
    n: np.ndarray
    r_shape: np.ndarray
    n_eff: np.ndarray
    p_eff: np.ndarray
    window_s: np.ndarray
    dt_s: float


def correlation_matrix(
    trajectories: Mapping[Hashable, tuple], *, dt_s: float | None = None
) -> tuple[list, np.ndarray, np.ndarray]:
    """Pairwise Pearson r of many trajectories over their common records (no windows).

    The ``(keys, r, n)`` of :func:`pairwise_correlations` without stimulation windows or
    targets, kept for callers of the record-end rule.

    Parameters
    ----------
    trajectories : mapping key -> (t_s, theta_deg)
        Onset-relative times (seconds) and baseline-relative angles (degrees).
    dt_s : float, optional
        Common grid step (default: the largest median sampling step).

    Returns
    -------
    keys : list
    r : ndarray of shape (n_keys, n_keys)
    n : ndarray of shape (n_keys, n_keys), int
    """
    res = pairwise_correlations(trajectories, dt_s=dt_s)
    return res.keys, res.r, res.n


def pairwise_correlations(
    trajectories: Mapping[Hashable, tuple],
    *,
    dt_s: float | None = None,
    windows_s: Mapping[Hashable, float] | None = None,
    targets_deg: Mapping[Hashable, float] | None = None,
) -> CorrelationMatrix:
    """:func:`trial_correlation` of every pair of many trajectories at once.

    Every trajectory is resampled once on the grid ``k * dt_s`` and cut at its stimulation
    window; the pairwise sums over the shorter window come from cumulative sums and one
    matrix-vector product per trajectory, the autocorrelations for ``n_eff`` from one batch of
    FFTs per trajectory.

    Parameters
    ----------
    trajectories : mapping key -> (t_s, theta_deg)
        Onset-relative times (seconds) and baseline-relative angles (degrees).
    dt_s : float, optional
        Common grid step; default the largest median sampling step over all trajectories (so a
        pair's r equals ``trial_correlation(..., dt_s=dt_s)`` with that step).
    windows_s : mapping key -> float or None, optional
        Stimulation duration of each trajectory, seconds (every key; a None value, or no
        mapping, means that trajectory's record end).
    targets_deg : mapping key -> float or None, optional
        Target of each trajectory, degrees, for ``r_shape`` (NaN for pairs with a None).

    Returns
    -------
    CorrelationMatrix
    """
    keys = list(trajectories)
    checked = [_check(*trajectories[k], repr(k)) for k in keys]
    empty = np.empty((0, 0))
    if not checked:
        return CorrelationMatrix(keys, empty, empty.astype(int), empty, empty, empty, empty,
                                 float(dt_s or 0.0) or 1.0)
    dt = max(_median_step(t) for t, _ in checked) if dt_s is None else float(dt_s)
    if not dt > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    for name, given in (("windows_s", windows_s), ("targets_deg", targets_deg)):
        if given is not None and set(given) != set(keys):
            raise ValueError(f"{name} must have a value for every trajectory key")
    grids = [_resample(t, y, dt, repr(k), None if windows_s is None else windows_s[k])
             for k, (t, y) in zip(keys, checked, strict=True)]
    lengths = np.array([g.size for g in grids])
    m = len(grids)
    mu = np.array([g.mean() for g in grids])
    Y = np.zeros((m, int(lengths.max())))
    for i, g in enumerate(grids):
        # Pearson r ignores shifts; centring first keeps the running sums free of cancellation.
        Y[i, : g.size] = g - mu[i]
    # S1[i, L] = sum of the first L values of trajectory i, S2 the same for squares.
    S1 = np.concatenate([np.zeros((m, 1)), np.cumsum(Y, axis=1)], axis=1)
    S2 = np.concatenate([np.zeros((m, 1)), np.cumsum(Y * Y, axis=1)], axis=1)
    n = np.minimum.outer(lengths, lengths)
    cross = np.empty((m, m))
    n_eff = np.full((m, m), np.nan)
    for L in np.unique(lengths):
        # Pairs whose shorter (or equal) window has L points are summed over the first L points:
        # one batch for every trajectory of that length against every one at least as long.
        short = np.flatnonzero(lengths == L)
        longer = np.flatnonzero(lengths >= L)
        block = Y[longer, :L]
        cross[np.ix_(short, longer)] = Y[short, :L] @ block.T
        cross[np.ix_(longer, short)] = cross[np.ix_(short, longer)].T
        if L >= 3:
            # Autocorrelations over the window centre each prefix on its own mean.
            rho, _ = _acfs(block)
            order = np.r_[np.searchsorted(longer, short), np.arange(longer.size)]
            ne = _n_eff_from_acf(rho[order], int(L), first=short.size)[:, short.size:]
            n_eff[np.ix_(short, longer)] = ne
            n_eff[np.ix_(longer, short)] = ne.T
    rows = np.arange(m)
    sa = S1[rows[:, None], n]
    sb = S1[rows[None, :], n]
    qa = S2[rows[:, None], n]
    qb = S2[rows[None, :], n]
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = cross - sa * sb / n
        var_a, var_b = qa - sa * sa / n, qb - sb * sb / n
        r = cov / np.sqrt(var_a * var_b)
        if targets_deg is None:
            r_shape = np.full((m, m), np.nan)
        else:
            tg = np.array([np.nan if targets_deg[k] is None else float(targets_deg[k])
                           for k in keys])
            if np.any(tg[np.isfinite(tg)] <= 0):
                raise ValueError("targets_deg must be > 0 deg (or None)")
            ta, tb = tg[:, None], tg[None, :]
            diff = (sa / n + mu[:, None]) / ta - (sb / n + mu[None, :]) / tb
            r_shape = (2 * cov / n / (ta * tb)) / (
                var_a / n / ta**2 + var_b / n / tb**2 + diff**2)
    bad = (n < 3) | ~(var_a * var_b > 0)
    r[bad] = np.nan
    n_eff[bad] = np.nan
    r_shape[bad] = np.nan
    r = np.clip(r, -1.0, 1.0)
    window = np.full((m, m), np.nan) if windows_s is None else (n - 1) * dt
    return CorrelationMatrix(keys, r, n, np.clip(r_shape, -1.0, 1.0), n_eff,
                             _p_from_n_eff(r, n_eff), np.asarray(window, dtype=float), dt)

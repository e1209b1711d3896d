"""Rank statistics for the cohort report's metric-vs-controller trends."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class SpearmanResult:
    """Spearman rank correlation of two paired samples.

    Attributes
    ----------
    rho : float or None
        Spearman's rho in [-1, 1]; None when it cannot be computed (see ``reason``).
    p : float or None
        Two-sided p-value of the null hypothesis rho = 0 (scipy's t-distribution
        approximation); None with ``rho``.
    n : int
        Number of complete pairs used (pairs with a missing value on either side are dropped).
    reason : str or None
        Why ``rho`` is None.
    params : dict
        The conventions used (``min_n``, ``alternative``, ``nan_policy``).
    """

    rho: float | None
    p: float | None
    n: int
    reason: str | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.n < 0:
            raise ValueError(f"n must be >= 0, got {self.n}")
        if (self.rho is None) != (self.reason is not None):
            raise ValueError("exactly one of rho and reason must be set")
        if self.rho is not None and not -1.0 - 1e-12 <= self.rho <= 1.0 + 1e-12:
            raise ValueError(f"rho must lie in [-1, 1], got {self.rho}")
        if self.p is not None and not 0.0 <= self.p <= 1.0 + 1e-12:
            raise ValueError(f"p must lie in [0, 1], got {self.p}")


def spearman(x, y, *, min_n: int = 3) -> SpearmanResult:
    """Spearman's rho, its p-value and N over the complete pairs of ``x`` and ``y``.

    Parameters
    ----------
    x, y : array-like of shape (n,)
        Paired values (e.g. ``kc`` and ``ppm_s`` of each closed-loop trial); None and NaN
        mark a missing value and drop that pair.
    min_n : int, default 3
        Fewest complete pairs for which rho is reported (with two points rho is always +-1).

    Returns
    -------
    SpearmanResult
    """
    if min_n < 3:
        raise ValueError(f"min_n must be an int >= 3, got {min_n!r}")
    xa = np.asarray(_as_float(x), dtype=float)
    ya = np.asarray(_as_float(y), dtype=float)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"x and y must be 1-D of equal length, got shapes {xa.shape} and {ya.shape}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    params = {"min_n": min_n, "alternative": "two-sided", "nan_policy": "drop pairs"}
    if n < min_n:
        return SpearmanResult(None, None, n, f"only {n} complete pairs (need {min_n})", params)
    if np.ptp(xa) == 0 or np.ptp(ya) == 0:
        which = "x" if np.ptp(xa) == 0 else "y"
        return SpearmanResult(None, None, n, f"{which} is constant over the {n} pairs", params)
    res = stats.spearmanr(xa, ya)
    rho, p = float(res.statistic), float(res.pvalue)
    if not math.isfinite(rho):
        return SpearmanResult(None, None, n, "rank correlation undefined", params)
    return SpearmanResult(max(-1.0, min(1.0, rho)), min(1.0, p), n, None, params)


def _as_float(values) -> list[float]:
    """Turn a sequence that may hold None or pandas NA into floats with NaN for missing."""
    out = []
    for v in values:
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            out.append(math.nan)
    return out

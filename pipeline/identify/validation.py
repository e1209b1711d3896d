"""Model validation: fit percent, residual whiteness and input-residual independence tests.

Definitions (also in README, section "Plant identification"):

* **fit %** (NRMSE fit, MATLAB ``compare``): ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``. It is 100
  for a perfect model, 0 for a model no better than the mean, and unbounded below. Whether ``yhat``
  is a *simulation* (input only, infinite horizon) or a *1-step prediction* (past measured outputs
  too) is the caller's label; the two differ a lot on slow plants.
* **Whiteness** (Ljung-Box portmanteau test): with the normalised residual autocorrelation
  ``r(k) = sum e(t) e(t-k) / sum e(t)^2``, ``Q = N (N + 2) sum_{k=1..M} r(k)^2 / (N - k)`` is
  chi-square with M degrees of freedom when the residuals are white.
* **Input-residual independence** (Ljung, *System Identification*, 2nd ed., section 16.6): with the
  normalised cross-correlation ``r_eu(tau) = sum e(t) u(t - tau) / sqrt(sum e^2 sum u^2)`` for
  ``tau`` in a lag set, ``S = N r^T R_u^-1 r`` is chi-square with (rank R_u) degrees of freedom
  when ``e`` is white and independent of ``u``; ``R_u`` is the normalised input autocorrelation
  Toeplitz matrix over the lag differences, which takes the input's own colour into account.

Both tests reject at the named significance ``alpha`` (default 0.01, MATLAB ``resid``'s 99 %).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, stats

__all__ = ["CorrelationTest", "fit_percent", "input_residual_xcorr_test", "whiteness_test"]


@dataclass(frozen=True)
class CorrelationTest:
    """Result of a residual correlation test.

    Attributes
    ----------
    name : str
        ``"ljung_box_whiteness"`` or ``"input_residual_xcorr"``.
    statistic : float
        The chi-square statistic (Q or S).
    dof : int
        Degrees of freedom of its chi-square reference distribution.
    p_value : float
        Upper-tail probability of ``statistic`` under the null hypothesis.
    lags : tuple of int
        Lags (samples) the correlations were computed at.
    correlations : tuple of float
        Normalised correlation at each lag (in ``[-1, 1]``).
    alpha : float
        Significance level the test was run at.
    passed : bool
        True when the null (white / independent residuals) is not rejected: ``p_value >= alpha``.
    bound : float
        The per-lag ``1 - alpha`` two-sided normal band ``z / sqrt(N)`` (what MATLAB ``resid`` draws).
    """

    name: str
    statistic: float
    dof: int
    p_value: float
    lags: tuple[int, ...]
    correlations: tuple[float, ...]
    alpha: float
    passed: bool
    bound: float
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.lags) != len(self.correlations):
            raise ValueError("lags and correlations must have the same length")
        if not 0.0 <= self.p_value <= 1.0:
            raise ValueError(f"p_value must lie in [0, 1], got {self.p_value}")
        if self.passed != (self.p_value >= self.alpha):
            raise ValueError("passed must equal p_value >= alpha")

    def to_dict(self) -> dict:
        """Plain-JSON form (for ``analysis.json``)."""
        return {"name": self.name, "statistic": self.statistic, "dof": self.dof,
                "p_value": self.p_value, "alpha": self.alpha, "passed": self.passed,
                "lags": list(self.lags), "bound": self.bound,
                "max_abs_correlation": float(np.max(np.abs(self.correlations)))
                if self.correlations else None}


def fit_percent(y, yhat) -> float:
    """NRMSE fit percent ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``.

    Parameters
    ----------
    y, yhat : array_like of shape (n_samples,)
        Measured and model outputs, same units.

    Returns
    -------
    float
        Fit in percent (at most 100). NaN when ``y`` is constant (the definition divides by zero)
        or ``yhat`` is not finite; callers turn that into None with a reason.
    """
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    if y.shape != yhat.shape:
        raise ValueError(f"y and yhat must have the same shape, got {y.shape} and {yhat.shape}")
    yc = y - y.mean()
    denom = float(yc @ yc)
    if denom == 0.0:
        return float("nan")
    with np.errstate(over="ignore", invalid="ignore"):
        err = y - yhat
        fit = 100.0 * (1.0 - np.sqrt(float(err @ err) / denom))
    return fit if np.isfinite(fit) else float("nan")


def _xcorr(a: np.ndarray, b: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``sum_t a(t) b(t - lag)`` for each lag >= 0 (one dot per lag: M is small next to N)."""
    n = a.size
    return np.array([a[k:] @ b[: n - k] for k in lags])


def whiteness_test(residuals, *, max_lag: int = 25, alpha: float = 0.01) -> CorrelationTest:
    """Ljung-Box test that the residuals are white.

    Parameters
    ----------
    residuals : array_like of shape (n_samples,)
        Model residuals (1-step prediction errors), output units.
    max_lag : int, default 25
        Largest lag M tested (MATLAB ``resid`` default); capped at ``n_samples // 4``.
    alpha : float, default 0.01
        Significance level.

    Returns
    -------
    CorrelationTest
    """
    e = np.asarray(residuals, dtype=float)
    e = e - e.mean()
    n = e.size
    m = int(min(max_lag, n // 4))
    if m < 1:
        raise ValueError(f"whiteness test needs at least 4 residuals, got {n}")
    lags = np.arange(1, m + 1)
    energy = float(e @ e)
    r = _xcorr(e, e, lags) / energy if energy > 0 else np.zeros(m)
    q = float(n * (n + 2) * np.sum(r**2 / (n - lags)))
    p = float(stats.chi2.sf(q, m))
    return CorrelationTest(
        name="ljung_box_whiteness", statistic=q, dof=m, p_value=p,
        lags=tuple(int(k) for k in lags), correlations=tuple(float(v) for v in r), alpha=alpha,
        passed=p >= alpha, bound=float(stats.norm.ppf(1 - alpha / 2) / np.sqrt(n)),
        params={"max_lag": max_lag, "alpha": alpha})


def input_residual_xcorr_test(residuals, u, *, max_lag: int = 25, alpha: float = 0.01,
                              rank_rtol: float = 1e-8) -> CorrelationTest:
    """Test that the residuals are uncorrelated with past and present input.

    Lags ``tau = 0..max_lag`` pair ``e(t)`` with ``u(t - tau)``; a significant correlation means
    input dynamics the model missed. (Negative lags would test for feedback, which closed-loop
    trials have by construction, so they are not part of the test.)

    Parameters
    ----------
    residuals : array_like of shape (n_samples,)
        Model residuals, output units.
    u : array_like of shape (n_samples,)
        Input over the same samples, input units.
    max_lag : int, default 25
        Largest lag tested; capped at ``n_samples // 4``.
    alpha : float, default 0.01
        Significance level.
    rank_rtol : float, default 1e-8
        Eigenvalues of the input autocorrelation matrix below ``rank_rtol`` times the largest are
        dropped (a poorly exciting input lowers the degrees of freedom instead of producing inf).

    Returns
    -------
    CorrelationTest
    """
    e = np.asarray(residuals, dtype=float)
    u = np.asarray(u, dtype=float)
    if e.shape != u.shape:
        raise ValueError(f"residuals and u must have the same shape, got {e.shape} and {u.shape}")
    e = e - e.mean()
    uc = u - u.mean()
    n = e.size
    m = int(min(max_lag, n // 4))
    if m < 1:
        raise ValueError(f"cross-correlation test needs at least 4 samples, got {n}")
    lags = np.arange(0, m + 1)
    ee, uu = float(e @ e), float(uc @ uc)
    if ee == 0.0 or uu == 0.0:
        r = np.zeros(lags.size)
        s, dof = 0.0, 0
    else:
        r = _xcorr(e, uc, lags) / np.sqrt(ee * uu)
        ru = _xcorr(uc, uc, lags) / uu
        w, v = linalg.eigh(linalg.toeplitz(ru))
        keep = w > rank_rtol * w.max()
        proj = v[:, keep].T @ r
        s = float(n * np.sum(proj**2 / w[keep]))
        dof = int(keep.sum())
    p = float(stats.chi2.sf(s, dof)) if dof > 0 else 1.0
    return CorrelationTest(
        name="input_residual_xcorr", statistic=s, dof=dof, p_value=p,
        lags=tuple(int(k) for k in lags), correlations=tuple(float(v) for v in r), alpha=alpha,
        passed=p >= alpha, bound=float(stats.norm.ppf(1 - alpha / 2) / np.sqrt(n)),
        params={"max_lag": max_lag, "alpha": alpha, "rank_rtol": rank_rtol})

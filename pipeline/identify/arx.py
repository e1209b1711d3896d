"""ARX identification by least squares, and order/delay selection by AIC or FPE.

Model (MATLAB ``arx`` convention, ascending powers of the shift operator q^-1)::

    A(q) y(t) = B(q) q^-nk u(t) + e(t)
    A(q) = 1 + a1 q^-1 + ... + a_na q^-na
    B(q) = b0 + b1 q^-1 + ... + b_(nb-1) q^-(nb-1)

``nk`` is the **total** input delay in samples (MATLAB): the first input sample that moves y(t)
is u(t - nk). SIPPY's ``ARX_orders=[na, nb, theta]`` counts only the delay beyond one sample:
``theta = nk - 1``. Every result states this in ``.delay_convention``.

Least squares uses the rows ``t = n0 .. N-1`` with ``n0 = max(na, nk + nb - 1)`` (no invented
initial conditions; the same rows as MATLAB and SIPPY), solved through a QR factorisation of the
augmented regressor ``[Phi | y]``. :func:`select_arx` factorises the regressor of the largest
orders once and solves each candidate from a column subset of its triangular factor (plus the few
extra early rows a smaller candidate may use), so each candidate costs a tiny QR, not a refit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import product

import numpy as np
from scipy import linalg, signal
from threadpoolctl import threadpool_limits

from .plant import root_radius
from .validation import (
    CorrelationTest,
    fit_percent,
    input_residual_xcorr_test,
    whiteness_test,
)

__all__ = ["DELAY_CONVENTION", "ArxFit", "ArxSelection", "arx_validation_fit_pct", "fit_arx",
           "persistent_excitation_order", "select_arx", "simulate_arx"]

DELAY_CONVENTION = "nk = total input delay in samples (MATLAB); SIPPY's delay = nk - 1"


@dataclass(frozen=True)
class ArxFit:
    """An identified ARX model.

    Attributes
    ----------
    na, nb, nk : int
        Orders and total input delay in samples (MATLAB convention, see ``delay_convention``).
    a : ndarray of shape (na + 1,)
        A polynomial in ascending powers of q^-1, ``a[0] == 1``.
    b : ndarray of shape (nb,)
        B polynomial coefficients ``b0 .. b_(nb-1)``; ``b[j]`` multiplies ``u(t - nk - j)``.
        Units: output units per input unit (deg/Vpp for the knee).
    dt_s : float
        Sample period, s.
    cov : ndarray of shape (na + nb, na + nb) or None
        Covariance of ``theta = [a1..a_na, b0..b_(nb-1)]``: ``sigma2 (Phi^T Phi)^-1``. None when the
        regressor is rank deficient (reason in ``reasons["cov"]``).
    sigma2 : float
        Residual variance ``RSS / (N - na - nb)``, output units squared.
    n_samples : int
        Number of regression rows N (``len(y) - n0``).
    fit_pct : float or None
        Fit percent in **simulation** (input only, initial conditions = the first ``n0`` measured
        outputs), computed over samples ``n0..``. None when the simulation diverges.
    fit_pred_pct : float
        Fit percent of the **1-step prediction** over the same samples.
    residual_whiteness, input_residual_xcorr : CorrelationTest
        Ljung-Box test of the 1-step residuals and input-residual cross-correlation test.
    aic : float
        ``N log(RSS / N) + 2 (na + nb)`` (Akaike, constants dropped; SIPPY's form).
    fpe : float
        ``(RSS / N) (1 + d/N) / (1 - d/N)``, ``d = na + nb`` (Akaike's final prediction error).
    pe_order : int
        Persistent-excitation order of the input (see :func:`persistent_excitation_order`), tested
        up to ``na + nb``.
    cond : float
        Condition number of the column-normalised regressor.
    warnings : tuple of str
        Data-quality findings (poorly exciting input, ill-conditioned regressor, unstable A).
    reasons : dict
        Why a value is None.
    params : dict
        Thresholds and conventions used.
    delay_convention : str
    """

    na: int
    nb: int
    nk: int
    a: np.ndarray
    b: np.ndarray
    dt_s: float
    cov: np.ndarray | None
    sigma2: float
    n_samples: int
    fit_pct: float | None
    fit_pred_pct: float | None
    residual_whiteness: CorrelationTest | None
    input_residual_xcorr: CorrelationTest | None
    aic: float
    fpe: float
    pe_order: int
    cond: float
    warnings: tuple[str, ...] = ()
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    delay_convention: str = DELAY_CONVENTION

    def __post_init__(self):
        if self.a.shape != (self.na + 1,) or self.a[0] != 1.0:
            raise ValueError(f"a must have shape ({self.na + 1},) with a[0] == 1, got {self.a}")
        if self.b.shape != (self.nb,):
            raise ValueError(f"b must have shape ({self.nb},), got {self.b.shape}")
        d = self.na + self.nb
        if self.cov is not None and self.cov.shape != (d, d):
            raise ValueError(f"cov must have shape ({d}, {d}), got {self.cov.shape}")
        for name in ("fit_pct", "fit_pred_pct"):
            v = getattr(self, name)
            if v is not None and not v <= 100.0 + 1e-9:
                raise ValueError(f"{name} must be <= 100, got {v}")
            if v is None and name not in self.reasons:
                raise ValueError(f"{name} is None without a reason")

    @property
    def theta(self) -> np.ndarray:
        """Parameter vector ``[a1..a_na, b0..b_(nb-1)]`` (the order of ``cov``)."""
        return np.concatenate([self.a[1:], self.b])

    def to_dict(self) -> dict:
        """Plain-JSON form matching the ``arx`` object of ``analysis.json``."""
        return {"na": self.na, "nb": self.nb, "nk": self.nk, "a": self.a.tolist(),
                "b": self.b.tolist(), "dt_s": self.dt_s, "fit_pct": self.fit_pct,
                "fit_pred_pct": self.fit_pred_pct, "aic": self.aic, "fpe": self.fpe,
                "delay_convention": self.delay_convention,
                "residual_whiteness": None if self.residual_whiteness is None
                else self.residual_whiteness.to_dict(),
                "input_residual_xcorr": None if self.input_residual_xcorr is None
                else self.input_residual_xcorr.to_dict(),
                "warnings": list(self.warnings), "reasons": dict(self.reasons)}


@dataclass(frozen=True)
class ArxSelection:
    """Result of an ARX order/delay scan.

    Attributes
    ----------
    best : ArxFit
        The candidate minimising ``criterion``, with all its tests.
    candidates : list of dict
        One row per candidate: ``na, nb, nk, aic, fpe, fit_pct`` (simulation, estimation data)
        and ``val_fit_pct`` (simulation on the validation data; None without validation or when
        the simulation diverges).
    criterion : str
        ``"aic"`` or ``"fpe"``.
    val_fit_pct : float or None
        The best model's simulation fit on the validation data (cross-validation).
    params : dict
    """

    best: ArxFit
    candidates: list
    criterion: str
    val_fit_pct: float | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.criterion not in ("aic", "fpe"):
            raise ValueError(f"criterion must be 'aic' or 'fpe', got {self.criterion!r}")
        if not self.candidates:
            raise ValueError("candidates must not be empty")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_data(u, y) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.ndim != 1 or y.ndim != 1:
        raise ValueError(f"u and y must be 1-D, got shapes {u.shape} and {y.shape}")
    if u.size != y.size:
        raise ValueError(f"u and y must have the same length, got {u.size} and {y.size}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite (no NaN or inf)")
    return u, y


def _lagged(x: np.ndarray, rows: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Matrix ``x[rows - lag]`` of shape (len(rows), len(lags)), one gather."""
    return x[rows[:, None] - lags[None, :]]


def _columns(u, y, rows, na, u_lags) -> np.ndarray:
    """Augmented regressor ``[-y(t-1)..-y(t-na), u(t-l) for l in u_lags, y(t)]``."""
    return np.hstack([-_lagged(y, rows, np.arange(1, na + 1)), _lagged(u, rows, u_lags),
                      y[rows, None]])


def _pe_ratios(u: np.ndarray, max_order: int) -> np.ndarray:
    """Smallest / largest eigenvalue of the input covariance matrix R_n, n = 1..max_order.

    ``R_n = U^T U / rows`` with ``U`` the lagged-input matrix ``[u(t), .., u(t - n + 1)]`` over
    the rows where every lag exists: the input block of an ARX regression. (The Toeplitz matrix
    of the biased autocorrelation would make a constant look PE of order > 1 through its
    end effects.)
    """
    lagged = np.lib.stride_tricks.sliding_window_view(u, max_order)
    gram = lagged.T @ lagged / lagged.shape[0]
    out = np.zeros(max_order)
    if gram[0, 0] <= 0.0:
        return out
    for m in range(1, max_order + 1):
        w = linalg.eigvalsh(gram[:m, :m])
        out[m - 1] = max(w[0], 0.0) / w[-1]
    return out


def persistent_excitation_order(u, max_order: int, *, rtol: float = 1e-3) -> int:
    """Largest n <= max_order for which ``u`` is persistently exciting of order n.

    The input is PE of order n when its (non-centred) sample covariance matrix
    ``R_n[i, j] = mean_t u(t - i) u(t - j)`` (t over the rows where all n lags exist) is positive
    definite; numerically, when its smallest eigenvalue is at least ``rtol`` times its largest
    (the ratio only falls as n grows).
    A non-zero constant is PE of order 1; a single step in a record of N samples has a ratio of
    about 1/N at order 2, so it is flagged when N > 1/rtol; white noise is PE of any order.

    Parameters
    ----------
    u : array_like of shape (n_samples,)
    max_order : int
    rtol : float, default 1e-3

    Returns
    -------
    int
        0 for an all-zero input.
    """
    ratios = _pe_ratios(np.asarray(u, dtype=float), max_order)
    below = np.nonzero(ratios < rtol)[0]
    return int(below[0]) if below.size else max_order


def simulate_arx(a, b, nk: int, u, *, y_init=None) -> np.ndarray:
    """Simulate ``A(q) y = B(q) q^-nk u`` (no noise) from the input alone.

    Parameters
    ----------
    a : array_like of shape (na + 1,), ``a[0] == 1``
    b : array_like of shape (nb,)
    nk : int
        Total input delay, samples.
    u : array_like of shape (n_samples,)
        Input; samples before the first are taken as zero unless ``y_init`` is given.
    y_init : None or tuple (y_past, u_past)
        Initial conditions: past outputs and inputs, most recent last (``y_past[-1]`` is y(-1)).

    Returns
    -------
    ndarray of shape (n_samples,)
    """
    a = np.asarray(a, dtype=float)
    bfull = np.concatenate([np.zeros(nk), np.asarray(b, dtype=float)])
    u = np.asarray(u, dtype=float)
    if y_init is None:
        return signal.lfilter(bfull, a, u)
    y_past, u_past = (np.asarray(v, dtype=float) for v in y_init)
    zi = signal.lfiltic(bfull, a, y_past[::-1], u_past[::-1])
    return signal.lfilter(bfull, a, u, zi=zi)[0]


def _simulation_fit(a, b, nk, u, y, n0) -> float:
    """Return the simulation fit over samples n0.., the first n0 samples as initial conditions.

    Same as :func:`simulate_arx` on ``u[n0:]``, but filters the delayed input ``u(t - nk)`` with
    B alone: the nk leading zeros of q^-nk B would cost lfilter one multiply-add each per sample.
    """
    nb = len(b)
    delayed = u[n0 - nk: u.size - nk]
    y_past = y[n0 - len(a) + 1: n0][::-1]
    u_past = u[n0 - nk - nb + 1: n0 - nk][::-1]
    with np.errstate(over="ignore", invalid="ignore"):
        zi = signal.lfiltic(b, a, y_past, u_past)
        ysim = signal.lfilter(b, a, delayed, zi=zi)[0]
    return fit_percent(y[n0:], ysim)


def arx_validation_fit_pct(fit: ArxFit, u, y) -> float | None:
    """Return the simulation fit percent of a model on other data (cross-validation).

    The first ``n0 = max(na, nk + nb - 1)`` validation samples serve as initial conditions, and
    the fit is computed on the rest. None when the simulation diverges or ``y`` is constant.
    """
    u, y = _check_data(u, y)
    n0 = max(fit.na, fit.nk + fit.nb - 1)
    v = _simulation_fit(fit.a, fit.b, fit.nk, u, y, n0)
    return None if not math.isfinite(v) else v


def _solve_triangular_block(rc: np.ndarray, d: int, rank_rtol: float, *, with_cov: bool):
    """theta, RSS, (Phi^T Phi)^-1 (None if rank deficient or not asked), cond.

    ``rc`` is the R factor of ``[Phi | y]``; the scan does not need the inverse.
    """
    r = rc[:d, :d]
    z = rc[:d, d]
    rss = float(rc[d, d] ** 2) if rc.shape[0] > d else 0.0
    colnorm = np.linalg.norm(r, axis=0)
    s = linalg.svdvals(r / np.where(colnorm > 0, colnorm, 1.0))
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if cond * rank_rtol < 1.0:
        theta = linalg.solve_triangular(r, z)
        if not with_cov:
            return theta, rss, None, cond
        rinv = linalg.solve_triangular(r, np.eye(d))
        return theta, rss, rinv @ rinv.T, cond
    theta = np.linalg.lstsq(r, z, rcond=rank_rtol)[0]
    # r_dd alone would miss the part of y along the spurious directions Q picked for the
    # dependent columns: ||Phi theta - y||^2 = ||R theta - z||^2 + r_dd^2.
    misfit = r @ theta - z
    return theta, rss + float(misfit @ misfit), None, cond


def _criteria(rss: float, n: int, d: int) -> tuple[float, float]:
    v = max(rss / n, np.finfo(float).tiny)
    aic = n * math.log(v) + 2 * d
    fpe = v * (1 + d / n) / (1 - d / n) if n > d else math.inf
    return aic, fpe


def _make_fit(u, y, na, nb, nk, n0, rc, *, dt_s, params) -> ArxFit:
    """Everything an ArxFit reports, from the triangular factor of its regression."""
    d = na + nb
    n = y.size - n0
    theta, rss, pinv, cond = _solve_triangular_block(rc, d, params["rank_rtol"],
                                                        with_cov=True)
    a = np.concatenate([[1.0], theta[:na]])
    b = theta[na:].copy()
    sigma2 = rss / (n - d) if n > d else math.nan
    warnings, reasons = [], {}
    cov = None
    if pinv is None:
        reasons["cov"] = f"regressor rank deficient (condition number {cond:.3g})"
    else:
        cov = sigma2 * pinv
    ratios = _pe_ratios(u, d)
    below = np.nonzero(ratios < params["pe_rtol"])[0]
    pe = int(below[0]) if below.size else d
    if pe < d:
        warnings.append(f"poorly exciting input: persistently exciting of order {pe} < na + nb = "
                        f"{d} (eigenvalue ratio {ratios[-1]:.2g} at order {d} < pe_rtol="
                        f"{params['pe_rtol']}): step-like or constant input, the dynamics rest on "
                        "a few transients and are weakly determined")
    if cond > params["cond_max"]:
        warnings.append(f"ill-conditioned regressor: condition number {cond:.3g} > cond_max="
                        f"{params['cond_max']:.3g}")
    if root_radius(a) >= 1.0:
        warnings.append("identified A(q) has roots on or outside the unit circle (unstable model)")
    rows = np.arange(n0, y.size)
    phi = _columns(u, y, rows, na, nk + np.arange(nb))[:, :d]
    yhat = phi @ theta
    resid = y[rows] - yhat
    fit_pred = fit_percent(y[rows], yhat)
    fit_sim = _simulation_fit(a, b, nk, u, y, n0)
    if not math.isfinite(fit_sim):
        reasons["fit_pct"] = "simulation diverged or output constant"
        fit_sim = None
    if not math.isfinite(fit_pred):
        reasons["fit_pred_pct"] = "output constant over the estimation samples"
        fit_pred = None
    aic, fpe = _criteria(rss, n, d)
    white = xcorr = None
    if n >= 4:
        white = whiteness_test(resid, max_lag=params["test_max_lag"], alpha=params["alpha"])
        xcorr = input_residual_xcorr_test(resid, u[rows], max_lag=params["test_max_lag"],
                                          alpha=params["alpha"])
    else:
        reasons["residual_whiteness"] = reasons["input_residual_xcorr"] = "fewer than 4 residuals"
    return ArxFit(na=na, nb=nb, nk=nk, a=a, b=b, dt_s=dt_s, cov=cov, sigma2=sigma2, n_samples=n,
                  fit_pct=fit_sim, fit_pred_pct=fit_pred, residual_whiteness=white,
                  input_residual_xcorr=xcorr, aic=aic, fpe=fpe, pe_order=pe, cond=cond,
                  warnings=tuple(warnings), reasons=reasons, params=dict(params))


def _params(dt_s, pe_rtol, cond_max, rank_rtol, test_max_lag, alpha) -> dict:
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    return {"dt_s": float(dt_s), "pe_rtol": pe_rtol, "cond_max": cond_max,
            "rank_rtol": rank_rtol, "test_max_lag": test_max_lag, "alpha": alpha,
            "delay_convention": DELAY_CONVENTION,
            "fit_pct": "simulation, x0 = first n0 measured samples, over samples n0..",
            "fit_pred_pct": "1-step prediction over samples n0.."}


# Small dense problems: BLAS threads only add start-up cost (and oversubscribe the runner's
# process pool), so the fits run with one BLAS thread.
_ONE_BLAS_THREAD = threadpool_limits.wrap(limits=1, user_api="blas")


@_ONE_BLAS_THREAD
def fit_arx(u, y, na: int, nb: int, nk: int, *, dt_s: float = 1.0, pe_rtol: float = 1e-3,
            cond_max: float = 1e8, rank_rtol: float = 1e-12, test_max_lag: int = 25,
            alpha: float = 0.01) -> ArxFit:
    """Least-squares ARX model ``A(q) y(t) = B(q) u(t - nk) + e(t)``.

    Parameters
    ----------
    u : array_like of shape (n_samples,)
        Input (commanded amplitude, Vpp).
    y : array_like of shape (n_samples,)
        Output (Kalman-smoothed angle relative to baseline, degrees), same uniform sampling.
    na : int >= 0
        Order of A (number of past outputs).
    nb : int >= 1
        Number of B coefficients.
    nk : int >= 0
        Total input delay in samples (MATLAB convention; SIPPY's delay is ``nk - 1``).
    dt_s : float, default 1.0
        Sample period, s (stored for conversions).
    pe_rtol : float, default 1e-3
        Eigenvalue ratio below which the input is not persistently exciting of a given order.
    cond_max : float, default 1e8
        Column-normalised regressor condition number above which a warning is added.
    rank_rtol : float, default 1e-12
        Inverse condition number below which the regressor is treated as rank deficient
        (minimum-norm solution, ``cov`` None).
    test_max_lag : int, default 25
        Largest lag of the residual tests.
    alpha : float, default 0.01
        Significance of the residual tests.

    Returns
    -------
    ArxFit

    Notes
    -----
    Poorly exciting input is reported in ``.warnings`` (never raised, never logged here).
    """
    u, y = _check_data(u, y)
    na = _check_int("na", na, 0)
    nb = _check_int("nb", nb, 1)
    nk = _check_int("nk", nk, 0)
    params = _params(dt_s, pe_rtol, cond_max, rank_rtol, test_max_lag, alpha)
    n0 = max(na, nk + nb - 1)
    if y.size - n0 <= na + nb:
        raise ValueError(f"need more than na + nb = {na + nb} regression rows, got "
                         f"{y.size - n0} (n_samples={y.size}, n0={n0})")
    x = _columns(u, y, np.arange(n0, y.size), na, nk + np.arange(nb))
    rc = np.linalg.qr(x, mode="r")
    return _make_fit(u, y, na, nb, nk, n0, rc, dt_s=float(dt_s), params=params)


def _order_list(name: str, values, minimum: int) -> list[int]:
    values = [values] if isinstance(values, (int, np.integer)) else list(values)
    if not values:
        raise ValueError(f"{name} must not be empty")
    return sorted({_check_int(name, v, minimum) for v in values})


@_ONE_BLAS_THREAD
def select_arx(u, y, *, na=range(1, 5), nb=range(1, 5), nk=range(1, 11), criterion: str = "aic",
               validation=None, dt_s: float = 1.0, pe_rtol: float = 1e-3, cond_max: float = 1e8,
               rank_rtol: float = 1e-12, test_max_lag: int = 25,
               alpha: float = 0.01) -> ArxSelection:
    """Scan ARX orders and delays, pick the model minimising AIC or FPE.

    Parameters
    ----------
    u, y : array_like of shape (n_samples,)
        Estimation data (see :func:`fit_arx`).
    na, nb, nk : iterable of int or int
        Candidate orders and total delays (MATLAB ``nk``); all combinations are fitted.
    criterion : {"aic", "fpe"}, default "aic"
    validation : None or tuple (u_val, y_val)
        Another trial of the same session; each candidate's simulation fit on it is tabulated as
        ``val_fit_pct`` (cross-validation).
    dt_s, pe_rtol, cond_max, rank_rtol, test_max_lag, alpha
        As in :func:`fit_arx`.

    Returns
    -------
    ArxSelection
        ``.best`` is identical (to rounding) to ``fit_arx`` at the chosen orders.
    """
    u, y = _check_data(u, y)
    if criterion not in ("aic", "fpe"):
        raise ValueError(f"criterion must be 'aic' or 'fpe', got {criterion!r}")
    nas, nbs, nks = (_order_list("na", na, 0), _order_list("nb", nb, 1),
                     _order_list("nk", nk, 0))
    params = _params(dt_s, pe_rtol, cond_max, rank_rtol, test_max_lag, alpha)
    if validation is not None:
        u_val, y_val = _check_data(*validation)
    na_max, nb_max, nk_min, nk_max = nas[-1], nbs[-1], nks[0], nks[-1]
    u_lags = np.arange(nk_min, nk_max + nb_max)
    n0_max = max(na_max, nk_max + nb_max - 1)
    d_max = na_max + u_lags.size
    if y.size - n0_max <= d_max:
        raise ValueError(f"need more than {d_max} regression rows for the largest candidate, got "
                         f"{y.size - n0_max} (n_samples={y.size})")
    # One QR of the largest regressor; every candidate is a column subset of it.
    r_big = np.linalg.qr(_columns(u, y, np.arange(n0_max, y.size), na_max, u_lags),
                         mode="r")
    head = _columns(u, y, np.arange(n0_max), na_max, u_lags) if n0_max else None
    y_col = d_max
    rows_out, solved = [], {}
    for ia, ib, ik in product(nas, nbs, nks):
        cols = np.concatenate([np.arange(ia), na_max + (ik - nk_min) + np.arange(ib), [y_col]])
        n0 = max(ia, ik + ib - 1)
        block = r_big[:, cols]
        if n0 < n0_max:
            # Rows n0..n0_max-1 belong to this candidate's regression but not to the big one.
            # (Head columns this candidate does not use hold wrapped indices; never selected.)
            block = np.vstack([block, head[n0:, cols]])
        rc = np.linalg.qr(block, mode="r")
        d = ia + ib
        theta, rss, _, _ = _solve_triangular_block(rc, d, rank_rtol, with_cov=False)
        aic, fpe = _criteria(rss, y.size - n0, d)
        a = np.concatenate([[1.0], theta[:ia]])
        fit_sim = _simulation_fit(a, theta[ia:], ik, u, y, n0)
        val = _simulation_fit(a, theta[ia:], ik, u_val, y_val, n0) if validation else math.nan
        solved[(ia, ib, ik)] = (n0, rc)
        rows_out.append({"na": ia, "nb": ib, "nk": ik, "aic": aic, "fpe": fpe,
                         "fit_pct": fit_sim if math.isfinite(fit_sim) else None,
                         "val_fit_pct": val if math.isfinite(val) else None})
    best_row = min(rows_out, key=lambda r: r[criterion])
    key = (best_row["na"], best_row["nb"], best_row["nk"])
    n0, rc = solved[key]
    best = _make_fit(u, y, *key, n0, rc, dt_s=float(dt_s), params=params)
    val_fit = arx_validation_fit_pct(best, u_val, y_val) if validation else None
    sel_params = dict(params, na=nas, nb=nbs, nk=nks, criterion=criterion,
                      validation=validation is not None)
    return ArxSelection(best=best, candidates=rows_out, criterion=criterion, val_fit_pct=val_fit,
                        params=sel_params)

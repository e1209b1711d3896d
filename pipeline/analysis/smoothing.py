"""Kalman filter and Rauch-Tung-Striebel smoother for goniometer angles (DOMAIN.md section 4).

Model
-----
The state is kinematic: ``x = (angle, velocity)`` for ``model="cv"`` (constant velocity, driven by
white acceleration noise) or ``x = (angle, velocity, acceleration)`` for ``model="ca"`` (constant
acceleration, driven by white jerk noise). Over a step ``dt`` the transition is the Taylor matrix
``F[i, j] = dt**(j - i) / (j - i)!`` and the process noise the exact discretisation of continuous
white noise of spectral density ``q`` on the highest derivative,
``Q[i, j] = q dt**(2d - 1 - i - j) / ((d - 1 - i)! (d - 1 - j)! (2d - 1 - i - j))`` with ``d`` the
state dimension (``q`` in deg^2/s^3 for "cv", deg^2/s^5 for "ca"). The angle is observed with
white noise of variance ``r`` (deg^2).

Conventions shared by both implementations (so that they agree to rounding):

- step 0 is a pure update of the prior ``x0 = (first finite angle, 0[, 0])``,
  ``P0 = diag(initial_sd)**2`` (a transition with ``dt = 0``); ``Fs[k]`` is the transition INTO
  step ``k`` (filterpy's convention);
- a NaN angle is a missing sample: the filter predicts through it without an update;
- the innovations log-likelihood sums ``-(log(2 pi S_k) + nu_k**2 / S_k) / 2`` over the measured
  samples, leaving out the first ``d`` of them (they only resolve the diffuse prior).

``method="reference"`` runs filterpy's ``KalmanFilter.batch_filter`` and ``rts_smoother``.
``method="fast"`` runs the same recursions but replaces every stretch of regularly sampled,
measured samples on which the covariance has converged (to ``steady_rtol`` of the steady state
of the discrete algebraic Riccati equation) by the steady-state filter and smoother, evaluated
as linear recursions with ``scipy.signal.lfilter``. Until convergence (record start, after every
gap, around irregular steps) it runs the exact time-varying recursion sample by sample, so the
two methods agree from the first sample, not only after the transient; an irregularly sampled
record therefore runs entirely through the per-sample recursion (about filterpy's speed).

The DARE is solved by the structure-preserving doubling algorithm in NumPy; it equals
``scipy.linalg.solve_discrete_are`` (tested), which is not called on the hot path because its
LAPACK triangular solves took ~15 ms per 2x2 call on our shared, loaded 2-core machines (OpenBLAS
threading) against ~50 us for the doubling, and the q search solves one DARE per evaluation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
import scipy.signal

__all__ = ["SmoothedAngle", "smooth_angle", "estimate_measurement_noise"]

logger = logging.getLogger("pipeline.analysis.smoothing")

MODELS = {"cv": 2, "ca": 3}
METHODS = ("auto", "fast", "reference")
# Below this many regular samples a steady stretch is cheaper to run through the exact loop.
_MIN_STEADY_RUN = 16


@dataclass(frozen=True)
class SmoothedAngle:
    """Kalman/RTS-smoothed angle.

    Attributes
    ----------
    t_s : ndarray of shape (n_samples,)
        Sample times, seconds (as given).
    angle : ndarray of shape (n_samples,)
        Smoothed angle, degrees (same reference as the input). No NaN.
    velocity : ndarray of shape (n_samples,)
        Smoothed angular velocity, deg/s.
    acceleration : ndarray of shape (n_samples,) or None
        Smoothed angular acceleration, deg/s^2 (``model="ca"`` only).
    q : float
        Process noise spectral density used (deg^2/s^3 for "cv", deg^2/s^5 for "ca").
    r : float
        Measurement noise variance used, deg^2.
    gaps : tuple of (float, float)
        Runs of missing (NaN) samples as ``(start_s, end_s)``: times of the first and last missing
        sample of each run.
    loglik : float
        Innovations log-likelihood of the data under ``(q, r)`` (see module docstring).
    params : dict
        Every setting used, including where ``q`` and ``r`` came from and the method that ran.
    """

    t_s: np.ndarray
    angle: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray | None
    q: float
    r: float
    gaps: tuple[tuple[float, float], ...]
    loglik: float
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.t_s.shape
        for name in ("angle", "velocity", "acceleration"):
            value = getattr(self, name)
            if value is None:
                continue
            if value.shape != n:
                raise ValueError(f"SmoothedAngle.{name} has shape {value.shape}, expected {n}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"SmoothedAngle.{name} contains non-finite values")
        if not (self.q > 0 and self.r > 0):
            raise ValueError(f"SmoothedAngle needs q > 0 and r > 0, got q={self.q}, r={self.r}")
        if (self.acceleration is None) != (self.params.get("model") == "cv"):
            raise ValueError("SmoothedAngle.acceleration must be set exactly for model 'ca'")


def _transition(dt: float, dim: int) -> np.ndarray:
    F = np.eye(dim)
    for i in range(dim):
        for j in range(i + 1, dim):
            F[i, j] = dt ** (j - i) / math.factorial(j - i)
    return F


def _process_noise(dt: float, dim: int, q: float) -> np.ndarray:
    Q = np.empty((dim, dim))
    for i in range(dim):
        for j in range(dim):
            p = 2 * dim - 1 - i - j
            Q[i, j] = q * dt**p / (math.factorial(dim - 1 - i) * math.factorial(dim - 1 - j) * p)
    return Q


@dataclass(frozen=True)
class _Steady:
    """Steady-state filter and smoother for one sampling period."""

    F: np.ndarray
    Pp: np.ndarray  # prediction covariance (DARE solution)
    Pf: np.ndarray  # filtered covariance
    K: np.ndarray  # Kalman gain, shape (dim,)
    S: float  # innovation variance
    A: np.ndarray  # closed-loop filter matrix: xf[k] = A xf[k-1] + K z[k]
    C: np.ndarray  # RTS gain: xs[k] = xf[k] + C (xs[k+1] - F xf[k])


def _solve_filter_dare(F: np.ndarray, Q: np.ndarray, r: float, *, max_iter: int = 200):
    """Steady prediction covariance P = F P F' - F P H' (H P H' + r)^-1 H P F' + Q, H = e_0.

    Structure-preserving doubling (Chu, Fan, Lin 2005) on the dual control DARE with A = F',
    G = H' H / r: quadratic convergence; returns None if it does not converge.
    """
    n = F.shape[0]
    A = F.T.copy()
    G = np.zeros((n, n))
    G[0, 0] = 1.0 / r
    X = Q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + G @ X
        WA = np.linalg.solve(W, A)
        WG = np.linalg.solve(W, G)
        X_new = X + A.T @ X @ WA
        G = G + A @ WG @ A.T
        A = A @ WA
        if not np.all(np.isfinite(X_new)):
            return None
        if np.max(np.abs(X_new - X)) <= 1e-15 * np.max(np.abs(X_new)):
            return (X_new + X_new.T) / 2
        X = X_new
    return None


def _steady_state(dt: float, dim: int, q: float, r: float) -> _Steady | None:
    F = _transition(dt, dim)
    Q = _process_noise(dt, dim, q)
    Pp = _solve_filter_dare(F, Q, r)
    if Pp is None:
        logger.debug("no steady state for dt=%g q=%g r=%g", dt, q, r)
        return None
    S = Pp[0, 0] + r
    K = Pp[:, 0] / S
    Pf = Pp - np.outer(K, Pp[0])
    A = F - np.outer(K, F[0])
    C = np.linalg.solve(Pp, F @ Pf).T
    return _Steady(F=F, Pp=Pp, Pf=Pf, K=K, S=S, A=A, C=C)


def _linear_recursion(M: np.ndarray, G: np.ndarray, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``y[:, m] = M y[:, m-1] + G x[:, m]`` for m >= 1 and ``y[:, 0] = v + G x[:, 0]``, loop-free.

    By Cayley-Hamilton, ``sum_i c_i y[m-i] = sum_l B_l (G x[m-l] + v delta[m-l])`` with ``c`` the
    characteristic polynomial of M and ``B_l`` its Faddeev-LeVerrier matrices, so every output
    row is a sum of ``lfilter(b, c, x_j)`` calls (run in C); the ``v`` term only touches the first
    ``n`` samples and enters as lfilter's initial state ``zi``.

    Parameters
    ----------
    M : ndarray of shape (n, n)
    G : ndarray of shape (n, k)
    x : ndarray of shape (k, L)
    v : ndarray of shape (n,)

    Returns
    -------
    ndarray of shape (n, L)
    """
    n = M.shape[0]
    coef = [1.0]
    B = []
    Mk = np.zeros_like(M)
    for k in range(1, n + 1):
        Mk = M @ Mk + coef[-1] * np.eye(n)
        B.append(Mk)
        coef.append(-np.trace(M @ Mk) / k)
    BG = np.array([Bl @ G for Bl in B])  # (n lags, n, k)
    Bv = np.array([Bl @ v for Bl in B])  # (n lags, n)
    y = np.empty((n, x.shape[1]))
    for i in range(n):
        y[i], _ = scipy.signal.lfilter(BG[:, i, 0], coef, x[0], zi=Bv[:, i])
        for j in range(1, x.shape[0]):
            y[i] += scipy.signal.lfilter(BG[:, i, j], coef, x[j])
    return y


@dataclass
class _Segment:
    start: int
    stop: int
    Pf: np.ndarray | None  # (stop-start, d, d) for exact segments, None for steady ones
    Pp: np.ndarray | None
    steady: _Steady | None = None


def _forward_fast(dt, z, measured, regular, dim, q, r, x0, P0, steady, steady_rtol):
    """Kalman filter: exact recursion until converged, then steady-state stretches."""
    n = z.size
    xf = np.empty((dim, n))
    segments: list[_Segment] = []
    # Index of the next sample (>= k) that breaks a steady stretch (missing or irregular).
    breaks = np.flatnonzero(~(measured & regular))
    loglik = 0.0
    n_measured = 0
    x = x0.copy()
    P = P0.copy()
    ex_start, ex_Pf, ex_Pp = 0, [], []
    if steady is not None:
        tol = steady_rtol * np.sqrt(np.outer(np.diag(steady.Pp), np.diag(steady.Pp)))
    dt_prev = None
    k = 0
    while k < n:
        if dt[k] != dt_prev:
            dt_prev = dt[k]
            F, Q = _transition(dt_prev, dim), _process_noise(dt_prev, dim, q)
        xp = F @ x
        Pp = F @ P @ F.T + Q
        if measured[k]:
            S = Pp[0, 0] + r
            K = Pp[:, 0] / S
            nu = z[k] - xp[0]
            x = xp + K * nu
            P = Pp - np.outer(K, Pp[0])
            if n_measured >= dim:
                loglik -= 0.5 * (math.log(2 * math.pi * S) + nu * nu / S)
            n_measured += 1
        else:
            x, P = xp, Pp
        xf[:, k] = x
        ex_Pf.append(P)
        ex_Pp.append(Pp)
        k += 1
        if (
            steady is not None
            and measured[k - 1]
            and regular[k - 1]
            and (np.abs(Pp - steady.Pp) <= tol).all()
        ):
            stop = breaks[np.searchsorted(breaks, k)] if breaks.size and breaks[-1] >= k else n
            if stop - k >= _MIN_STEADY_RUN:
                segments.append(_Segment(ex_start, k, np.array(ex_Pf), np.array(ex_Pp)))
                xf[:, k:stop] = _linear_recursion(
                    steady.A, steady.K[:, None], z[None, k:stop], steady.A @ x
                )
                # Innovations of the steady stretch: nu[m] = z[m] - (F xf[m-1])[0].
                nu = z[k:stop] - steady.F[0] @ xf[:, k - 1 : stop - 1]
                count = stop - k - max(0, dim - n_measured)
                loglik -= 0.5 * (
                    count * math.log(2 * math.pi * steady.S)
                    + float(nu[stop - k - count :] @ nu[stop - k - count :]) / steady.S
                )
                n_measured += stop - k
                segments.append(_Segment(k, stop, None, None, steady))
                x = xf[:, stop - 1].copy()
                P = steady.Pf.copy()
                ex_start, ex_Pf, ex_Pp = stop, [], []
                k = stop
    if ex_Pf:
        segments.append(_Segment(ex_start, n, np.array(ex_Pf), np.array(ex_Pp)))
    return xf, segments, loglik


def _covariances(segment: _Segment, k: int) -> tuple[np.ndarray, np.ndarray]:
    if segment.steady is not None:
        return segment.steady.Pf, segment.steady.Pp
    return segment.Pf[k - segment.start], segment.Pp[k - segment.start]


def _backward_fast(xf, segments, dt, dim):
    """RTS smoother over the forward pass; steady stretches as one backward linear recursion."""
    n = xf.shape[1]
    xs = np.empty_like(xf)
    xs[:, n - 1] = xf[:, n - 1]
    k = n - 2
    si = len(segments) - 1
    while k >= 0:
        while segments[si].start > k:
            si -= 1
        seg = segments[si]
        if seg.steady is not None and k + 1 < seg.stop:
            st = seg.steady
            s = seg.start
            # xs[k'] = C xs[k'+1] + (I - C F) xf[k'], run backwards from k down to s.
            xs[:, s : k + 1] = _linear_recursion(
                st.C,
                np.eye(dim) - st.C @ st.F,
                xf[:, k::-1] if s == 0 else xf[:, k : s - 1 : -1],
                st.C @ xs[:, k + 1],
            )[:, ::-1]
            k = s - 1
            continue
        Pf_k, _ = _covariances(seg, k)
        nxt = seg if k + 1 < seg.stop else segments[si + 1]
        _, Pp_next = _covariances(nxt, k + 1)
        F = _transition(dt[k + 1], dim)
        C = np.linalg.solve(Pp_next, F @ Pf_k).T
        xs[:, k] = xf[:, k] + C @ (xs[:, k + 1] - F @ xf[:, k])
        k -= 1
    return xs


def _run_reference(dt, z, measured, dim, q, r, x0, P0, smooth):
    """Run filterpy batch_filter (+ rts_smoother); return smoothed states (dim, n) or None, loglik."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=dim, dim_z=1)
    kf.x = x0.reshape(dim, 1).copy()
    kf.P = P0.copy()
    kf.R = np.array([[r]])
    kf.H = np.zeros((1, dim))
    kf.H[0, 0] = 1.0
    Fs = np.array([_transition(d, dim) for d in dt])
    Qs = np.array([_process_noise(d, dim, q) for d in dt])
    # filterpy skips the update for z=None; pass scalars (a column z silently broadcasts x).
    zs = [float(v) if m else None for v, m in zip(z, measured, strict=True)]
    means, covs, means_p, covs_p = kf.batch_filter(zs, Fs=Fs, Qs=Qs)
    idx = np.flatnonzero(measured)[dim:]
    nu = z[idx] - means_p[idx, 0, 0]
    S = covs_p[idx, 0, 0] + r
    loglik = -0.5 * float(np.sum(np.log(2 * np.pi * S) + nu * nu / S))
    if not smooth:
        return None, loglik
    # rts_smoother returns 4 arrays (its docstring says 3; rlabbe/filterpy#232).
    xs, _, _, _ = kf.rts_smoother(means, covs, Fs=Fs, Qs=Qs)
    return xs[:, :, 0].T, loglik


def estimate_measurement_noise(
    t_s, angle_deg, *, baseline_window=None, quantisation_deg=0.0, r_min_deg2=1e-8
) -> tuple[float, str]:
    """Measurement-noise variance R of a goniometer angle, deg^2.

    ``R = max(var(angle over baseline_window), quantisation_deg**2 / 12)`` (sample variance,
    ddof=1) when the window ``(start_s, end_s)`` (half-open ``[start, end)``) holds at least 3
    finite samples. Otherwise the noise is estimated from the whole record by the robust
    second-difference estimator ``(1.4826 MAD(diff(angle, 2)))**2 / 6`` (white noise of variance
    s2 gives second differences of variance 6 s2; a smooth movement barely contributes), with the
    same floor ``quantisation_deg**2 / 12``. The result is floored at ``r_min_deg2`` so that
    noise-free records still give a proper filter.

    Why a floor and not a sum: R is the variance of the recorded angle's error, quantised reading
    minus true angle. Over a trial the true angle moves through the counts, and the error of
    ``Q(theta + n)`` (``n`` white noise of SD ``sigma``) then has variance
    ``sigma**2 + step**2 / 12`` whatever ``sigma`` (Widrow: with ``theta`` uniform over a count,
    the rounding error is uniform and independent of the noise). A record whose noise dithers the
    ADC (``sigma`` above ~0.3 count, the goniometers here 0.3-1 count) already holds the
    quantisation in its sample variance: over a still baseline at one ``theta``,
    ``E var = sigma**2 + step**2 / 12 - E[b(theta)**2]``, the last term (the rounding's mean
    ``b`` at that offset, mean square ``sum_k step**2 exp(-4 pi**2 k**2 sigma**2 / step**2) /
    (2 pi**2 k**2)``) 0.1 % of R at 0.38 count. Adding ``step**2 / 12`` again counted it twice.
    Only where the noise does not dither (every sample on one count, variance 0) does the record
    miss it, and then ``step**2 / 12`` is the error's variance. Monte-Carlo check (200 000 still
    10-sample baselines, ``theta`` uniform over a count; tests/analysis/test_smoothing.py): the
    mean of ``var + step**2 / 12`` overstated the true error variance by +49, +59, +47, +37, +20,
    +8 and +1 % at ``sigma`` = 0.1, 0.2, 0.3, 0.38, 0.57, 1 and 3 counts, this floor by +22,
    +18, +6, +1.8, +0.1, 0 and 0 % (at and below 0.3 count a baseline at one offset cannot tell
    the noise from the rounding and the floor keeps the larger). The second differences of a
    quantised record take values on the count lattice, so below ~1 count their MAD is coarse
    (one or two counts) whichever rule; see docs/ACCURACY.md.

    Returns
    -------
    r_deg2 : float
    source : str
        "baseline" or "second_difference".
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    floor = max(quantisation_deg**2 / 12.0, r_min_deg2)
    if baseline_window is not None:
        lo, hi = baseline_window
        sel = (t >= lo) & (t < hi) & np.isfinite(y)
        if np.count_nonzero(sel) >= 3:
            return max(float(np.var(y[sel], ddof=1)), floor), "baseline"
    d2 = np.diff(y[np.isfinite(y)], 2)
    if d2.size == 0:
        return floor, "second_difference"
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return max((1.4826 * mad) ** 2 / 6.0, floor), "second_difference"


def _missing_runs(t: np.ndarray, measured: np.ndarray) -> tuple[tuple[float, float], ...]:
    miss = (~measured).astype(np.int8)
    edges = np.diff(np.concatenate(([0], miss, [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1) - 1
    return tuple((float(t[a]), float(t[b])) for a, b in zip(starts, stops, strict=True))


def _checked_inputs(t_s, angle_deg, *, model, method, initial_sd, q, r_deg2):
    """Validate :func:`smooth_angle`'s arguments; return (dim, t, z, dt, measured)."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {model!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    dim = MODELS[model]
    t = np.asarray(t_s, dtype=float)
    z = np.asarray(angle_deg, dtype=float)
    if t.ndim != 1 or z.shape != t.shape:
        raise ValueError(
            f"t_s and angle_deg must be 1-D of equal length, got shapes {t.shape} and {z.shape}"
        )
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s contains non-finite times")
    dt = np.diff(t, prepend=t[:1])
    if t.size > 1 and np.any(dt[1:] <= 0):
        k = int(np.flatnonzero(dt[1:] <= 0)[0]) + 1
        raise ValueError(f"t_s must be strictly increasing; sample {k} at {t[k]} s is not")
    measured = np.isfinite(z)
    if np.count_nonzero(measured) < dim + 2:
        raise ValueError(
            f"need at least {dim + 2} finite angle samples for model {model!r}, "
            f"got {np.count_nonzero(measured)}"
        )
    if len(initial_sd) < dim or min(initial_sd[:dim]) <= 0:
        raise ValueError(f"initial_sd needs {dim} positive values, got {initial_sd!r}")
    if q is not None and not q > 0:
        raise ValueError(f"q must be > 0, got {q}")
    if r_deg2 is not None and not r_deg2 > 0:
        raise ValueError(f"r_deg2 must be > 0, got {r_deg2}")

    return dim, t, z, dt, measured


def smooth_angle(
    t_s,
    angle_deg,
    *,
    model: str = "cv",
    r_deg2: float | None = None,
    q: float | None = None,
    quantisation_deg: float = 0.0,
    baseline_window: tuple[float, float] | None = None,
    method: str = "auto",
    q_bounds_rel: tuple[float, float] = (1e-10, 1e6),
    q_xatol: float = 0.01,
    initial_sd: tuple[float, ...] = (10.0, 100.0, 1000.0),
    regular_rtol: float = 1e-6,
    steady_rtol: float = 1e-12,
    r_min_deg2: float = 1e-8,
) -> SmoothedAngle:
    """Kalman filter + Rauch-Tung-Striebel smoother of an angle record.

    Parameters
    ----------
    t_s : array_like of shape (n_samples,)
        Sample times, seconds, strictly increasing (irregular spacing allowed).
    angle_deg : array_like of shape (n_samples,)
        Measured angle, degrees; NaN marks a missing sample.
    model : {"cv", "ca"}
        Constant-velocity or constant-acceleration kinematic model (module docstring).
    r_deg2 : float, optional
        Measurement-noise variance, deg^2. Default: :func:`estimate_measurement_noise` with
        ``baseline_window`` and ``quantisation_deg``.
    q : float, optional
        Process-noise spectral density (deg^2/s^3 for "cv", deg^2/s^5 for "ca"). Default: the
        maximiser of the innovations log-likelihood, found by a bounded scalar search over
        ``log q`` (``scipy.optimize.minimize_scalar``, tolerance ``q_xatol`` in ``log q``).
    quantisation_deg : float
        ADC quantisation step, degrees; the estimated R is at least ``step**2 / 12`` (the
        rounding error's variance, which a record whose noise dithers the ADC already holds:
        :func:`estimate_measurement_noise`).
    baseline_window : (float, float), optional
        Pre-stimulus window ``[start_s, end_s)`` whose variance estimates R.
    method : {"auto", "fast", "reference"}
        "reference" runs filterpy (``batch_filter`` + ``rts_smoother``); "fast" the steady-state
        vectorised recursion with exact transients (module docstring); "auto" is "fast".
    q_bounds_rel : (float, float)
        Search bounds of the dimensionless ratio ``q dt**(2d-1) / r`` (``dt`` the median step).
    q_xatol : float
        Absolute tolerance of the search in ``log q``.
    initial_sd : tuple of float
        Prior standard deviations of angle (deg), velocity (deg/s) and acceleration (deg/s^2).
    regular_rtol : float
        Steps within this relative tolerance of the median step count as regular; the fast method
        uses the median step for them.
    steady_rtol : float
        The fast method switches to the steady state once every prediction-covariance entry is
        within ``steady_rtol`` (relative to ``sqrt(P_ii P_jj)``) of the DARE solution.
    r_min_deg2 : float
        Floor of the estimated R, deg^2.

    Returns
    -------
    SmoothedAngle
    """
    dim, t, z, dt, measured = _checked_inputs(t_s, angle_deg, model=model, method=method,
                                              initial_sd=initial_sd, q=q, r_deg2=r_deg2)

    if r_deg2 is None:
        r, r_source = estimate_measurement_noise(
            t,
            z,
            baseline_window=baseline_window,
            quantisation_deg=quantisation_deg,
            r_min_deg2=r_min_deg2,
        )
    else:
        r, r_source = float(r_deg2), "given"

    dt_ref = float(np.median(dt[1:]))
    regular = np.abs(dt - dt_ref) <= regular_rtol * dt_ref
    regular[0] = False
    used = "reference" if method == "reference" else "fast"
    dt_fast = np.where(regular, dt_ref, dt)
    zf = np.where(measured, z, 0.0)
    x0 = np.zeros(dim)
    x0[0] = z[measured][0]
    P0 = np.diag(np.asarray(initial_sd[:dim], dtype=float) ** 2)

    def run(qv: float, smooth: bool):
        """(smoothed states or None, loglik, samples run through the exact recursion)."""
        if used == "reference":
            xs, ll = _run_reference(dt, zf, measured, dim, qv, r, x0, P0, smooth)
            return xs, ll, z.size
        steady = _steady_state(dt_ref, dim, qv, r) if np.any(regular) else None
        xf, segments, ll = _forward_fast(
            dt_fast, zf, measured, regular, dim, qv, r, x0, P0, steady, steady_rtol
        )
        exact = sum(g.stop - g.start for g in segments if g.steady is None)
        return (_backward_fast(xf, segments, dt_fast, dim) if smooth else None), ll, exact

    if q is None:
        unit = dt_ref ** (2 * dim - 1) / r
        lo, hi = (math.log(b / unit) for b in q_bounds_rel)

        def negloglik(logq: float) -> float:
            return -run(math.exp(logq), False)[1]

        res = scipy.optimize.minimize_scalar(
            negloglik, bounds=(lo, hi), method="bounded", options={"xatol": q_xatol}
        )
        qv, q_source = float(math.exp(res.x)), "max_loglik"
        if min(res.x - lo, hi - res.x) < 10 * q_xatol:
            logger.debug("q search ended at a bound (q=%g)", qv)
            q_source = "max_loglik_at_bound"
    else:
        qv, q_source = float(q), "given"

    xs, loglik, exact_steps = run(qv, True)
    params = {
        "model": model,
        "method": method,
        "method_used": used,
        "q_source": q_source,
        "r_source": r_source,
        "quantisation_deg": quantisation_deg,
        "baseline_window": None if baseline_window is None else tuple(baseline_window),
        "q_bounds_rel": tuple(q_bounds_rel),
        "q_xatol": q_xatol,
        "initial_sd": tuple(initial_sd[:dim]),
        "regular_rtol": regular_rtol,
        "steady_rtol": steady_rtol,
        "r_min_deg2": r_min_deg2,
        "dt_s": dt_ref,
        # Samples the exact (per-sample) recursion handled; the rest ran as steady state.
        "exact_steps": exact_steps,
    }
    return SmoothedAngle(
        t_s=t,
        angle=xs[0].copy(),
        velocity=xs[1].copy(),
        acceleration=xs[2].copy() if dim == 3 else None,
        q=qv,
        r=r,
        gaps=_missing_runs(t, measured),
        loglik=float(loglik),
        params=params,
    )

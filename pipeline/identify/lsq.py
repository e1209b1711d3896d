"""Bounded least squares whose finite-difference step does not vanish near zero.

``scipy.optimize.least_squares(..., diff_step=h)`` takes the forward-difference step
``h * |x|`` for every parameter: a parameter that comes close to 0 (a delay or a recruitment
threshold at its lower bound 0, a gain trend near 0) gets a step of ``1e-19`` and more, its
residuals do not change over it, its Jacobian column is zero and the trust region never moves it
again. On synthetic recruitment sessions the delay froze at 1e-13 s with an RSS 3.6 times the
truth's (0.073 s); at a delay of 1e-10 s the difference quotient is 28 times the true slope.
Here the step is ``max(h |x|, sqrt(eps))``: scipy's own step wherever ``h |x|`` is larger (the
same optimum, to rounding), and never smaller than the step scipy takes at exactly 0.
"""

from __future__ import annotations

import numpy as np
from scipy import optimize

__all__ = ["least_squares"]

#: The smallest forward-difference step, the one scipy takes at x = 0 (``sqrt(eps)``).
MIN_STEP = float(np.sqrt(np.finfo(float).eps))


def _steps(x, rel_step, lb, ub):
    """Forward steps ``max(rel |x|, MIN_STEP)``, turned inwards at a bound as scipy does."""
    h = np.where(x >= 0, 1.0, -1.0) * np.maximum(rel_step * np.abs(x), MIN_STEP)
    lower, upper = x - lb, ub - x
    violated = (x + h < lb) | (x + h > ub)
    fitting = np.abs(h) <= np.maximum(lower, upper)
    h[violated & fitting] *= -1.0
    h = np.where(~fitting & (upper >= lower), upper, h)
    return np.where(~fitting & (upper < lower), -lower, h)


def least_squares(fun, x0, *, bounds, rel_step: float = 1e-6, args=(), **kwargs):
    """``scipy.optimize.least_squares`` with a forward-difference Jacobian (module docstring).

    Parameters
    ----------
    fun : callable
        ``fun(x, *args)``: the residual vector.
    x0 : array_like
        Start, within ``bounds``.
    bounds : (array_like, array_like)
        Lower and upper bounds (``-inf``/``inf`` for none).
    rel_step : float, default 1e-6
        Relative step (scipy's ``diff_step``).
    args : tuple
        Extra arguments of ``fun``.
    **kwargs
        Other keywords of ``scipy.optimize.least_squares`` (``method``, ``x_scale``, ...).

    Returns
    -------
    scipy.optimize.OptimizeResult
    """
    x0 = np.asarray(x0, dtype=float)
    lb, ub = (np.broadcast_to(np.asarray(b, dtype=float), x0.shape) for b in bounds)
    last = {}

    def residuals(x, *a):
        r = fun(x, *a)
        last["x"], last["f"] = x.copy(), r
        return r

    def jac(x, *a):
        # scipy evaluates the residuals at x just before: reuse them, as its own 2-point does
        f0 = last["f"] if "x" in last and np.array_equal(last["x"], x) else fun(x, *a)
        h = _steps(x, rel_step, lb, ub)
        out = np.empty((np.size(f0), x.size))
        for i in range(x.size):
            xi = x.copy()
            xi[i] += h[i]
            out[:, i] = (fun(xi, *a) - f0) / (xi[i] - x[i])  # the representable step
        return out

    return optimize.least_squares(residuals, x0, jac=jac, bounds=(lb, ub), args=args, **kwargs)

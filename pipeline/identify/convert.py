"""Identified plants as python-control transfer functions (for design and replay).

Discrete transfer functions are returned in python-control's positive powers of z with ``dt`` set;
the ARX polynomials themselves stay in ascending powers of q^-1 (MATLAB), ``nk`` = total delay.
"""

from __future__ import annotations

import math

import control
import numpy as np

__all__ = ["arx_to_tf", "first_order_to_continuous", "first_order_to_tf"]


def _check_plant(kp, tp, delay_s):
    if not math.isfinite(kp):
        raise ValueError(f"kp must be finite, got {kp!r}")
    if not tp > 0:
        raise ValueError(f"tp must be > 0 s, got {tp!r}")
    if not delay_s >= 0:
        raise ValueError(f"delay_s must be >= 0 s, got {delay_s!r}")


def first_order_to_tf(kp: float, tp: float, delay_s: float, dt_s: float, *,
                      delay_mode: str = "round") -> control.TransferFunction:
    """Discrete (ZOH) transfer function of ``kp e^{-delay_s s} / (tp s + 1)``.

    Parameters
    ----------
    kp : float
        Gain, deg/Vpp.
    tp : float
        Time constant, s.
    delay_s : float
        Dead time, s.
    dt_s : float
        Sample period, s.
    delay_mode : {"round", "exact"}, default "round"
        ``"round"``: the delay becomes ``z^-k`` with ``k = round(delay_s / dt_s)`` (nearest
        sample, halves rounded up, i.e. ``floor(x + 0.5)``) in series with
        ``c2d(kp/(tp s + 1), dt_s, "zoh")``; the fractional part is lost (an error of at most
        half a sample). ``"exact"``: the modified z-transform of the fractional delay,
        ``(b1 z + b2) / (z^(m+1) (z - alpha))``, identical at the sample instants to the
        simulation :func:`pipeline.identify.first_order.simulate_first_order` uses in the fit.

    Returns
    -------
    control.TransferFunction
        Discrete, ``dt = dt_s``.
    """
    _check_plant(kp, tp, delay_s)
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    if delay_mode == "round":
        k = int(math.floor(delay_s / dt_s + 0.5))
        g = control.c2d(control.tf([kp], [tp, 1.0]), dt_s, method="zoh")
        return g * control.tf([1.0], [1.0] + [0.0] * k, dt_s) if k else g
    if delay_mode == "exact":
        steps = delay_s / dt_s
        m = int(math.floor(steps + 1e-12))
        f = max(steps - m, 0.0)
        alpha = math.exp(-dt_s / tp)
        late = math.exp(-(1.0 - f) * dt_s / tp)
        num = [kp * (1.0 - late), kp * (late - alpha)]
        den = np.polymul([1.0] + [0.0] * (m + 1), [1.0, -alpha])
        return control.tf(num, den, dt_s)
    raise ValueError(f"delay_mode must be 'round' or 'exact', got {delay_mode!r}")


def arx_to_tf(a, b, nk: int, dt_s: float) -> control.TransferFunction:
    """Discrete transfer function ``q^-nk B(q) / A(q)`` of an ARX model.

    Parameters
    ----------
    a : array_like of shape (na + 1,)
        A polynomial in ascending powers of q^-1, ``a[0] == 1``.
    b : array_like of shape (nb,)
        B coefficients; ``b[j]`` multiplies ``u(t - nk - j)``.
    nk : int
        Total input delay in samples (MATLAB convention).
    dt_s : float
        Sample period, s.

    Returns
    -------
    control.TransferFunction
        ``(b0 z^(L-nk) + ... ) / (z^L + a1 z^(L-1) + ...)`` with ``L = max(na, nk + nb - 1)``.
    """
    a = np.atleast_1d(np.asarray(a, dtype=float))
    b = np.atleast_1d(np.asarray(b, dtype=float))
    if a.ndim != 1 or a.size < 1 or a[0] != 1.0:
        raise ValueError(f"a must be 1-D with a[0] == 1, got {a}")
    if b.ndim != 1 or b.size < 1:
        raise ValueError(f"b must be 1-D and non-empty, got {b}")
    if isinstance(nk, bool) or not isinstance(nk, (int, np.integer)) or nk < 0:
        raise ValueError(f"nk must be an int >= 0, got {nk!r}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    na, nb = a.size - 1, b.size
    length = max(na, nk + nb - 1)
    num = np.concatenate([np.zeros(nk), b, np.zeros(length - nk - nb + 1)])
    den = np.concatenate([a, np.zeros(length - na)])
    return control.tf(num, den, dt_s)


def first_order_to_continuous(kp: float, tp: float, delay_s: float,
                              pade_order: int | None = None) -> control.TransferFunction:
    """Continuous transfer function of ``kp e^{-delay_s s} / (tp s + 1)``.

    Parameters
    ----------
    kp, tp, delay_s : float
        Gain (deg/Vpp), time constant (s), dead time (s).
    pade_order : int or None, default None
        Order of the Padé approximation of the delay (``control.pade``). None is only valid
        with ``delay_s == 0`` (the source's delay-free model): a rational transfer function
        cannot hold a pure delay, and dropping it silently would change the plant.

    Returns
    -------
    control.TransferFunction
        Continuous (``dt = 0``).
    """
    _check_plant(kp, tp, delay_s)
    g = control.tf([kp], [tp, 1.0])
    if pade_order is None:
        if delay_s != 0:
            raise ValueError(f"delay_s={delay_s} s cannot be represented without a Padé "
                             "approximation: pass pade_order (e.g. 3) or delay_s=0")
        return g
    if isinstance(pade_order, bool) or not isinstance(pade_order, (int, np.integer)) \
            or pade_order < 1:
        raise ValueError(f"pade_order must be an int >= 1 or None, got {pade_order!r}")
    if delay_s == 0:
        return g
    num, den = control.pade(delay_s, int(pade_order))
    return g * control.tf(num, den)

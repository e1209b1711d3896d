"""The stimulator and its controller, as the Souza (2019) system runs them.

The controller is the PI ``C(s) = Kc (Tc s + 1)/s`` (Kc is the integral gain, Kc*Tc the
proportional gain; not the ISA form), discretised with Tustin at the log period ``Ts`` in the
I-P structure of DOMAIN.md section 5 (the setpoint enters only through the integrator)::

    u[k] = u[k-1] + Kc (Ts/2) (r[k] + r[k-1]) - Kc (Ts/2 + Tc) y[k] + Kc (Tc - Ts/2) y[k-1]

The internal ``u`` is not limited (the source has no anti-windup); the output is clipped to
``[0, max_vpp]`` and multiplied by the start ramp. The output is 50 Hz bursts of biphasic pulses
(``pulse_us`` per phase, ``pulses_per_burst`` pulses 1 ms apart); only the amplitude is controlled.
The antagonist channel carries ``antagonist_ratio`` times the agonist amplitude.

Two other readings of the same (Kc, Tc) are offered (:data:`CONTROL_LAWS`, DOMAIN.md section 5):
the error-based PI of the printed ``C(s)`` (set-point weight 1) and the ISA form
``Kc (1 + 1/(Tc s))``. All three are the incremental Tustin law with integral gain ``Ki``,
proportional gain ``Kp`` and set-point weight ``b``::

    u[k] - u[k-1] = Ki (Ts/2) (e[k] + e[k-1]) + Kp (b (r[k] - r[k-1]) - (y[k] - y[k-1]))

with ``(Ki, Kp, b)`` = ``(Kc, Kc Tc, 0)`` (``"ip"``, the printed law), ``(Kc, Kc Tc, 1)`` (``"pi"``)
and ``(Kc/Tc, Kc, 1)`` (``"isa"``); the setpoint steps from 0 to r when stimulation starts, so the
laws with ``b = 1`` give the proportional kick ``Kp r`` on the first row.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CONTROL_LAWS", "law_gains", "law_increment", "pi_increment", "pi_ip_sequence", "ramp_gain", "output_vpp", "burst_times_s",
           "PULSES_PER_BURST", "PULSE_PERIOD_S"]

PULSES_PER_BURST = 5
PULSE_PERIOD_S = 1e-3
#: The control laws a (Kc, Tc) pair can be read as (module docstring), by name.
CONTROL_LAWS = ("ip", "pi", "isa")


def law_gains(kc, tc, law: str):
    """Integral gain, proportional gain and set-point weight of ``law`` for the pair (Kc, Tc).

    Parameters
    ----------
    kc, tc : float or ndarray
        The source's controller settings (Kc, Tc s).
    law : {"ip", "pi", "isa"}
        The reading (module docstring).

    Returns
    -------
    (ki, kp, b) : tuple
        ``ki`` Vpp/(deg s), ``kp`` Vpp/deg, ``b`` the set-point weight (0 or 1).
    """
    if law == "ip":
        return kc, kc * tc, 0.0
    if law == "pi":
        return kc, kc * tc, 1.0
    if law == "isa":
        return kc / tc, kc, 1.0
    raise ValueError(f"law must be one of {CONTROL_LAWS}, got {law!r}")


def law_increment(r, r_prev, y, y_prev, *, ki, kp, b, ts_s):
    """One step ``u[k] - u[k-1]`` of the general incremental law (module docstring).

    Parameters
    ----------
    r, r_prev : float or ndarray
        Setpoint at k and k-1, degrees.
    y, y_prev : float or ndarray
        Measured angle relative to the start position at k and k-1, degrees.
    ki, kp, b : float or ndarray
        Integral gain Vpp/(deg s), proportional gain Vpp/deg, set-point weight (see
        :func:`law_gains`).
    ts_s : float or ndarray
        Control period, s.
    """
    return (ki * (ts_s / 2) * ((r - y) + (r_prev - y_prev))
            + kp * (b * (r - r_prev) - (y - y_prev)))


def pi_increment(r, r_prev, y, y_prev, *, kc, tc, ts_s):
    """One step of the incremental I-P Tustin law: ``u[k] - u[k-1]``.

    Parameters
    ----------
    r, r_prev : float or ndarray
        Setpoint at k and k-1, degrees.
    y, y_prev : float or ndarray
        Measured angle relative to the start position at k and k-1, degrees.
    kc : float or ndarray
        Integral gain, Vpp/(deg s).
    tc : float or ndarray
        Zero time constant, s (proportional gain ``kc*tc`` Vpp/deg).
    ts_s : float or ndarray
        Control period, s.
    """
    return (kc * (ts_s / 2) * (r + r_prev) - kc * (ts_s / 2 + tc) * y
            + kc * (tc - ts_s / 2) * y_prev)


def pi_ip_sequence(r, y, *, kc: float, tc: float, ts_s: float, u0: float = 0.0,
                   r_prev: float = 0.0, y_prev: float = 0.0) -> np.ndarray:
    """Compute the internal (unclipped) controller output over whole sequences, shape like ``r``.

    Vectorised with a cumulative sum: the law is a pure accumulator of its increments.
    """
    r = np.asarray(r, float)
    y = np.asarray(y, float)
    rp = np.concatenate([[r_prev], r[:-1]])
    yp = np.concatenate([[y_prev], y[:-1]])
    return u0 + np.cumsum(pi_increment(r, rp, y, yp, kc=kc, tc=tc, ts_s=ts_s))


def ramp_gain(t_since_on_s, ramp_s):
    """Start ramp of the pulse generator's DAC: 0 at switch-on, 1 after ``ramp_s`` seconds."""
    t = np.asarray(t_since_on_s, float)
    return np.clip(t / np.maximum(ramp_s, 1e-9), 0.0, 1.0)


def output_vpp(u, t_since_on_s, *, ramp_s, max_vpp):
    """Amplitude the stimulator puts out for internal command ``u``: clipped, then ramped."""
    return np.clip(u, 0.0, max_vpp) * ramp_gain(t_since_on_s, ramp_s)


def burst_times_s(t_first_s: float, t_end_s: float, burst_hz: float) -> np.ndarray:
    """Burst onset times from ``t_first_s`` (inclusive) to ``t_end_s`` (exclusive)."""
    n = max(0, int(np.ceil((t_end_s - t_first_s) * burst_hz - 1e-9)))
    return t_first_s + np.arange(n) / burst_hz

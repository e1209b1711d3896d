"""The stimulator and its controller, as the Souza (2019) system runs them.

The controller is the PI ``C(s) = Kc (Tc s + 1)/s`` (Kc is the integral gain, Kc*Tc the
proportional gain; not the ISA form), discretised with Tustin at the log period ``Ts`` in the
I-P structure of DOMAIN.md section 5 (the setpoint enters only through the integrator)::

    u[k] = u[k-1] + Kc (Ts/2) (r[k] + r[k-1]) - Kc (Ts/2 + Tc) y[k] + Kc (Tc - Ts/2) y[k-1]

The internal ``u`` is not limited (the source has no anti-windup); the output is clipped to
``[0, max_vpp]`` and multiplied by the start ramp. The output is 50 Hz bursts of biphasic pulses
(``pulse_us`` per phase, ``pulses_per_burst`` pulses 1 ms apart); only the amplitude is controlled.
The antagonist channel carries ``antagonist_ratio`` times the agonist amplitude.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pi_increment", "pi_ip_sequence", "ramp_gain", "output_vpp", "burst_times_s",
           "PULSES_PER_BURST", "PULSE_PERIOD_S"]

PULSES_PER_BURST = 5
PULSE_PERIOD_S = 1e-3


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
    """Internal (unclipped) controller output over whole sequences, shape like ``r``.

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

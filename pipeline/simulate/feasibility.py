"""Linear feasibility of the souza2019 legs: whether any linear leg of a family fits them.

Issue 17 calibrates one twin leg per source leg (volunteer x side) to that leg's closed-loop
trials. This module asks the prior question for each leg and each control law of
:data:`pipeline.simulate.stimulator.CONTROL_LAWS`: is there any *linear* leg of a family
(:data:`FAMILIES`),

    "fopdt":  P(s) = K e^{-D s} / (tau s + 1)        (K deg/Vpp, tau s, D s)
    "shank":  P(s) = K e^{-D s} / ((tau s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))

on a log grid of K, tau and the effective delay L (:data:`GAIN_RANGE_DEG_PER_VPP`,
:data:`TAU_RANGE_S`, :data:`DELAY_RANGE_S`; for "shank" also the damping,
:data:`DAMPING_RANGE_NMS`) for which every one of the leg's trials, closed with the law's
incremental Tustin PI at the source's Kc, Tc and log period Ts, meets all three of

* **decay**: the discrete closed loop's slowest oscillating or unstable mode
  (:func:`slowest_decay_per_s`) decays by :data:`DECAY_E_FOLDS` e-folds within the source's
  settling time TA (where the source gives one);
* **settling**: the held entry into the settling band (:data:`SETTLING_BAND`; the start of
  the first stay of SETTLED_HOLD_S in it, the source's TA; the final entry until 2026-12-18) of
  the step response from rest lies within a factor :data:`SETTLE_FACTOR` or
  :data:`SETTLE_ABS_S` of TA - AEM (the source's settling time less its electromechanical
  delay: the linear leg's delay already holds the physiological part of the source's onset);
* **overshoot**: the first-peak overshoot (:data:`FIRST_PEAK_DROP`) lies within
  :data:`OVERSHOOT_ABS_DEG` + :data:`OVERSHOOT_REL` x UM of the source's UM (where the source
  only gives a lower bound, :data:`OVERSHOOT_LOWER_BOUND_DEG`, at least that bound less
  :data:`OVERSHOOT_ABS_DEG`, or a loop that does not decay: the source's row says "unstable").

The "shank" family is the twin's own model class: :func:`pipeline.simulate.leg.linearise`
(class :class:`~pipeline.simulate.leg.LinearPlant`) at the trial's target, activation in
series with the shank's second order. Its natural frequency is fixed by the twin's fixed
anthropometry and elasticity at the target (:func:`shank_modes`: 5.34 / 4.99 / 4.51 rad/s at
22 / 30 / 40 deg); the grid holds the damping b_nms over the twin's calibration bounds, quoted as
the damping ratio at :data:`ZETA_REF_DEG` (0.14-3.32; the fitted twin legs lie at 0.24-3.3);
on a q+i trial the hamstrings come off the gain and add their co-contraction damping
(:func:`trial_leg`). A lightly damped shank overshoots by itself, which no first-order leg does,
so the first-order verdict alone says nothing about the twin's model class.

The leg is driven through the controller's zero-order hold, discretised exactly with the
fractional dead time (:func:`leg_zoh`: :func:`pipeline.identify.plant.zoh_delay_filter` on the
family's state space); the grid's L is the effective delay D + Ts/2 (the hold's half period is
in the ZOH, as :func:`pipeline.simulate.calibrate.loop_decay_per_s` counts it). The loop is
linear: no output clip, no start ramp, no recruitment threshold. The step response runs over
min(stimulated time - AEM, :data:`HORIZON_CAP_S`); the metrics are the twin surrogate's
(:func:`pipeline.simulate.calibrate.surrogate_metrics`). The shank grid is pruned trial by
trial (:func:`leg_feasibility`): a point needs every trial.

What it found on the fine grids (docs/simulation.md, "What no linear leg can do", has the
table): V02 right, V03 right, V04 right and V06 left are infeasible under every law in both
families; V11 right is so only as a first-order leg (the shank passes under PI, lightly damped)
and V07 right only as the twin's shank (first order it passes under PI and ISA; with the
twin's fixed 5 rad/s shank it does not). The verdict is about these two linear families on
these grids, not about every linear leg.

``python -m pipeline.simulate.feasibility [--family fopdt|shank] [--laws ...]
[--grid coarse|fine]`` prints the table.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import math
import sys
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from pipeline.identify.plant import zoh_delay_filter
from pipeline.simulate.calibrate import (
    BOUNDS,
    FIRST_PEAK_DROP,
    LOOP_E_FOLDS,
    SETTLING_BAND,
    START,
    SourceTrial,
    source_trials,
    surrogate_metrics,
)
from pipeline.simulate.leg import rest_angle_rad, static_stiffness
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains, law_increment
from pipeline.simulate.twin import TWIN_FIXED, twin_leg

__all__ = ["GAIN_RANGE_DEG_PER_VPP", "TAU_RANGE_S", "DELAY_RANGE_S", "FAMILIES", "GRIDS",
           "DAMPING_RANGE_NMS", "ZETA_REF_DEG", "COCONTRACTION_VEQ_VPP", "DECAY_E_FOLDS",
           "SETTLE_FACTOR", "SETTLE_ABS_S", "OVERSHOOT_ABS_DEG", "OVERSHOOT_REL",
           "OVERSHOOT_LOWER_BOUND_DEG", "HORIZON_CAP_S", "OSCILLATION_IMAG_TOL", "FIRST_PEAK_DROP",
           "SETTLING_BAND", "parameter_grid", "shank_modes", "trial_leg", "leg_zoh",
           "closed_loop_poles",
           "slowest_decay_per_s", "step_response", "overshoot_settling", "trial_violations",
           "GainGap", "gain_gap", "LegFeasibility", "leg_feasibility", "cohort_feasibility", "main"]

#: Grid of the leg's small-signal gain, deg/Vpp (log-spaced).
GAIN_RANGE_DEG_PER_VPP = (0.05, 20.0)
#: Grid of the activation time constant, s (log-spaced; the twin's tau_act_s bounds).
TAU_RANGE_S = (0.2, 8.0)
#: Grid of the effective delay L = D + Ts/2, s (log-spaced; the twin's physiological range).
DELAY_RANGE_S = (0.03, 0.4)
#: Leg families: the first-order-plus-dead-time leg and the twin's linearised shank
#: (activation in series with the shank's second order; module docstring).
FAMILIES = ("fopdt", "shank")
#: Grid sizes by family and name: "fine" is the documented analysis, "coarse" the test suite's;
#: (n_gain, n_tau, n_delay) for "fopdt", (n_gain, n_tau, n_delay, n_zeta) for "shank".
GRIDS = {"fopdt": {"coarse": (14, 7, 4), "fine": (56, 22, 14)},
         "shank": {"coarse": (14, 7, 4, 4), "fine": (56, 22, 14, 10)}}
#: Grid of the shank's viscous damping b_nms, N m s/rad (log-spaced; the twin's calibration
#: bounds, :data:`pipeline.simulate.calibrate.BOUNDS`); its axis is the damping ratio at
#: :data:`ZETA_REF_DEG`.
DAMPING_RANGE_NMS = BOUNDS["b_nms"]
#: Target above rest (deg) at which the shank family's damping-ratio axis is quoted.
ZETA_REF_DEG = 30.0
#: Agonist equilibrium voltage (Vpp) at which the shank family adds the hamstrings'
#: co-contraction damping ``b_cc c_ham ratio v_eq`` to a q+i trial (a linear leg has no
#: equilibrium voltage of its own; the fitted twin's q+i trials hold theirs at 37-80 Vpp under
#: ISA, 45-148 under I-P, 79-214 under PI: docs/simulation.md gives the verdicts at 0 and 215).
COCONTRACTION_VEQ_VPP = 80.0
#: e-folds the slowest oscillating or unstable mode must decay by within the source's TA (the
#: calibration's LOOP_E_FOLDS).
DECAY_E_FOLDS = LOOP_E_FOLDS
#: Settling within this factor of TA - AEM ...
SETTLE_FACTOR = 1.5
#: ... or within this many seconds of it.
SETTLE_ABS_S = 0.5
#: First-peak overshoot within OVERSHOOT_ABS_DEG + OVERSHOOT_REL * UM of the source's UM, deg.
OVERSHOOT_ABS_DEG = 2.0
OVERSHOOT_REL = 0.3
#: Source tests whose UM is only a lower bound, deg: test 28 (souza2019_tests.csv: "UM cell
#: '>20', UM lower bound only; oscillations, unstable").
OVERSHOOT_LOWER_BOUND_DEG = {28: 20.0}
#: Longest step response simulated, s (the prolonged trials settle or not well before).
HORIZON_CAP_S = 60.0
#: |Im z| above which a closed-loop pole counts as oscillating.
OSCILLATION_IMAG_TOL = 1e-9
# grid points simulated at once: bounds the (rows x points) arrays to ~85 MB each on the fine
# grid (two batches), where all 17 248 at once peak above 1 GB
_BATCH_COLUMNS = 8800


def parameter_grid(grid: str = "coarse", family: str = "fopdt") -> tuple[np.ndarray, ...]:
    """Return the log-spaced axes of a named grid.

    Parameters
    ----------
    grid : {"coarse", "fine"}
        Key of :data:`GRIDS`.
    family : {"fopdt", "shank"}
        Leg family (:data:`FAMILIES`).

    Returns
    -------
    tuple of ndarray
        Gain deg/Vpp, tau s and effective delay s; for "shank" also the damping ratio at
        :data:`ZETA_REF_DEG` (:data:`DAMPING_RANGE_NMS` over ``2 sqrt(k J)`` there).
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if grid not in GRIDS[family]:
        raise ValueError(f"grid must be one of {sorted(GRIDS[family])}, got {grid!r}")
    nk, nt, nl, *nz = GRIDS[family][grid]
    axes = (np.geomspace(*GAIN_RANGE_DEG_PER_VPP, nk), np.geomspace(*TAU_RANGE_S, nt),
            np.geomspace(*DELAY_RANGE_S, nl))
    if family == "shank":
        crit = shank_modes(ZETA_REF_DEG)[1]
        axes += (np.geomspace(*DAMPING_RANGE_NMS, nz[0]) / crit,)
    return axes


def shank_modes(target_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the natural frequency, critical damping and stiffness of the twin's shank at a target.

    The shank is held ``target_deg`` above its rest angle.

    The anthropometry and elasticity are fixed for every twin leg (the Ferrarin-Pedotti values
    and :data:`pipeline.simulate.twin.TWIN_FIXED`), so these depend on the target alone
    (4.99 rad/s at 30 deg). Broadcasts.

    Returns
    -------
    wn_rad_s : ndarray
        ``sqrt(k / J)``, rad/s.
    critical_nms : ndarray
        ``2 sqrt(k J)``, N m s/rad: ``zeta = b_nms / critical_nms``.
    stiffness_nm_per_rad : ndarray
        ``k`` (:func:`pipeline.simulate.leg.static_stiffness`), N m/rad.
    """
    leg = twin_leg(START)
    k = static_stiffness(rest_angle_rad(leg) + np.radians(np.asarray(target_deg, float)), leg)
    return np.sqrt(k / leg.j_kgm2), 2.0 * np.sqrt(k * leg.j_kgm2), k


def trial_leg(trial: SourceTrial, family: str, gain, zeta=None) -> tuple:
    """Return the leg one trial sees: its gain deg/Vpp and, for the shank family, its (zeta, wn).

    The shank family linearises the shank at the trial's target (:func:`shank_modes`), as
    :func:`pipeline.simulate.leg.linearise` does: the natural frequency there, the damping ratio
    of the grid's damping (``zeta`` is quoted at :data:`ZETA_REF_DEG`) plus the hamstrings'
    co-contraction damping ``b_cc c_ham ratio v_eq`` (at ``v_eq`` =
    :data:`COCONTRACTION_VEQ_VPP`), and the hamstrings' opposing torque per agonist Vpp,
    ``c_ham ratio``, off the gain (0.018-0.046 deg/Vpp on the source's q+i trials).

    Parameters
    ----------
    trial : SourceTrial
        The trial (target and hamstring ratio).
    family : {"fopdt", "shank"}
        Leg family.
    gain : ndarray
        Grid gains, deg/Vpp (the quadriceps' alone for "shank").
    zeta : ndarray, optional
        Grid damping ratios at :data:`ZETA_REF_DEG` ("shank").

    Returns
    -------
    tuple
        ``(gain,)`` for "fopdt", ``(gain, zeta, wn_rad_s)`` for "shank".
    """
    if family == "fopdt":
        return (gain,)
    wn, crit, k = shank_modes(trial.target_deg)
    c_ham = TWIN_FIXED["c_ham_nm_per_vpp"] * trial.ratio  # N m per agonist Vpp
    damping = (zeta * shank_modes(ZETA_REF_DEG)[1]
               + TWIN_FIXED["b_cc_s_per_rad"] * c_ham * COCONTRACTION_VEQ_VPP)
    return (gain - math.degrees(c_ham / float(k)), damping / crit, np.full(gain.shape, wn))


def _shank_abc(tau_s: float, zeta: float, wn_rad_s: float):
    """State space (A, B, C) of the unit-gain shank leg ``1/((tau s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))``.

    States: the activation (``tau a' = -a + u``), the angle ``y`` and its rate
    (``y'' = wn^2 (a - y) - 2 zeta wn y'``): :func:`pipeline.simulate.leg.linearise`'s plant with
    the torque in units of the angle it holds.
    """
    a_mat = [[-1.0 / tau_s, 0.0, 0.0], [0.0, 0.0, 1.0],
             [wn_rad_s ** 2, -wn_rad_s ** 2, -2.0 * zeta * wn_rad_s]]
    return a_mat, [1.0 / tau_s, 0.0, 0.0], [0.0, 1.0, 0.0]


@functools.lru_cache(maxsize=65536)
def _zoh_leg(tau_s: float, dead_time_s: float, ts_s: float, zeta: float, wn_rad_s: float) -> tuple:
    """(num, den, d) of one unit-gain leg (``wn_rad_s`` 0: first order); cached per distinct leg."""
    abc = (([[-1.0 / tau_s]], [1.0 / tau_s], [1.0]) if wn_rad_s == 0
           else _shank_abc(tau_s, zeta, wn_rad_s))
    b, a = zoh_delay_filter(*abc, dead_time_s, ts_s)
    # b holds 0 up to lag d, then the n + 1 weights at lags d + 1 ... d + n + 1
    n = a.size - 1
    return tuple(b[-(n + 1):]), tuple(a), b.size - n - 2


def leg_zoh(tau_s, dead_time_s, ts_s: float, zeta=None, wn_rad_s=None):
    """Exact zero-order-hold discretisation of the unit-gain leg with a fractional delay.

    The first-order leg ``e^{-D s}/(tau s + 1)`` (``zeta`` None) or the shank leg
    ``e^{-D s}/((tau s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))``. With ``D = d Ts + delta``
    (``0 <= delta < Ts``) the input held over ``[k Ts, (k+1) Ts)`` is ``u[k-d-1]`` for its first
    ``delta`` and ``u[k-d]`` for the rest, so with ``n`` the order::

        y[k+1] = -den[1] y[k] - ... - den[n] y[k+1-n] + num[0] u[k-d] + ... + num[n] u[k-d-n]

    The coefficients are :func:`pipeline.identify.plant.zoh_delay_filter`'s (the identification's
    modified z-transform), taken once per distinct leg of the grid.

    Parameters
    ----------
    tau_s, dead_time_s : float or ndarray
        Activation time constant and dead time D >= 0, s.
    ts_s : float
        Sampling (hold) period, s.
    zeta, wn_rad_s : float or ndarray, optional
        Damping ratio and natural frequency (rad/s) of the shank's second order; both or neither.

    Returns
    -------
    num : ndarray, shape ``broadcast + (n + 1,)``
        Input weights at lags d + 1 ... d + n + 1 (they sum to ``den.sum()``: unit gain).
    den : ndarray, shape ``broadcast + (n + 1,)``
        Monic denominator in ascending powers of q^-1.
    d : ndarray of int
        Whole periods of the dead time.
    """
    if (zeta is None) != (wn_rad_s is None):
        raise ValueError("give both zeta and wn_rad_s (shank leg) or neither (first order)")
    n = 1 if zeta is None else 3
    # wn 0 marks the first-order leg (a row key without NaN, which np.unique would not merge)
    tau, dead, zeta, wn = np.broadcast_arrays(*(np.asarray(v, float) for v in (
        tau_s, dead_time_s, 0.0 if zeta is None else zeta, 0.0 if n == 1 else wn_rad_s)))
    keys = np.stack([tau.ravel(), dead.ravel(), zeta.ravel(), wn.ravel()], axis=1)
    legs, inverse = np.unique(keys, axis=0, return_inverse=True)
    num = np.empty((legs.shape[0], n + 1))
    den = np.empty((legs.shape[0], n + 1))
    whole = np.empty(legs.shape[0], np.int64)
    for i, (t, dd, z, w) in enumerate(legs):
        num[i], den[i], whole[i] = _zoh_leg(float(t), float(dd), float(ts_s), float(z), float(w))
    at = inverse.reshape(tau.shape)
    return num[at], den[at], whole[at]


def closed_loop_poles(gain, tau_s, dead_time_s, ki, kp, ts_s, zeta=None,
                      wn_rad_s=None) -> np.ndarray:
    """Poles of the discrete loop: the ZOH leg (:func:`leg_zoh`) under the incremental Tustin PI.

    With the leg ``K num(z) / (z^(d+1) den(z))`` (``num``, ``den`` of degree n in z) the
    characteristic polynomial is ``(z - 1) den(z) z^(d+1) + K num(z) (a z + c)`` with
    ``a = ki Ts/2 + kp`` and ``c = ki Ts/2 - kp`` (the set-point weight does not move the poles);
    for the first-order leg ``(z - 1)(z - phi) z^(d+1) + K (g0 z + g1)(a z + c)``.

    Parameters
    ----------
    gain, tau_s, dead_time_s : float or ndarray
        The leg: gain deg/Vpp, time constant s, dead time s (broadcast together).
    ki, kp : float
        Integral gain Vpp/(deg s) and proportional gain Vpp/deg
        (:func:`pipeline.simulate.stimulator.law_gains`).
    ts_s : float
        Control period, s.
    zeta, wn_rad_s : float or ndarray, optional
        The shank leg's damping ratio and natural frequency (rad/s); None: first order.

    Returns
    -------
    ndarray of complex, shape ``broadcast + (max d + n + 2,)``
        The d + n + 2 poles of each loop, padded with NaN where its d is below the largest.
    """
    k, tau, dead = np.broadcast_arrays(np.asarray(gain, float), np.asarray(tau_s, float),
                                       np.asarray(dead_time_s, float))
    num, den, d = leg_zoh(tau, dead, ts_s, *(() if zeta is None else (
        np.broadcast_to(zeta, k.shape), np.broadcast_to(wn_rad_s, k.shape))))
    order = den.shape[-1] - 1
    a, c = ki * ts_s / 2 + kp, ki * ts_s / 2 - kp
    width = int(d.max()) + order + 2 if d.size else order + 2
    poles = np.full(k.shape + (width,), np.nan, complex)
    # (z - 1) den(z) and num(z) (a z + c), highest power first
    lead = np.zeros(k.shape + (order + 2,))
    lead[..., :-1] += den
    lead[..., 1:] -= den
    tail = np.zeros(k.shape + (order + 2,))
    tail[..., :-1] += a * num
    tail[..., 1:] += c * num
    tail *= k[..., None]
    for dd in np.unique(d):
        at = d == dd
        n = int(dd) + order + 2
        # monic coefficients, highest power first
        coef = np.zeros((int(at.sum()), n + 1))
        coef[:, :order + 2] = lead[at]
        coef[:, -(order + 2):] += tail[at]
        comp = np.zeros((coef.shape[0], n, n))
        comp[:, 0, :] = -coef[:, 1:]
        comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
        poles[at, :n] = np.linalg.eigvals(comp)
    return poles


def slowest_decay_per_s(poles, ts_s) -> np.ndarray:
    """Decay rate of the slowest oscillating or unstable mode of a discrete loop, 1/s.

    ``min -ln|z| / Ts`` over the poles that are complex, real negative or outside the open unit
    disc (as :func:`pipeline.simulate.calibrate.loop_decay_per_s` counts the continuous ones):
    negative for an unstable loop, ``inf`` for one whose modes are all real, positive and
    stable (the slow pole beside the PI zero carries little of the response). NaN poles (the
    padding of :func:`closed_loop_poles`) are ignored.

    Parameters
    ----------
    poles : ndarray of complex, shape (..., n)
        Closed-loop poles in z.
    ts_s : float
        Sampling period, s.
    """
    z = np.asarray(poles, complex)
    mag = np.abs(z)
    counted = ((np.abs(z.imag) > OSCILLATION_IMAG_TOL) | (z.real < -OSCILLATION_IMAG_TOL)
               | (mag >= 1.0)) & np.isfinite(mag)
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = -np.log(mag) / ts_s
    return np.where(counted, rate, np.inf).min(axis=-1)


def step_response(gain, tau_s, dead_time_s, kc, tc, law: str, ts_s: float, target_deg,
                  n_rows: int, zeta=None, wn_rad_s=None) -> np.ndarray:
    """Angle of the linear leg from rest after the setpoint steps to ``target_deg`` at row 0.

    The controller is the stimulator's (:func:`pipeline.simulate.stimulator.law_increment` with
    :func:`~pipeline.simulate.stimulator.law_gains`), started as the simulator's engine starts it:
    the b = 1 laws see the setpoint step from 0 (their proportional kick), the printed I-P law
    takes ``r[-1] = r``. The output is neither clipped nor ramped (a linear leg).

    Parameters
    ----------
    gain, tau_s, dead_time_s : float or ndarray
        The leg: gain deg/Vpp, time constant s, dead time s.
    kc, tc : float or ndarray
        The source's controller settings.
    law : str
        Control law (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`).
    ts_s : float
        Control (log) period, s.
    target_deg : float or ndarray
        Setpoint step, deg.
    n_rows : int
        Rows to simulate.
    zeta, wn_rad_s : float or ndarray, optional
        The shank leg's damping ratio and natural frequency, rad/s (:func:`leg_zoh`); None:
        first order.

    Returns
    -------
    ndarray, shape (n_rows, n)
        The angle read at each row (row 0: onset), one column per broadcast element.
    """
    shank = () if zeta is None else (zeta, wn_rad_s)
    k, tau, dead, kc, tc, r, *shank = (a.ravel() for a in np.broadcast_arrays(
        *(np.asarray(v, float) for v in (gain, tau_s, dead_time_s, kc, tc, target_deg, *shank))))
    ki, kp, b = law_gains(kc, tc, law)
    num, den, d = leg_zoh(tau, dead, ts_s, *shank)
    num = k[:, None] * num
    order = den.shape[1] - 1
    n = k.size
    lead = int(d.max()) + order if n else order
    u_rows = np.zeros((n_rows + lead, n))  # u[k] at row k + lead; zeros before onset
    y_rows = np.zeros((n_rows + order - 1, n))  # y[k] at row k + order - 1; rest before onset
    cols = np.arange(n)
    x = np.zeros(n)
    y_prev = np.zeros(n)
    u = np.zeros(n)
    r_prev = r.copy() if law == "ip" else np.zeros(n)
    # an unstable loop's response grows without bound and may overflow to inf/NaN: its metrics
    # are then undefined (NaN), which trial_violations counts as a miss
    with np.errstate(over="ignore", invalid="ignore"):
        for row in range(n_rows):
            at = row + order - 1
            y_rows[at] = x
            u = u + law_increment(r, r_prev, x, y_prev, ki=ki, kp=kp, b=b, ts_s=ts_s)
            u_rows[row + lead] = u
            r_prev, y_prev = r, x
            x = num[:, 0] * u_rows[row + lead - d, cols]
            for i in range(1, order + 1):
                x = (x + num[:, i] * u_rows[row + lead - d - i, cols]
                     - den[:, i] * y_rows[at + 1 - i])
    return y_rows[order - 1:]


def overshoot_settling(angle_deg, target_deg, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """First-peak overshoot (deg) and held entry into the settling band (s) of step responses.

    The twin surrogate's definitions (:func:`pipeline.simulate.calibrate.surrogate_metrics`:
    the running maximum after the first passage until it falls FIRST_PEAK_DROP x target below
    it; the interpolated start of the first stay of SETTLED_HOLD_S in the SETTLING_BAND band,
    NaN when it never stays that long: the source's TA). A response that never reaches the
    setpoint has no first peak above it: overshoot 0.

    Parameters
    ----------
    angle_deg : ndarray, shape (n_rows, n)
        Angle from rest, one column per response, row 0 at the setpoint step.
    target_deg : float or ndarray, shape (n,)
        Setpoint, deg.
    ts_s : float
        Row period, s.
    """
    angle = np.asarray(angle_deg, float)
    n_rows, n = angle.shape
    cols = {"ts_s": np.full(n, ts_s), "n_stim": np.full(n, n_rows),
            "target_deg": np.broadcast_to(np.asarray(target_deg, float), (n,))}
    with np.errstate(over="ignore", invalid="ignore"):  # diverged (unstable) responses
        m = surrogate_metrics(angle, np.zeros_like(angle), cols)
    over = np.where(np.isfinite(m["ppm_s"]), m["overshoot_first_peak_deg"], 0.0)
    return over, m["settling_held_s"]


def trial_violations(trial: SourceTrial, overshoot_deg, settling_s, decay_per_s) -> dict:
    """Normalised misses of one source trial, per criterion (module docstring): pass <= 1.

    Parameters
    ----------
    trial : SourceTrial
        The source trial (its TA, AEM and UM).
    overshoot_deg, settling_s, decay_per_s : ndarray
        The linear loop's first-peak overshoot, held entry and slowest-mode decay
        (:func:`overshoot_settling`, :func:`slowest_decay_per_s`), same shape.

    Returns
    -------
    dict of ndarray
        ``"decay"`` and ``"settling"`` where the source gives TA, ``"overshoot"`` where it gives
        UM or a lower bound of it; ``inf`` for an unstable loop, an unsettled response or an
        undefined metric.
    """
    src = trial.source
    ta, aem, um = src["settling_held_s"], src["emd_s"], src["overshoot_first_peak_deg"]
    out = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        if np.isfinite(ta):
            out["decay"] = np.where(decay_per_s > 0, DECAY_E_FOLDS / ta / decay_per_s, np.inf)
            ref = max(ta - aem, 1e-3)
            rel = np.abs(np.log(np.maximum(settling_s, 1e-6) / ref)) / np.log(SETTLE_FACTOR)
            near = np.abs(settling_s - ref) / SETTLE_ABS_S
            out["settling"] = np.where(np.isfinite(settling_s), np.minimum(rel, near), np.inf)
    if np.isfinite(um):
        with np.errstate(invalid="ignore"):
            out["overshoot"] = (np.abs(overshoot_deg - um)
                                / (OVERSHOOT_ABS_DEG + OVERSHOOT_REL * um))
    elif trial.test in OVERSHOOT_LOWER_BOUND_DEG:
        low = OVERSHOOT_LOWER_BOUND_DEG[trial.test] - OVERSHOOT_ABS_DEG
        short = 1.0 + (low - overshoot_deg) / OVERSHOOT_ABS_DEG
        out["overshoot"] = np.where((decay_per_s <= 0) | (overshoot_deg >= low), 0.0, short)
    return {name: np.where(np.isnan(v), np.inf, v) for name, v in out.items()}


@dataclass(frozen=True)
class GainGap:
    """How far apart two trials' passing gains are on the (tau, delay) slice where they come closest.

    Attributes
    ----------
    tau_s, delay_s : float
        The slice: time constant and effective delay, s.
    low_test, low_max_deg_per_vpp : int, float
        The trial whose passing gains lie lower there, and the largest of them.
    high_test, high_min_deg_per_vpp : int, float
        The other trial, and the smallest of its passing gains there.
    log_gap : float
        ``ln(high_min / low_max)``, 0 where the two gain hulls overlap without a common point.
    zeta : float or None
        The slice's damping ratio (the shank family; None for "fopdt").
    """

    tau_s: float
    delay_s: float
    low_test: int
    low_max_deg_per_vpp: float
    high_test: int
    high_min_deg_per_vpp: float
    log_gap: float
    zeta: float | None = None


def gain_gap(tests: tuple, passes: tuple, axes) -> GainGap | None:
    """Closest approach in gain of two trials' passing grid points, over common (tau, delay[, zeta]).

    Parameters
    ----------
    tests : (int, int)
        The two test numbers.
    passes : (ndarray of bool, ndarray of bool), each of the grid's shape
        Where each trial alone passes every criterion.
    axes : tuple of ndarray
        The grid's gain (deg/Vpp), tau (s), delay (s) [and zeta] axes (:func:`parameter_grid`).

    Returns
    -------
    GainGap or None
        None when no (tau, delay[, zeta]) has passing gains for both.
    """
    gain = np.asarray(axes[0], float).reshape((-1,) + (1,) * (len(axes) - 1))
    lo = [np.where(p, gain, np.inf).min(axis=0) for p in passes]
    hi = [np.where(p, gain, -np.inf).max(axis=0) for p in passes]
    both = np.isfinite(lo[0]) & np.isfinite(lo[1])
    if not both.any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        a_below = np.log(lo[1] / hi[0])  # > 0: all of a's passing gains below all of b's
        b_below = np.log(lo[0] / hi[1])
    gap = np.where(both, np.maximum(np.maximum(a_below, b_below), 0.0), np.inf)
    at = np.unravel_index(np.argmin(gap), gap.shape)
    low, high = (0, 1) if a_below[at] >= b_below[at] else (1, 0)
    return GainGap(tau_s=float(axes[1][at[0]]), delay_s=float(axes[2][at[1]]),
                   low_test=tests[low], low_max_deg_per_vpp=float(hi[low][at]),
                   high_test=tests[high], high_min_deg_per_vpp=float(lo[high][at]),
                   log_gap=float(gap[at]),
                   zeta=float(axes[3][at[2]]) if len(axes) > 3 else None)


@dataclass(frozen=True)
class LegFeasibility:
    """Whether some linear leg on the grid meets all of one source leg's trials under one law.

    Attributes
    ----------
    leg, law, family : str
        Source leg key, control law and leg family (:data:`FAMILIES`).
    feasible : bool
        Some grid point passes every criterion of every trial.
    n_feasible, n_grid : int
        Grid points that pass, grid points in all.
    gain_range, tau_range, delay_range : tuple of float or None
        (min, max) over the passing points of the gain deg/Vpp, tau s and effective delay s;
        None when infeasible.
    zeta_range : tuple of float or None
        The same of the damping ratio at :data:`ZETA_REF_DEG` (the shank family; None for
        "fopdt" or when infeasible).
    score : float
        Min over the grid of the largest normalised miss over trials and criteria
        (feasible iff <= 1). Pruned and infeasible: a lower bound (> 1) of it.
    best : tuple of float
        (gain, tau, delay[, zeta]) where the score is attained.
    binding : tuple of int
        The two trials (test numbers) that are hardest to meet together: the pair whose joint
        score (min over the grid of the larger of their misses) is largest; one test twice when
        that trial alone scores as high (or the leg has one trial). Pruned: the last trial that
        dropped grid points, twice (for an infeasible leg, the one that dropped the last).
    binding_score : float
        That pair's joint score (pruned: the score).
    binding_gap : GainGap or None
        Where the pair's passing gains come closest (:func:`gain_gap`); None for a single trial,
        when the two never pass on a common (tau, delay), or when pruned.
    trial_gain_ranges : dict
        Test -> (min, max) gain deg/Vpp over the grid points where that trial alone passes, or
        None (pruned: over the points that reached it).
    pruned : bool
        Whether the grid was pruned trial by trial (:func:`leg_feasibility`).
    """

    leg: str
    law: str
    feasible: bool
    n_feasible: int
    n_grid: int
    gain_range: tuple | None
    tau_range: tuple | None
    delay_range: tuple | None
    score: float
    best: tuple
    binding: tuple
    binding_score: float
    binding_gap: GainGap | None
    trial_gain_ranges: dict
    family: str = "fopdt"
    zeta_range: tuple | None = None
    pruned: bool = False


def _horizon_rows(trial: SourceTrial) -> int:
    """Rows of a trial's step response: min(stimulated time - AEM, HORIZON_CAP_S) over Ts."""
    aem = trial.source["emd_s"]  # the response runs over what the source's delay left
    return round(min(trial.stim_s - (aem if aem > 0 else 0.0), HORIZON_CAP_S) / trial.ts_s)


def _trial_miss(trial: SourceTrial, law: str, family: str, points: tuple, *,
                decay_only: bool = False) -> np.ndarray:
    """Largest normalised miss of one trial at flat grid points ``(gain, tau, delay[, zeta])``.

    ``decay_only``: the decay criterion alone (the closed-loop poles, no step response), a lower
    bound of the full miss that :func:`leg_feasibility` prunes with before simulating.
    """
    gain, tau, delay = points[:3]
    ts = trial.ts_s
    dead = np.maximum(delay - ts / 2, 0.0)
    gain, *shank = trial_leg(trial, family, gain, *points[3:])
    ki, kp, _b = law_gains(trial.kc, trial.tc, law)
    decay = slowest_decay_per_s(closed_loop_poles(gain, tau, dead, ki, kp, ts, *shank), ts)
    over, settle = np.zeros(gain.size), np.zeros(gain.size)
    for start in range(0, 0 if decay_only else gain.size, _BATCH_COLUMNS):
        part = slice(start, start + _BATCH_COLUMNS)
        y = step_response(gain[part], tau[part], dead[part], trial.kc, trial.tc, law, ts,
                          trial.target_deg, _horizon_rows(trial), *(a[part] for a in shank))
        over[part], settle[part] = overshoot_settling(y, trial.target_deg, ts)
    miss = trial_violations(trial, over, settle, decay)
    if decay_only:
        miss = {"decay": miss["decay"]} if "decay" in miss else {}
    if not miss:  # a row with neither TA nor UM constrains nothing
        return np.zeros(gain.shape)
    return np.max(np.stack(list(miss.values())), axis=0)


def _pruned_misses(trials: list[SourceTrial], law: str, family: str, points: tuple) -> tuple:
    """Per-trial misses, evaluated only where every earlier evaluation passed (NaN elsewhere).

    First every trial's decay criterion (its poles: cheap), then the full criteria trial by
    trial, shortest response first; a point stays while each miss is <= 1. Returns the misses
    by test and the last test that dropped points.
    """
    alive = np.ones(points[0].shape, bool)
    miss = {t.test: np.full(alive.shape, np.nan) for t in trials}
    last = trials[0].test
    stages = [(t, True) for t in trials] + [(t, False) for t in sorted(trials, key=_horizon_rows)]
    for trial, decay_only in stages:
        if not alive.any():
            break
        m = _trial_miss(trial, law, family, tuple(a[alive] for a in points),
                        decay_only=decay_only)
        miss[trial.test][alive] = m
        if (m > 1.0).any():
            last = trial.test
        alive[alive] = m <= 1.0
    return miss, last


def _range(values: np.ndarray, mask: np.ndarray):
    return (float(values[mask].min()), float(values[mask].max())) if mask.any() else None


def leg_feasibility(trials: list[SourceTrial], law: str, grid: str = "coarse",
                    family: str = "fopdt", prune: bool | None = None) -> LegFeasibility:
    """Feasibility of one source leg (all of ``trials``, one leg's) under ``law`` on a grid.

    Parameters
    ----------
    trials : list of SourceTrial
        The leg's closed-loop trials (:func:`pipeline.simulate.calibrate.source_trials`).
    law : str
        Control law (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`).
    grid : {"coarse", "fine"}
        :data:`GRIDS` key.
    family : {"fopdt", "shank"}
        Leg family (:data:`FAMILIES`).
    prune : bool, optional
        Evaluate trial by trial and drop the grid points a trial already failed (a point needs
        every trial): feasibility, the feasible points and their ranges are exact, the score
        only when feasible, and the binding pair is replaced by the trial that dropped the last
        points. Default: True for "shank" (its grid is ~10x the first-order one), False for
        "fopdt" (every trial on the whole grid, for the binding pair and its gain gap).
    """
    if law not in CONTROL_LAWS:
        raise ValueError(f"law must be one of {CONTROL_LAWS}, got {law!r}")
    if len({t.leg for t in trials}) != 1:
        raise ValueError(f"trials must be one leg's, got legs {sorted({t.leg for t in trials})}")
    axes = parameter_grid(grid, family)
    prune = family == "shank" if prune is None else prune
    mesh = np.meshgrid(*axes, indexing="ij")
    points = tuple(m.ravel() for m in mesh)
    if prune:
        flat, last = _pruned_misses(trials, law, family, points)
    else:
        flat = {t.test: _trial_miss(t, law, family, points) for t in trials}
    miss = {test: m.reshape(mesh[0].shape) for test, m in flat.items()}
    # NaN where pruning left a trial out: the point's largest miss is then a lower bound
    worst = np.fmax.reduce(np.stack(list(miss.values())), axis=0)
    ok = worst <= 1.0
    at = np.unravel_index(np.argmin(worst), worst.shape)
    if prune:
        binding, binding_score, gap = (last, last), float(worst[at]), None
    else:
        pairs = {(a, b): float(np.maximum(miss[a], miss[b]).min())
                 for a, b in itertools.combinations_with_replacement(sorted(miss), 2)}
        # ties go to the single trial: a trial no linear leg meets alone is the finding
        binding = max(pairs, key=lambda ab: (round(pairs[ab], 9), ab[0] == ab[1]))
        binding_score = pairs[binding]
        a, b = binding
        gap = None if a == b else gain_gap(binding, (miss[a] <= 1.0, miss[b] <= 1.0), axes)
    return LegFeasibility(
        leg=trials[0].leg, law=law, feasible=bool(ok.any()), n_feasible=int(ok.sum()),
        n_grid=int(ok.size), gain_range=_range(mesh[0], ok), tau_range=_range(mesh[1], ok),
        delay_range=_range(mesh[2], ok), score=float(worst[at]),
        best=tuple(float(m[at]) for m in mesh), binding=binding, binding_score=binding_score,
        binding_gap=gap,
        trial_gain_ranges={tn: _range(mesh[0], m <= 1.0) for tn, m in miss.items()},
        family=family, zeta_range=_range(mesh[3], ok) if family == "shank" else None,
        pruned=prune)


def cohort_feasibility(laws=CONTROL_LAWS, grid: str = "coarse", legs=None,
                       family: str = "fopdt", prune: bool | None = None) -> list[LegFeasibility]:
    """Return :func:`leg_feasibility` of every souza2019 leg (or of ``legs``) under every law.

    Parameters
    ----------
    laws : sequence of str
        Control laws.
    grid : {"coarse", "fine"}
        :data:`GRIDS` key.
    legs : sequence of str, optional
        Leg keys to analyse (default: all 15).
    family : {"fopdt", "shank"}
        Leg family (:data:`FAMILIES`).
    prune : bool, optional
        :func:`leg_feasibility`'s.
    """
    by_leg = defaultdict(list)
    for t in source_trials():
        by_leg[t.leg].append(t)
    unknown = set(legs or ()) - set(by_leg)
    if unknown:
        raise ValueError(f"unknown legs {sorted(unknown)}; the source has {sorted(by_leg)}")
    chosen = sorted(legs) if legs else sorted(by_leg)
    return [leg_feasibility(by_leg[leg], law, grid, family, prune)
            for law in laws for leg in chosen]


def _fmt_range(r) -> str:
    return "none" if r is None else f"{r[0]:.3g}-{r[1]:.3g}"


def _cell(res: LegFeasibility) -> str:
    a, b = res.binding
    pair = f"t{a}" if a == b else f"t{a}+t{b}"
    bound = ">" if res.pruned and not res.feasible else " "
    return (f"{'FEAS' if res.feasible else 'no':>4} n={res.n_feasible:<4d}{bound}{res.score:5.2f} "
            f"{pair:<8}")


def _detail(r: LegFeasibility) -> str:
    """One leg's detail line: the feasible ranges, or where and why it misses."""
    if r.feasible:
        line = (f"{r.law} {r.leg}: feasible at {r.n_feasible}/{r.n_grid} points, K "
                f"{_fmt_range(r.gain_range)} deg/Vpp, tau {_fmt_range(r.tau_range)} s, "
                f"L {_fmt_range(r.delay_range)} s")
        if r.zeta_range is not None:
            crit = float(shank_modes(ZETA_REF_DEG)[1])
            line += (f", zeta {_fmt_range(r.zeta_range)} (b_nms "
                     f"{_fmt_range(tuple(z * crit for z in r.zeta_range))})")
        return line
    best = f"K {r.best[0]:.3g} tau {r.best[1]:.3g} L {r.best[2]:.3g}" + (
        f" zeta {r.best[3]:.3g}" if len(r.best) > 3 else "")
    if r.pruned:
        return (f"{r.law} {r.leg}: infeasible, score > {r.score:.2f} at {best}; the last points "
                f"dropped by t{r.binding[0]}")
    a, b = r.binding
    ks = ", ".join(f"t{t} K {_fmt_range(r.trial_gain_ranges[t])}" for t in dict.fromkeys((a, b)))
    g = r.binding_gap
    where = "" if g is None else (
        f"; closest at tau {g.tau_s:.3g} s, L {g.delay_s:.3g} s: t{g.low_test} passes "
        f"up to K {g.low_max_deg_per_vpp:.3g}, t{g.high_test} from "
        f"K {g.high_min_deg_per_vpp:.3g}")
    return (f"{r.law} {r.leg}: infeasible, score {r.score:.2f} at {best}; binding {ks} "
            f"(joint {r.binding_score:.2f}){where}")


def format_table(results: list[LegFeasibility]) -> str:
    """Render results as the CLI's per-leg x law table, counts and per-leg detail lines."""
    laws = list(dict.fromkeys(r.law for r in results))
    legs = sorted({r.leg for r in results})
    by = {(r.leg, r.law): r for r in results}
    lines = ["leg        " + " ".join(f"{law + ' (points, score, binding)':<29}" for law in laws)]
    lines += [f"{leg:10} " + " ".join(f"{_cell(by[leg, law]):<29}" for law in laws) for leg in legs]
    lines += [f"{law}: {sum(by[leg, law].feasible for leg in legs)}/{len(legs)} legs feasible"
              for law in laws]
    everywhere = [leg for leg in legs if not any(by[leg, law].feasible for law in laws)]
    lines.append(f"infeasible under every law: {', '.join(everywhere) or 'none'}")
    lines += [_detail(by[leg, law]) for law in laws for leg in legs]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Print the per-leg x law feasibility table (``python -m pipeline.simulate.feasibility``)."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate.feasibility",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--laws", nargs="+", choices=CONTROL_LAWS, default=list(CONTROL_LAWS))
    ap.add_argument("--grid", choices=sorted(GRIDS["fopdt"]), default="fine")
    ap.add_argument("--family", choices=FAMILIES, default="fopdt",
                    help="leg family: first order plus dead time, or the twin's shank")
    ap.add_argument("--legs", nargs="+", default=None, help="leg keys, e.g. V02_right (default all)")
    args = ap.parse_args(argv)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        results = cohort_feasibility(args.laws, args.grid, args.legs, args.family)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(results))
    sizes = GRIDS[args.family][args.grid]
    names = ("gains", "taus", "delays", "zetas")
    print(f"{args.family} grid {args.grid}: "
          f"{' x '.join(f'{n} {name}' for n, name in zip(sizes, names, strict=False))}"
          f"{' (pruned trial by trial)' if results and results[0].pruned else ''}; decay "
          f"{DECAY_E_FOLDS} e-folds in TA, settling within x{SETTLE_FACTOR} or {SETTLE_ABS_S} s "
          f"of TA - AEM, overshoot within {OVERSHOOT_ABS_DEG} deg + {OVERSHOOT_REL:.0%} of UM; "
          f"{time.perf_counter() - t0:.1f} s wall, {time.process_time() - c0:.1f} s CPU",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

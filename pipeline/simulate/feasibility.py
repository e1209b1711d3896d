"""Linear feasibility of the souza2019 legs: whether any first-order-plus-dead-time leg fits them.

Issue 17 calibrates one twin leg per source leg (volunteer x side) to that leg's closed-loop
trials. This module asks the prior question for each leg and each control law of
:data:`pipeline.simulate.stimulator.CONTROL_LAWS`: is there any *linear* leg

    P(s) = K e^{-D s} / (tau s + 1)        (K deg/Vpp, tau s, D s)

on a log grid of K, tau and the effective delay L (:data:`GAIN_RANGE_DEG_PER_VPP`,
:data:`TAU_RANGE_S`, :data:`DELAY_RANGE_S`) for which every one of the leg's trials, closed with
the law's incremental Tustin PI at the source's Kc, Tc and log period Ts, meets all three of

* **decay**: the discrete closed loop's slowest oscillating or unstable mode
  (:func:`slowest_decay_per_s`) decays by :data:`DECAY_E_FOLDS` e-folds within the source's
  settling time TA (where the source gives one);
* **settling**: the final entry into the settling band (:data:`SETTLING_BAND`) of the step
  response from rest lies within a factor :data:`SETTLE_FACTOR` or :data:`SETTLE_ABS_S` of
  TA - AEM (the source's settling time less its electromechanical delay: the linear leg's
  delay already holds the physiological part of the source's onset);
* **overshoot**: the first-peak overshoot (:data:`FIRST_PEAK_DROP`) lies within
  :data:`OVERSHOOT_ABS_DEG` + :data:`OVERSHOOT_REL` x UM of the source's UM (where the source
  only gives a lower bound, :data:`OVERSHOOT_LOWER_BOUND_DEG`, at least that bound less
  :data:`OVERSHOOT_ABS_DEG`, or a loop that does not decay: the source's row says "unstable").

The leg is driven through the controller's zero-order hold, discretised exactly with the
fractional dead time (:func:`fopdt_zoh`); the grid's L is the effective delay D + Ts/2 (the hold's
half period is in the ZOH, as :func:`pipeline.simulate.calibrate.loop_decay_per_s` counts it).
The loop is linear: no output clip, no start ramp, no recruitment threshold. The step response
runs over min(stimulated time - AEM, :data:`HORIZON_CAP_S`); the metrics are the twin
surrogate's (:func:`pipeline.simulate.calibrate.surrogate_metrics`).

``python -m pipeline.simulate.feasibility [--laws ...] [--grid coarse|fine]`` prints the table
(docs/simulation.md, "What no linear leg can do").
"""

from __future__ import annotations

import argparse
import functools
import itertools
import sys
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from pipeline.identify.plant import zoh_delay_filter
from pipeline.simulate.calibrate import (
    FIRST_PEAK_DROP,
    LOOP_E_FOLDS,
    SETTLING_BAND,
    SourceTrial,
    source_trials,
    surrogate_metrics,
)
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains, law_increment

__all__ = ["GAIN_RANGE_DEG_PER_VPP", "TAU_RANGE_S", "DELAY_RANGE_S", "GRIDS", "DECAY_E_FOLDS",
           "SETTLE_FACTOR", "SETTLE_ABS_S", "OVERSHOOT_ABS_DEG", "OVERSHOOT_REL",
           "OVERSHOOT_LOWER_BOUND_DEG", "HORIZON_CAP_S", "OSCILLATION_IMAG_TOL", "FIRST_PEAK_DROP",
           "SETTLING_BAND", "parameter_grid", "fopdt_zoh", "closed_loop_poles",
           "slowest_decay_per_s", "step_response", "overshoot_settling", "trial_violations",
           "GainGap", "gain_gap", "LegFeasibility", "leg_feasibility", "cohort_feasibility", "main"]

#: Grid of the leg's small-signal gain, deg/Vpp (log-spaced).
GAIN_RANGE_DEG_PER_VPP = (0.05, 20.0)
#: Grid of the activation time constant, s (log-spaced; the twin's tau_act_s bounds).
TAU_RANGE_S = (0.2, 8.0)
#: Grid of the effective delay L = D + Ts/2, s (log-spaced; the twin's physiological range).
DELAY_RANGE_S = (0.03, 0.4)
#: Grid sizes (n_gain, n_tau, n_delay) by name: "fine" is the documented analysis, "coarse" the
#: test suite's.
GRIDS = {"coarse": (14, 7, 4), "fine": (56, 22, 14)}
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


def parameter_grid(grid: str = "coarse") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the log-spaced (gain deg/Vpp, tau s, effective delay s) axes of a named grid.

    Parameters
    ----------
    grid : {"coarse", "fine"}
        Key of :data:`GRIDS`.
    """
    if grid not in GRIDS:
        raise ValueError(f"grid must be one of {sorted(GRIDS)}, got {grid!r}")
    nk, nt, nl = GRIDS[grid]
    return (np.geomspace(*GAIN_RANGE_DEG_PER_VPP, nk), np.geomspace(*TAU_RANGE_S, nt),
            np.geomspace(*DELAY_RANGE_S, nl))


def fopdt_zoh(tau_s, dead_time_s, ts_s):
    """Exact zero-order-hold discretisation of ``e^{-D s}/(tau s + 1)`` with a fractional delay.

    With ``D = d Ts + delta`` (``0 <= delta < Ts``) the input held over ``[k Ts, (k+1) Ts)`` is
    ``u[k-d-1]`` for its first ``delta`` and ``u[k-d]`` for the rest, so::

        y[k+1] = phi y[k] + g0 u[k-d] + g1 u[k-d-1]

    The coefficients are :func:`pipeline.identify.plant.zoh_delay_filter`'s (the identification's
    modified z-transform), taken once per distinct (tau, D) of the grid.

    Parameters
    ----------
    tau_s, dead_time_s : float or ndarray
        Time constant and dead time D >= 0, s (broadcast together).
    ts_s : float
        Sampling (hold) period, s.

    Returns
    -------
    phi, g0, g1 : ndarray
        Pole and the two input weights of the unit-gain plant (``g0 + g1 = 1 - phi``).
    d : ndarray of int
        Whole periods of the dead time.
    """
    tau, dead = np.broadcast_arrays(np.asarray(tau_s, float), np.asarray(dead_time_s, float))
    # the distinct (tau, D) pairs: a 1-D unique of tau + i D sorts far faster than rows of two
    pairs, inverse = np.unique((tau + 1j * dead).ravel(), return_inverse=True)
    coef = np.empty((pairs.size, 3))
    whole = np.empty(pairs.size, np.int64)
    for i, pair in enumerate(pairs):
        *coef[i], whole[i] = _zoh_first_order(float(pair.real), float(pair.imag), float(ts_s))
    at = inverse.reshape(tau.shape)
    return coef[at, 0], coef[at, 1], coef[at, 2], whole[at]


@functools.lru_cache(maxsize=4096)
def _zoh_first_order(tau_s: float, dead_time_s: float, ts_s: float) -> tuple:
    """(phi, g0, g1, d) of one first-order leg; cached: every trial meets the same grid."""
    # b holds 0 up to lag d, then g0 at lag d + 1 and g1 at lag d + 2
    b, a = zoh_delay_filter([[-1.0 / tau_s]], [1.0 / tau_s], [1.0], dead_time_s, ts_s)
    return -a[1], b[-2], b[-1], b.size - 3


def closed_loop_poles(gain, tau_s, dead_time_s, ki, kp, ts_s) -> np.ndarray:
    """Poles of the discrete loop: the ZOH leg (:func:`fopdt_zoh`) under the incremental Tustin PI.

    The characteristic polynomial is ``(z - 1)(z - phi) z^(d+1) + K (g0 z + g1)(a z + c)`` with
    ``a = ki Ts/2 + kp`` and ``c = ki Ts/2 - kp`` (the set-point weight does not move the poles).

    Parameters
    ----------
    gain, tau_s, dead_time_s : float or ndarray
        The leg: gain deg/Vpp, time constant s, dead time s (broadcast together).
    ki, kp : float
        Integral gain Vpp/(deg s) and proportional gain Vpp/deg
        (:func:`pipeline.simulate.stimulator.law_gains`).
    ts_s : float
        Control period, s.

    Returns
    -------
    ndarray of complex, shape ``broadcast + (max d + 3,)``
        The d + 3 poles of each loop, padded with NaN where its d is below the largest.
    """
    k, tau, dead = np.broadcast_arrays(np.asarray(gain, float), np.asarray(tau_s, float),
                                       np.asarray(dead_time_s, float))
    phi, g0, g1, d = fopdt_zoh(tau, dead, ts_s)
    a, c = ki * ts_s / 2 + kp, ki * ts_s / 2 - kp
    width = int(d.max()) + 3 if d.size else 3
    poles = np.full(k.shape + (width,), np.nan, complex)
    for dd in np.unique(d):
        at = d == dd
        n = int(dd) + 3
        # monic coefficients, highest power first
        coef = np.zeros((int(at.sum()), n + 1))
        coef[:, 0], coef[:, 1], coef[:, 2] = 1.0, -(1.0 + phi[at]), phi[at]
        coef[:, -3] += k[at] * g0[at] * a
        coef[:, -2] += k[at] * (g0[at] * c + g1[at] * a)
        coef[:, -1] += k[at] * g1[at] * c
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
                  n_rows: int) -> np.ndarray:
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

    Returns
    -------
    ndarray, shape (n_rows, n)
        The angle read at each row (row 0: onset), one column per broadcast element.
    """
    k, tau, dead, kc, tc, r = (a.ravel() for a in np.broadcast_arrays(
        *(np.asarray(v, float) for v in (gain, tau_s, dead_time_s, kc, tc, target_deg))))
    ki, kp, b = law_gains(kc, tc, law)
    phi, g0, g1, d = fopdt_zoh(tau, dead, ts_s)
    g0, g1 = k * g0, k * g1
    n = k.size
    lead = int(d.max()) + 1 if n else 1
    u_rows = np.zeros((n_rows + lead, n))  # u[k] at row k + lead; zeros before onset
    cols = np.arange(n)
    y_rows = np.zeros((n_rows, n))
    x = np.zeros(n)
    u = np.zeros(n)
    y_prev = np.zeros(n)
    r_prev = r.copy() if law == "ip" else np.zeros(n)
    # an unstable loop's response grows without bound and may overflow to inf/NaN: its metrics
    # are then undefined (NaN), which trial_violations counts as a miss
    with np.errstate(over="ignore", invalid="ignore"):
        for row in range(n_rows):
            y_rows[row] = x
            u = u + law_increment(r, r_prev, x, y_prev, ki=ki, kp=kp, b=b, ts_s=ts_s)
            u_rows[row + lead] = u
            r_prev, y_prev = r, x
            x = (phi * x + g0 * u_rows[row + lead - d, cols]
                 + g1 * u_rows[row + lead - d - 1, cols])
    return y_rows


def overshoot_settling(angle_deg, target_deg, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """First-peak overshoot (deg) and final entry into the settling band (s) of step responses.

    The twin surrogate's definitions (:func:`pipeline.simulate.calibrate.surrogate_metrics`:
    the running maximum after the first passage until it falls FIRST_PEAK_DROP x target below
    it; the interpolated last entry into the SETTLING_BAND band, NaN when outside at the last
    row). A response that never reaches the setpoint has no first peak above it: overshoot 0.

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
    return over, m["settling_s"]


def trial_violations(trial: SourceTrial, overshoot_deg, settling_s, decay_per_s) -> dict:
    """Normalised misses of one source trial, per criterion (module docstring): pass <= 1.

    Parameters
    ----------
    trial : SourceTrial
        The source trial (its TA, AEM and UM).
    overshoot_deg, settling_s, decay_per_s : ndarray
        The linear loop's first-peak overshoot, final entry and slowest-mode decay
        (:func:`overshoot_settling`, :func:`slowest_decay_per_s`), same shape.

    Returns
    -------
    dict of ndarray
        ``"decay"`` and ``"settling"`` where the source gives TA, ``"overshoot"`` where it gives
        UM or a lower bound of it; ``inf`` for an unstable loop, an unsettled response or an
        undefined metric.
    """
    src = trial.source
    ta, aem, um = src["settling_s"], src["emd_s"], src["overshoot_first_peak_deg"]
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
    """

    tau_s: float
    delay_s: float
    low_test: int
    low_max_deg_per_vpp: float
    high_test: int
    high_min_deg_per_vpp: float
    log_gap: float


def gain_gap(tests: tuple, passes: tuple, axes) -> GainGap | None:
    """Closest approach in gain of two trials' passing grid points, over common (tau, delay).

    Parameters
    ----------
    tests : (int, int)
        The two test numbers.
    passes : (ndarray of bool, ndarray of bool), each (n_gain, n_tau, n_delay)
        Where each trial alone passes every criterion.
    axes : (ndarray, ndarray, ndarray)
        The grid's gain (deg/Vpp), tau (s) and delay (s) axes (:func:`parameter_grid`).

    Returns
    -------
    GainGap or None
        None when no (tau, delay) has passing gains for both.
    """
    gain = np.asarray(axes[0], float)[:, None, None]
    lo = [np.where(p, gain, np.inf).min(axis=0) for p in passes]
    hi = [np.where(p, gain, -np.inf).max(axis=0) for p in passes]
    both = np.isfinite(lo[0]) & np.isfinite(lo[1])
    if not both.any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        a_below = np.log(lo[1] / hi[0])  # > 0: all of a's passing gains below all of b's
        b_below = np.log(lo[0] / hi[1])
    gap = np.where(both, np.maximum(np.maximum(a_below, b_below), 0.0), np.inf)
    it, il = np.unravel_index(np.argmin(gap), gap.shape)
    low, high = (0, 1) if a_below[it, il] >= b_below[it, il] else (1, 0)
    return GainGap(tau_s=float(axes[1][it]), delay_s=float(axes[2][il]), low_test=tests[low],
                   low_max_deg_per_vpp=float(hi[low][it, il]), high_test=tests[high],
                   high_min_deg_per_vpp=float(lo[high][it, il]), log_gap=float(gap[it, il]))


@dataclass(frozen=True)
class LegFeasibility:
    """Whether some linear leg on the grid meets all of one source leg's trials under one law.

    Attributes
    ----------
    leg, law : str
        Source leg key and control law.
    feasible : bool
        Some grid point passes every criterion of every trial.
    n_feasible, n_grid : int
        Grid points that pass, grid points in all.
    gain_range, tau_range, delay_range : tuple of float or None
        (min, max) over the passing points of the gain deg/Vpp, tau s and effective delay s;
        None when infeasible.
    score : float
        Min over the grid of the largest normalised miss over trials and criteria
        (feasible iff <= 1).
    best : tuple of float
        (gain, tau, delay) where the score is attained.
    binding : tuple of int
        The two trials (test numbers) that are hardest to meet together: the pair whose joint
        score (min over the grid of the larger of their misses) is largest; one test twice when
        that trial alone scores as high (or the leg has one trial).
    binding_score : float
        That pair's joint score.
    binding_gap : GainGap or None
        Where the pair's passing gains come closest (:func:`gain_gap`); None for a single trial,
        or when the two never pass on a common (tau, delay).
    trial_gain_ranges : dict
        Test -> (min, max) gain deg/Vpp over the grid points where that trial alone passes, or
        None.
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


def _trial_miss(trial: SourceTrial, law: str, axes) -> np.ndarray:
    """Largest normalised miss of one trial over the grid, shape (n_gain, n_tau, n_delay)."""
    gain, tau, delay = np.meshgrid(*axes, indexing="ij")
    ts = trial.ts_s
    dead = np.maximum(delay - ts / 2, 0.0)
    aem = trial.source["emd_s"]  # the response runs over what the source's delay left
    horizon = min(trial.stim_s - (aem if aem > 0 else 0.0), HORIZON_CAP_S)
    over, settle = np.empty(gain.size), np.empty(gain.size)
    flat = [a.ravel() for a in (gain, tau, dead)]
    for start in range(0, gain.size, _BATCH_COLUMNS):
        part = slice(start, start + _BATCH_COLUMNS)
        y = step_response(flat[0][part], flat[1][part], flat[2][part], trial.kc, trial.tc, law,
                          ts, trial.target_deg, round(horizon / ts))
        over[part], settle[part] = overshoot_settling(y, trial.target_deg, ts)
    ki, kp, _b = law_gains(trial.kc, trial.tc, law)
    decay = slowest_decay_per_s(closed_loop_poles(gain, tau, dead, ki, kp, ts), ts)
    miss = trial_violations(trial, over.reshape(gain.shape), settle.reshape(gain.shape), decay)
    if not miss:  # a row with neither TA nor UM constrains nothing
        return np.zeros(gain.shape)
    return np.max(np.stack(list(miss.values())), axis=0)


def _range(values: np.ndarray, mask: np.ndarray):
    return (float(values[mask].min()), float(values[mask].max())) if mask.any() else None


def leg_feasibility(trials: list[SourceTrial], law: str, grid: str = "coarse") -> LegFeasibility:
    """Feasibility of one source leg (all of ``trials``, one leg's) under ``law`` on a grid.

    Parameters
    ----------
    trials : list of SourceTrial
        The leg's closed-loop trials (:func:`pipeline.simulate.calibrate.source_trials`).
    law : str
        Control law (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`).
    grid : {"coarse", "fine"}
        :data:`GRIDS` key.
    """
    if law not in CONTROL_LAWS:
        raise ValueError(f"law must be one of {CONTROL_LAWS}, got {law!r}")
    if len({t.leg for t in trials}) != 1:
        raise ValueError(f"trials must be one leg's, got legs {sorted({t.leg for t in trials})}")
    axes = parameter_grid(grid)
    miss = {t.test: _trial_miss(t, law, axes) for t in trials}
    worst = np.max(np.stack(list(miss.values())), axis=0)
    ok = worst <= 1.0
    gain, tau, delay = np.meshgrid(*axes, indexing="ij")
    at = np.unravel_index(np.argmin(worst), worst.shape)
    pairs = {(a, b): float(np.maximum(miss[a], miss[b]).min())
             for a, b in itertools.combinations_with_replacement(sorted(miss), 2)}
    # ties go to the single trial: a trial no linear leg meets alone is the finding
    binding = max(pairs, key=lambda ab: (round(pairs[ab], 9), ab[0] == ab[1]))
    a, b = binding
    gap = None if a == b else gain_gap(binding, (miss[a] <= 1.0, miss[b] <= 1.0), axes)
    return LegFeasibility(
        leg=trials[0].leg, law=law, feasible=bool(ok.any()), n_feasible=int(ok.sum()),
        n_grid=int(ok.size), gain_range=_range(gain, ok), tau_range=_range(tau, ok),
        delay_range=_range(delay, ok), score=float(worst[at]),
        best=(float(gain[at]), float(tau[at]), float(delay[at])), binding=binding,
        binding_score=pairs[binding], binding_gap=gap,
        trial_gain_ranges={tn: _range(gain, m <= 1.0) for tn, m in miss.items()})


def cohort_feasibility(laws=CONTROL_LAWS, grid: str = "coarse", legs=None) -> list[LegFeasibility]:
    """Return :func:`leg_feasibility` of every souza2019 leg (or of ``legs``) under every law.

    Parameters
    ----------
    laws : sequence of str
        Control laws.
    grid : {"coarse", "fine"}
        :data:`GRIDS` key.
    legs : sequence of str, optional
        Leg keys to analyse (default: all 15).
    """
    by_leg = defaultdict(list)
    for t in source_trials():
        by_leg[t.leg].append(t)
    unknown = set(legs or ()) - set(by_leg)
    if unknown:
        raise ValueError(f"unknown legs {sorted(unknown)}; the source has {sorted(by_leg)}")
    chosen = sorted(legs) if legs else sorted(by_leg)
    return [leg_feasibility(by_leg[leg], law, grid) for law in laws for leg in chosen]


def _fmt_range(r) -> str:
    return "none" if r is None else f"{r[0]:.3g}-{r[1]:.3g}"


def _cell(res: LegFeasibility) -> str:
    a, b = res.binding
    pair = f"t{a}" if a == b else f"t{a}+t{b}"
    return f"{'FEAS' if res.feasible else 'no':>4} n={res.n_feasible:<4d} {res.score:5.2f} {pair:<8}"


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
    for law in laws:
        for leg in legs:
            r = by[leg, law]
            if r.feasible:
                lines.append(f"{law} {leg}: feasible at {r.n_feasible}/{r.n_grid} points, K "
                             f"{_fmt_range(r.gain_range)} deg/Vpp, tau {_fmt_range(r.tau_range)} s, "
                             f"L {_fmt_range(r.delay_range)} s")
            else:
                a, b = r.binding
                ks = ", ".join(f"t{t} K {_fmt_range(r.trial_gain_ranges[t])}"
                               for t in dict.fromkeys((a, b)))
                g = r.binding_gap
                where = "" if g is None else (
                    f"; closest at tau {g.tau_s:.3g} s, L {g.delay_s:.3g} s: t{g.low_test} passes "
                    f"up to K {g.low_max_deg_per_vpp:.3g}, t{g.high_test} from "
                    f"K {g.high_min_deg_per_vpp:.3g}")
                lines.append(f"{law} {leg}: infeasible, score {r.score:.2f} at K {r.best[0]:.3g} "
                             f"tau {r.best[1]:.3g} L {r.best[2]:.3g}; binding {ks} "
                             f"(joint {r.binding_score:.2f}){where}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Print the per-leg x law feasibility table (``python -m pipeline.simulate.feasibility``)."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate.feasibility",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--laws", nargs="+", choices=CONTROL_LAWS, default=list(CONTROL_LAWS))
    ap.add_argument("--grid", choices=sorted(GRIDS), default="fine")
    ap.add_argument("--legs", nargs="+", default=None, help="leg keys, e.g. V02_right (default all)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        results = cohort_feasibility(args.laws, args.grid, args.legs)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(results))
    nk, nt, nl = GRIDS[args.grid]
    print(f"grid {args.grid}: {nk} gains x {nt} taus x {nl} delays; decay {DECAY_E_FOLDS} e-folds "
          f"in TA, settling within x{SETTLE_FACTOR} or {SETTLE_ABS_S} s of TA - AEM, overshoot "
          f"within {OVERSHOOT_ABS_DEG} deg + {OVERSHOOT_REL:.0%} of UM; "
          f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

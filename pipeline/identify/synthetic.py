"""Synthetic sessions with a known plant, for the identification tests and benchmarks.

A session is an open-loop step then closed-loop trials under the source's I-P PI law (DOMAIN.md
section 5, ``u[k] = u[k-1] + Kc(Ts/2)(r[k] + r[k-1]) - Kc(Ts/2 + Tc) y[k] + Kc(Tc - Ts/2) y[k-1]``,
clipped to ``[0, max_vpp]``, no anti-windup), at the simulator's instrument levels: white
goniometer noise (0.15 deg) then the 10-bit ADC's quantisation (270/1024 deg). The controller sees
the measured (noisy, quantised) angle, as on the bench. Many seeds run at once: the time loop is
vectorised over the batch, so 100 sessions cost about as much as one.

Fatigue (``drift_per_min``) scales the input reaching the dynamics by ``1 + drift * tau`` with
``tau`` the session's accumulated stimulation time in minutes, the model
:func:`pipeline.identify.pooled.fit_pooled` fits with ``drift=True``.
"""

from __future__ import annotations

import numpy as np

from pipeline.constants import DEFAULT_MAX_VPP

from .plant import HammersteinPlant, Plant, RecruitmentPlant, recruitment_curve
from .pooled import Experiment

__all__ = ["NOISE_SD_DEG", "QUANT_DEG", "simulate_sessions"]

NOISE_SD_DEG = 0.15
QUANT_DEG = 270.0 / 1024


def _filters(plants, dt_s):
    lins = [p.linear if isinstance(p, HammersteinPlant) else p for p in plants]
    pairs = [lin.filter(dt_s) for lin in lins]
    nb = max(b.size for b, _ in pairs)
    na = max(a.size for _, a in pairs)
    b = np.array([np.pad(b, (0, nb - b.size)) for b, _ in pairs])
    a = np.array([np.pad(a, (0, na - a.size)) for _, a in pairs])
    return b, a


def _nonlinearity(plants):
    """Every plant's static input curve, vectorised over the batch (each plant's own kind).

    The dead zone ``max(min(u, sat) - th, 0)`` of a :class:`HammersteinPlant`,
    :func:`recruitment_curve` for a :class:`RecruitmentPlant`, the identity for a linear plant:
    the curves of their ``effective_input``.
    """
    ham = [isinstance(p, HammersteinPlant) for p in plants]
    th = np.array([p.threshold_vpp if h else 0.0 for p, h in zip(plants, ham, strict=True)])
    sat = np.array([p.saturation_vpp if h and p.saturation_vpp is not None else np.inf
                    for p, h in zip(plants, ham, strict=True)])
    smooth = np.array([isinstance(p, RecruitmentPlant) for p in plants])
    sat_smooth = np.where(smooth, sat, th + 1.0)

    def curve(u):
        dead = np.maximum(np.minimum(u, sat) - th, 0.0)
        return np.where(smooth, recruitment_curve(u, th, sat_smooth), dead)

    return curve


def _run(plants, b, a, law, n, pre, stim, clock0, rng, dt_s, drift, noise_sd, quant, max_vpp):
    """One trial for every plant: the time loop, vectorised over the batch."""
    m = len(plants)
    nl = _nonlinearity(plants)
    u_hist = np.zeros((m, b.shape[1]))
    y_hist = np.zeros((m, a.shape[1]))
    u = np.zeros((m, n))
    y = np.zeros((m, n))
    meas = np.zeros((m, n))
    clock = clock0.copy()
    noise = rng.normal(0.0, noise_sd, (m, n))
    for k in range(n):
        # y[k] from inputs up to u[k-1] (b[:, 0] == 0: strictly proper).
        yk = (b[:, 1:] * u_hist[:, :-1]).sum(axis=1) - (a[:, 1:] * y_hist[:, :-1]).sum(axis=1)
        y[:, k] = yk
        meas[:, k] = np.round((yk + noise[:, k]) / quant) * quant if quant else yk + noise[:, k]
        on = pre <= k < pre + stim
        uk = law(k, meas, on) if on else np.zeros(m)
        uk = np.clip(uk, 0.0, max_vpp)
        u[:, k] = uk
        if on:
            clock = clock + dt_s / 60.0
        eff = nl(uk) * (1.0 + drift * clock)
        u_hist = np.roll(u_hist, 1, axis=1)
        u_hist[:, 0] = eff
        y_hist = np.roll(y_hist, 1, axis=1)
        y_hist[:, 0] = yk
    return u, meas, clock


def simulate_sessions(plants: list[Plant], *, dt_s: float = 0.05, seed: int = 0,
                      ol_vpp=120.0, ol_s: float = 5.0, closed_loop: tuple = ((2.0, 1.5, 30.0),),
                      cl_s: float = 30.0, pre_s: float = 1.0, post_s: float = 2.0,
                      drift_per_min=0.0, noise_sd_deg: float = NOISE_SD_DEG,
                      quant_deg: float = QUANT_DEG, max_vpp: float = DEFAULT_MAX_VPP):
    """Simulate one session per plant: an open-loop step, then PI trials.

    Parameters
    ----------
    plants : list of Plant
        Continuous plants (first, second or third order, or a dead-zone or recruitment-curve
        Hammerstein plant on one of them), one per session.
    dt_s : float, default 0.05
        Log period, s.
    seed : int, default 0
    ol_vpp : float or array_like of shape (n_plants,), default 120.0
        Open-loop step amplitude, Vpp.
    ol_s : float, default 5.0
        Open-loop stimulation length, s.
    closed_loop : tuple of (kc, tc, target_deg), default ((2.0, 1.5, 30.0),)
        One closed-loop trial per entry (``kc``/``tc`` scalars or per-plant arrays).
    cl_s : float, default 30.0
        Closed-loop stimulation length, s.
    pre_s, post_s : float, default 1.0 and 2.0
        Rest before and after stimulation in every record, s.
    drift_per_min : float or array_like, default 0.0
        Relative gain change per minute of stimulation (fatigue, negative).
    noise_sd_deg, quant_deg : float
        Goniometer noise and ADC step, degrees (0 disables quantisation).
    max_vpp : float, default :data:`pipeline.constants.DEFAULT_MAX_VPP` (242 Vpp)
        Stimulator saturation, Vpp.

    Returns
    -------
    list of list of Experiment
        ``sessions[i]`` holds plant i's trials (``"ol"``, ``"cl1"``, ...) with the recorded
        (noisy, quantised) angle and the stimulation clock carried from trial to trial.
    """
    rng = np.random.default_rng(seed)
    m = len(plants)
    b, a = _filters(plants, dt_s)
    drift = np.broadcast_to(np.asarray(drift_per_min, dtype=float), (m,))
    pre, post = round(pre_s / dt_s), round(post_s / dt_s)
    clock = np.zeros(m)
    trials = []
    ol = np.broadcast_to(np.asarray(ol_vpp, dtype=float), (m,))
    n_ol = round(ol_s / dt_s)
    u, y, clock1 = _run(plants, b, a, lambda _k, _meas, _on: ol, pre + n_ol + post, pre, n_ol,
                        clock, rng, dt_s, drift, noise_sd_deg, quant_deg, max_vpp)
    trials.append(("ol", u, y, clock))
    clock = clock1
    for i, (kc, tc, target) in enumerate(closed_loop):
        kc = np.broadcast_to(np.asarray(kc, dtype=float), (m,))
        tc = np.broadcast_to(np.asarray(tc, dtype=float), (m,))
        n_cl = round(cl_s / dt_s)
        state = {"v": np.zeros(m)}
        h = dt_s / 2.0

        def law(k, meas, _on, kc=kc, tc=tc, target=target, state=state, h=h):
            # The target is set before stimulation starts (r[k-1] = r[k]); y[k-1] from the log.
            v = (state["v"] + kc * h * 2.0 * target - kc * (h + tc) * meas[:, k]
                 + kc * (tc - h) * meas[:, k - 1])
            state["v"] = v
            return v

        u, y, clock1 = _run(plants, b, a, law, pre + n_cl + post, pre, n_cl, clock, rng, dt_s,
                            drift, noise_sd_deg, quant_deg, max_vpp)
        trials.append((f"cl{i + 1}", u, y, clock))
        clock = clock1
    return [[Experiment(u[j], y[j], dt_s, label=name, stim_before_s=float(c[j] * 60.0))
             for name, u, y, c in trials] for j in range(m)]

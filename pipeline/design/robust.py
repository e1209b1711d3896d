"""A PI recommendation that accounts for the plant's uncertainty (DOMAIN.md section 6).

The session plant is known only to its standard errors, and the leg drifts between trials. So
every candidate of the tuning table is replayed (:func:`pipeline.replay.replay_batch`, all
candidates x draws at once) on plants drawn from

* the session plant's covariance (``plant.sample``), each draw then
* moved by the spread of the per-trial fits: the gain scaled by one trial's gain over the
  trials' mean and the delay shifted by that trial's delay minus the mean (a trial drawn at
  random per plant draw),

and the recommendation is the fastest setting (smallest median first passage of
``(1 - settling_band) * target``) whose overshoot at the ``quantile`` (90 %) of the draws stays
within the bound and which reaches the passage level in at least that share of the draws. Every
candidate, and each recorded setting of the session, carries the predicted 5-95 % bands of first
passage and overshoot.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.constants import DEFAULT_MAX_VPP
from pipeline.controllers import PiController
from pipeline.replay import PlantBatch, replay_batch

__all__ = ["RobustCandidate", "RobustRecommendation", "plant_draws", "plant_spread",
           "passage_and_overshoot", "recommend_pi_robust"]

BAND_QUANTILES = (0.05, 0.95)


def plant_draws(plant, rng: np.random.Generator, n: int, *, trial_fits=()) -> list:
    """``n`` plants from ``plant``'s covariance, moved by the spread of the per-trial fits.

    Parameters
    ----------
    plant : FirstOrderPlant or SecondOrderPlant
        The session plant, with ``cov`` (:mod:`pipeline.identify.plant`).
    rng : numpy.random.Generator
    n : int
        Number of draws (at least 200 for the recommendation).
    trial_fits : sequence of (kp_deg_per_v, delay_s)
        Per-trial gain and delay (e.g. each closed-loop trial's own first-order fit); with two
        or more, each draw takes one trial's relative gain and delay offset at random.

    Returns
    -------
    list of Plant
    """
    return plant_spread(plant.sample(rng, n), rng, trial_fits)


def plant_spread(draws, rng: np.random.Generator, trial_fits=()) -> list:
    """Move each draw by one trial's relative gain and delay offset, picked at random.

    Parameters
    ----------
    draws : list of Plant
        Plants with ``kp_deg_per_v`` and ``delay_s`` (first, second or third order).
    rng : numpy.random.Generator
    trial_fits : sequence of (kp_deg_per_v, delay_s)
        Per-trial gain and delay; with fewer than two valid ones the draws are returned as
        they are.

    Returns
    -------
    list of Plant
    """
    fits = [(float(k), float(d)) for k, d in trial_fits
            if k is not None and d is not None and np.isfinite(k) and k > 0 and np.isfinite(d)]
    if len(fits) < 2:
        return list(draws)
    kp = np.array([k for k, _ in fits])
    delay = np.array([d for _, d in fits])
    pick = rng.integers(0, len(fits), len(draws))
    out = []
    for p, i in zip(draws, pick, strict=True):
        out.append(replace(p, kp_deg_per_v=p.kp_deg_per_v * kp[i] / kp.mean(),
                           delay_s=max(p.delay_s + delay[i] - delay.mean(), 0.0)))
    return out


def passage_and_overshoot(t_s, angle_deg, target_deg: float, band: float):
    """First passage of ``(1 - band) * target`` and overshoot, along the last axis.

    The passage is interpolated between the bracketing samples (NaN where it never happens);
    the overshoot is ``max(angle) - target`` after the angle reaches the target, 0 where it never
    does (the convention of :func:`pipeline.design.recommend.recommend_pi`).
    """
    y = np.asarray(angle_deg, float)
    t = np.asarray(t_s, float)
    level = (1.0 - band) * target_deg
    above = np.nan_to_num(y, nan=-np.inf) >= level
    k = np.argmax(above, axis=-1)
    hit = np.take_along_axis(above, k[..., None], -1)[..., 0]
    y1 = np.take_along_axis(y, k[..., None], -1)[..., 0]
    y0 = np.take_along_axis(y, np.maximum(k - 1, 0)[..., None], -1)[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where((k > 0) & (y1 != y0), (level - y0) / (y1 - y0), 0.0)
    dt = t[1] - t[0] if t.size > 1 else 0.0
    passage = np.where(hit, t[k] - (1.0 - np.clip(frac, 0.0, 1.0)) * dt * (k > 0), np.nan)
    peak = np.nanmax(np.where(np.isfinite(y), y, -np.inf), axis=-1)
    overshoot = np.where(peak >= target_deg, peak - target_deg, 0.0)
    overshoot = np.where(np.all(np.isfinite(y), axis=-1), overshoot, np.inf)  # diverged
    return passage, overshoot


@dataclass(frozen=True)
class RobustCandidate:
    """One setting replayed on every draw: bands of its predicted first passage and overshoot.

    ``passage_s`` and ``overshoot_deg`` hold the 5 %, 50 % and 95 % quantiles over the draws
    (passage over the draws that reach the level; ``reached`` is their share);
    ``overshoot_q_deg`` is the overshoot at the criterion's quantile.
    """

    kc: float
    tc: float
    pm_deg: float | None
    wc_tp: float | None
    passage_s: tuple
    overshoot_deg: tuple
    overshoot_q_deg: float
    reached: float
    eligible: bool

    def to_dict(self) -> dict:
        """Return the candidate as a dict."""
        return {"kc": self.kc, "tc": self.tc, "pm_deg": self.pm_deg, "wc_tp": self.wc_tp,
                "passage_s": _q(self.passage_s), "overshoot_deg": _q(self.overshoot_deg),
                "overshoot_q_deg": _f(self.overshoot_q_deg), "reached": self.reached,
                "eligible": self.eligible}


def _f(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _q(bands) -> dict:
    return {"p5": _f(bands[0]), "p50": _f(bands[1]), "p95": _f(bands[2])}


@dataclass(frozen=True)
class RobustRecommendation:
    """Result of :func:`recommend_pi_robust`.

    Attributes
    ----------
    kc, tc : float or None
        The setting chosen (None with ``reason`` when no candidate qualifies).
    chosen : RobustCandidate or None
    candidates : tuple of RobustCandidate
    recorded : dict
        ``{label: RobustCandidate}`` for the session's recorded settings.
    criterion : str
    n_draws : int
    reason : str or None
    params : dict
    """

    kc: float | None
    tc: float | None
    chosen: RobustCandidate | None
    candidates: tuple
    recorded: dict
    criterion: str
    n_draws: int
    reason: str | None = None
    params: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return the ``robust`` object of the session's ``recommended``."""
        return {"kc": self.kc, "tc": self.tc, "criterion": self.criterion,
                "n_draws": self.n_draws, "reason": self.reason,
                "chosen": None if self.chosen is None else self.chosen.to_dict(),
                "recorded": {k: v.to_dict() for k, v in self.recorded.items()},
                "candidates": [c.to_dict() for c in self.candidates], "params": dict(self.params)}


def _evaluate(batch, kc, tc, labels, ref, kw, target, band, quantile, bound):
    res = replay_batch(batch, PiController(np.asarray(kc)[:, None], np.asarray(tc)[:, None],
                                           kw.pop("pi_form", None)), ref, **kw)
    passage, over = passage_and_overshoot(res.t_s, res.angle_deg, target, band)
    out = []
    for i, (pm, x) in enumerate(labels):
        reached = float(np.mean(np.isfinite(passage[i])))
        pq = (np.quantile(passage[i][np.isfinite(passage[i])], (*BAND_QUANTILES[:1], 0.5,
                                                                 BAND_QUANTILES[1]))
              if reached > 0 else (np.nan,) * 3)
        oq = np.quantile(over[i], (BAND_QUANTILES[0], 0.5, BAND_QUANTILES[1]))
        o_q = float(np.quantile(over[i], quantile))
        out.append(RobustCandidate(kc=float(kc[i]), tc=float(tc[i]), pm_deg=pm, wc_tp=x,
                                   passage_s=tuple(map(float, pq)),
                                   overshoot_deg=tuple(map(float, oq)), overshoot_q_deg=o_q,
                                   reached=reached,
                                   eligible=bool(o_q <= bound and reached >= quantile)))
    return out


def recommend_pi_robust(draws, design, *, dt_s: float, target_deg: float, duration_s: float,
                        max_vpp: float = DEFAULT_MAX_VPP, overshoot_max_deg: float = 2.0,
                        quantile: float = 0.9, settling_band: float = 0.05, recorded=None,
                        **replay_kwargs) -> RobustRecommendation:
    """Replay every table row on every plant draw and recommend robustly (module docstring).

    Parameters
    ----------
    draws : sequence of Plant
        Plant draws (:func:`plant_draws`), each with ``to_tf(dt_s)``.
    design : PiDesign
        The tuning table.
    dt_s, target_deg, duration_s, max_vpp : float
        Log period (s), setpoint (degrees above rest), stimulation time (s), output limit (Vpp).
    overshoot_max_deg : float, default 2.0
        Overshoot bound, degrees.
    quantile : float, default 0.9
        Share of the draws that must meet the bound (and reach the passage level).
    settling_band : float, default 0.05
        The passage level is ``(1 - settling_band) * target``.
    recorded : dict, optional
        ``{label: (kc, tc)}`` or ``{label: (kc, tc, form)}``: the session's recorded settings,
        for their bands, each replayed in its own PI form (the manifest's; default ``pi_form``).
    **replay_kwargs
        ``anti_windup``, ``pi_form`` (the table's law, and the recorded settings' without a form)
        for :func:`pipeline.replay.replay_batch`.

    Returns
    -------
    RobustRecommendation
    """
    if not 0 < quantile < 1:
        raise ValueError(f"quantile must be within (0, 1), got {quantile!r}")
    draws = list(draws)
    batch = PlantBatch([p.to_tf(dt_s) for p in draws], dt_s)
    n = int(round(duration_s / dt_s))
    ref = np.full(n, float(target_deg))
    kw = {"dt_s": dt_s, "max_vpp": max_vpp, **replay_kwargs}
    args = (ref, target_deg, settling_band, quantile, overshoot_max_deg)
    rows = design.rows
    cands = _evaluate(batch, [r.kc for r in rows], [r.tc for r in rows],
                      [(r.pm_deg, r.wc_tp) for r in rows], ref, dict(kw), *args[1:]) \
        if rows else []
    rec = {}
    by_form = {}
    for label, setting in (recorded or {}).items():
        form = setting[2] if len(setting) > 2 and setting[2] else kw.get("pi_form")
        by_form.setdefault(form, []).append(label)
    for form, labels in by_form.items():  # one batch per form: a batch runs one law
        got = _evaluate(batch, [recorded[k][0] for k in labels], [recorded[k][1] for k in labels],
                        [(None, None)] * len(labels), ref, dict(kw, pi_form=form), *args[1:])
        rec.update(zip(labels, got, strict=True))
    rec = {k: rec[k] for k in (recorded or {})}
    criterion = (f"fastest median first passage of {100 * (1 - settling_band):g} % of the target "
                 f"among settings whose overshoot at the {100 * quantile:g}th percentile of "
                 f"{len(draws)} plant draws is <= {overshoot_max_deg:g} deg and that reach it in "
                 f">= {100 * quantile:g} % of them; ties: smaller overshoot, then smaller Kc")
    params = {"quantile": quantile, "overshoot_max_deg": overshoot_max_deg,
              "settling_band": settling_band, "band_quantiles": list(BAND_QUANTILES),
              "duration_s": duration_s, "target_deg": target_deg, "dt_s": dt_s}
    pool = [c for c in cands if c.eligible]
    if not pool:
        why = design.empty_reason or ("no setting meets the overshoot bound at the "
                                      f"{100 * quantile:g}th percentile of the draws")
        return RobustRecommendation(None, None, None, tuple(cands), rec, criterion, len(draws),
                                    reason=why, params=params)
    best = min(pool, key=lambda c: (c.passage_s[1], c.overshoot_q_deg, c.kc))
    return RobustRecommendation(best.kc, best.tc, best, tuple(cands), rec, criterion,
                                len(draws), params=params)

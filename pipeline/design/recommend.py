"""Recommending a PI setting: every tuning-table row replayed on the session plant, one chosen.

:func:`recommend_pi` replays all rows at once (:func:`pipeline.replay.replay_batch`) and applies
the stated criterion: the fastest first passage of ``(1 - settling_band) * target`` among rows
whose overshoot stays within the bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from pipeline.analysis.metrics import response_metrics
from pipeline.constants import DEFAULT_MAX_VPP
from pipeline.controllers import PiController
from pipeline.design.pi import design_pi
from pipeline.replay import is_lti, replay, replay_batch

__all__ = ["PiCandidate", "PiRecommendation", "recommend_pi", "METRIC_NAMES"]

METRIC_NAMES = ("band_entry_s", "ppm_s", "overshoot_deg", "settling_s", "rise_time_s",
                "steady_error_deg")


@dataclass(frozen=True)
class PiCandidate:
    """One tuning-table row replayed against the plant, with its predicted metrics.

    ``band_entry_s`` (``settling_first_entry_s``: first entry into the settling band, i.e. the
    first passage of ``(1 - settling_band) * target`` for a response rising from rest), ``ppm_s``,
    ``overshoot_deg``, ``settling_s``, ``rise_time_s`` and ``steady_error_deg`` come from
    :func:`pipeline.analysis.metrics.response_metrics` on the replayed trajectory (None with the
    reason in ``reasons`` when not measurable); ``eligible`` says whether the row meets the bound.
    ``pm_deg``/``wc_tp`` are the table's grid coordinates; ``pm_check_deg``, ``gm_db`` and
    ``wc_check`` the margins of the loop on the plant with its delay.
    """

    pm_deg: float
    wc_tp: float
    kc: float
    tc: float
    kc_capped: bool
    pm_check_deg: float
    gm_db: float
    wc_check: float
    band_entry_s: float | None
    ppm_s: float | None
    overshoot_deg: float | None
    settling_s: float | None
    rise_time_s: float | None
    steady_error_deg: float | None
    saturated_fraction: float
    eligible: bool
    reasons: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return the candidate as a dict."""
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class PiRecommendation:
    """Result of :func:`recommend_pi`.

    Attributes
    ----------
    kc, tc : float or None
        Chosen setting (None when no row meets the criterion; see ``reason``).
    pm_deg : float or None
        Phase margin of the chosen loop on the plant with its delay, degrees.
    gm_db : float or None
        Its gain margin, dB.
    wc_rad_s : float or None
        Its gain crossover, rad/s.
    pm_requested_deg, wc_tp : float or None
        Tuning-table coordinates of the chosen row (the margin requested, on the design's basis).
    criterion : str
        The rule applied, with its bound.
    predicted : dict
        The chosen row's predicted ``band_entry_s``, ``ppm_s``, ``overshoot_deg``, ``settling_s``,
        ``rise_time_s``, ``steady_error_deg`` (empty when nothing is chosen).
    candidates : tuple of PiCandidate
        Every row, in table order.
    reason : str or None
        Why nothing was chosen.
    params : dict
    """

    kc: float | None
    tc: float | None
    pm_deg: float | None
    wc_tp: float | None
    criterion: str
    predicted: dict
    candidates: tuple[PiCandidate, ...]
    reason: str | None = None
    params: dict = field(default_factory=dict)
    gm_db: float | None = None
    wc_rad_s: float | None = None
    pm_requested_deg: float | None = None

    def __post_init__(self):
        if (self.kc is None) != (self.tc is None) or ((self.kc is None) == (self.reason is None)):
            raise ValueError("PiRecommendation needs kc and tc together, or a reason for neither")

    def to_dict(self) -> dict:
        """Return the ``recommended`` object of analysis.json, with every candidate."""
        return {"kc": self.kc, "tc": self.tc, "pm_deg": self.pm_deg, "gm_db": self.gm_db,
                "wc_rad_s": self.wc_rad_s, "pm_requested_deg": self.pm_requested_deg,
                "wc_tp": self.wc_tp, "margins": "on the session plant with its delay",
                "margin_reasons": ({"gm_db": "infinite: the loop's phase never reaches -180 deg"}
                                   if self.gm_db == float("inf") else {}),
                "criterion": self.criterion, "predicted": dict(self.predicted),
                "reason": self.reason, "candidates": [c.to_dict() for c in self.candidates]}


def _replay_rows(plant, rows, pi_form, ref, dt_s, max_vpp, replay_kwargs):
    """Every row replayed one at a time on a stepping plant, as a batch result of shape (R, 1)."""
    outs = [replay(plant, PiController(r.kc, r.tc, pi_form), ref, dt_s=dt_s, max_vpp=max_vpp,
                   **replay_kwargs) for r in rows]
    def stack(name):
        return np.stack([getattr(o, name) for o in outs])[:, None, :]
    return SimpleNamespace(
        t_s=outs[0].t_s, angle_deg=stack("angle_deg"), command=stack("command_vpp"),
        saturated=stack("saturated"), success=np.array([[o.success] for o in outs]),
        diverged_s=np.array([[np.nan if o.success else float(o.t_s[np.argmax(
            ~np.isfinite(o.angle_deg))])] for o in outs]))


def recommend_pi(plant, *, dt_s: float, target_deg: float, duration_s: float,
                 kp: float | None = None, tp: float | None = None, design=None,
                 max_vpp: float = DEFAULT_MAX_VPP, overshoot_max_deg: float = 2.0,
                 pre_stim_s: float = 1.0, metrics_kwargs: dict | None = None,
                 **replay_kwargs) -> PiRecommendation:
    """Replay every row of a PI tuning table against ``plant`` and pick one.

    Criterion: the fastest first passage of ``(1 - settling_band) * target`` (smallest
    ``band_entry_s``; a noise-free well-damped response approaches the target itself only
    asymptotically, so its ``ppm_s`` is undefined) among rows with ``overshoot_deg <=
    overshoot_max_deg`` (a row that never reaches the target has no overshoot); ties go to the
    smaller overshoot, then the smaller Kc.  The replay starts at rest with a step setpoint ``target_deg`` at t = 0 (the
    stimulation onset) held for ``duration_s``; ``pre_stim_s`` of the rest angle is prepended so
    the metrics' baseline window sees the leg at rest, as in a recorded trial.

    Parameters
    ----------
    plant : control.TransferFunction or control.StateSpace, or a stepping plant
        Discrete LTI plants replay every row in one batch; an object with ``reset()`` and
        ``step(u_vpp)`` (e.g. a Hammerstein plant's ``stepper(dt_s)``, its threshold included)
        replays them one at a time.
        Discrete plant, as for :func:`pipeline.replay.replay`.
    dt_s : float
        Log period, s.
    target_deg : float
        Setpoint, degrees above rest, > 0.
    duration_s : float
        Stimulation time, s.
    kp, tp : float, optional
        First-order plant (deg/Vpp, s) for ``design_pi(kp, tp)`` when ``design`` is None.
    design : PiDesign, optional
        Table to replay (default: ``design_pi(kp, tp)`` with its defaults).
    max_vpp : float, default :data:`pipeline.constants.DEFAULT_MAX_VPP` (242 Vpp)
    overshoot_max_deg : float, default 2.0
        Overshoot bound of the criterion, degrees.
    pre_stim_s : float, default 1.0
        Rest before onset given to the metrics, s.
    metrics_kwargs : dict, optional
        Extra keywords for ``response_metrics`` (thresholds; ``settling_band``, default 0.05, also
        sets the passage level of the criterion).
    **replay_kwargs
        ``anti_windup``, ``ramp_vpp_per_s``, ``ramp_s``, ``antagonist_ratio``, ``input_delay_s``,
        ``y0_deg``, ``pi_form`` for :func:`replay`.

    Returns
    -------
    PiRecommendation
    """
    if design is None:
        if kp is None or tp is None:
            raise ValueError("recommend_pi needs design= or both kp= and tp=")
        design = design_pi(kp, tp)
    if not (np.isfinite(target_deg) and target_deg > 0):
        raise ValueError(f"target_deg must be > 0 degrees, got {target_deg!r}")
    if not (np.isfinite(duration_s) and duration_s > dt_s):
        raise ValueError(f"duration_s must exceed dt_s = {dt_s} s, got {duration_s!r}")
    if not (np.isfinite(overshoot_max_deg) and overshoot_max_deg >= 0):
        raise ValueError(f"overshoot_max_deg must be >= 0 degrees, got {overshoot_max_deg!r}")
    n = int(round(duration_s / dt_s))
    n_pre = max(int(round(pre_stim_s / dt_s)), 3)
    y0 = float(replay_kwargs.get("y0_deg", 0.0))
    t_pre = -dt_s * np.arange(n_pre, 0, -1)
    metrics_kwargs = dict(metrics_kwargs or {})
    band = float(metrics_kwargs.get("settling_band", 0.05))
    criterion = (f"fastest first passage of {100 * (1 - band):g} % of the target (min "
                 f"band_entry_s) among rows with overshoot_deg <= {overshoot_max_deg:g} deg "
                 "(no overshoot if the target is never reached); ties: smaller overshoot, then "
                 "smaller Kc")
    names = METRIC_NAMES
    replay_kwargs = dict(replay_kwargs)
    pi_form = replay_kwargs.pop("pi_form", "ip")
    rows = design.rows
    law = PiController(np.array([r.kc for r in rows])[:, None],
                       np.array([r.tc for r in rows])[:, None], pi_form) if rows else None
    ref = np.full(n, y0 + float(target_deg))
    res = None if not rows else (
        replay_batch([plant], law, ref, dt_s=dt_s, max_vpp=max_vpp, **replay_kwargs)
        if is_lti(plant) else _replay_rows(plant, rows, pi_form, ref, dt_s, max_vpp,
                                            replay_kwargs))
    candidates = []
    for i, row in enumerate(rows):
        reasons = {}
        if res.success[i, 0]:
            angle = np.concatenate([np.full(n_pre, y0), res.angle_deg[i, 0]])
            # a replay is noise-free: the metrics use the angle itself as the smoothed angle
            m = response_metrics(np.concatenate([t_pre, res.t_s]), angle,
                                 np.concatenate([np.zeros(n_pre), res.command[i, 0]]),
                                 target_deg, 0.0, n * dt_s,
                                 **{"smoothed_deg": angle, **metrics_kwargs})
            values = {k: getattr(m, "settling_first_entry_s" if k == "band_entry_s" else k)
                      for k in names}
            reasons.update(m.reasons)
        else:
            values = dict.fromkeys(names)
            reasons["replay"] = (f"the angle diverged (non-finite) at t = "
                                 f"{res.diverged_s[i, 0]:.6g} s")
        overshoot = 0.0 if values["ppm_s"] is None else values["overshoot_deg"]
        eligible = (values["band_entry_s"] is not None and overshoot is not None
                    and overshoot <= overshoot_max_deg)
        candidates.append(PiCandidate(pm_deg=row.pm_deg, wc_tp=row.wc_tp, kc=row.kc, tc=row.tc,
                                      kc_capped=row.kc_capped, pm_check_deg=row.pm_check_deg,
                                      gm_db=row.gm_db, wc_check=row.wc_check,
                                      saturated_fraction=float(
                                          np.mean(res.saturated[i, 0])), eligible=eligible,
                                      reasons=reasons, **values))
    params = {"dt_s": dt_s, "target_deg": float(target_deg), "duration_s": float(duration_s),
              "max_vpp": float(max_vpp), "overshoot_max_deg": float(overshoot_max_deg),
              "pre_stim_s": n_pre * dt_s, "metrics_kwargs": metrics_kwargs,
              "replay": {**replay_kwargs, "pi_form": pi_form}, "design": dict(design.params)}
    pool = [c for c in candidates if c.eligible]
    if not pool:
        # an empty table is a design outcome, not a replay one: say which
        why = design.empty_reason or (f"no row reaches {target_deg:g} deg with overshoot <= "
                                      f"{overshoot_max_deg:g} deg within {duration_s:g} s")
        return PiRecommendation(kc=None, tc=None, pm_deg=None, wc_tp=None, criterion=criterion,
                                predicted={}, candidates=tuple(candidates), params=params,
                                reason=why)
    best = min(pool, key=lambda c: (c.band_entry_s, c.overshoot_deg or 0.0, c.kc))
    predicted = {k: getattr(best, k) for k in names}
    return PiRecommendation(kc=best.kc, tc=best.tc, pm_deg=best.pm_check_deg, wc_tp=best.wc_tp,
                            criterion=criterion, predicted=predicted,
                            candidates=tuple(candidates), params=params, gm_db=best.gm_db,
                            wc_rad_s=best.wc_check, pm_requested_deg=best.pm_deg)



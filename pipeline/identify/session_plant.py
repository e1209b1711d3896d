"""The session plant: a model class chosen by held-back trials, and the gain drift through the session.

**Class choice** (DOMAIN.md section 3). Every candidate class (first order, second order, third
order, ARX, Hammerstein) is scored by leave-one-trial-out cross-validation: fitted on the session's other
trials together (:func:`pipeline.identify.pooled.fit_pooled`, each trial from its own initial
conditions), then *simulated* from rest on the held-back trial; its score is the mean simulation
fit percent over the held-back trials. The simplest class within ``margin_pct`` fit points of the
best wins, in the order first order < second order < third order < ARX < Hammerstein: so the
Hammerstein model is chosen only when it beats every linear model on held-back trials by more
than the margin. The Hammerstein candidate's linear part is whichever of first, second or third
order scored best. The chosen class is then refitted on every trial: that is the session plant design and
replay use. A session with one trial has nothing to hold back: first order, with the reason.

**Does the session plant represent each trial?** One plant cannot stand for a session whose
trials run legs several times apart in gain and delay, and a replay or design on it may say
little of such a trial. Each trial's verdict is the chosen class's held-back fit of that trial (the
class fitted on the other trials, simulated from rest on it: the ``by_trial`` entry of its
table row) against ``represent_min_fit_pct``: below it the session plant does not represent the
trial. The held-back fit, not the fit of the session plant itself, because the session plant has
seen the trial and fits an odd trial better than it predicts it. The replay's r is not the
criterion: it is what the verdict is meant to predict. Measured on the souza2019 twins
(docs/identification.md): a represented trial replays at r >= 0.95 in 70 of 71, but about half
the flagged trials replay well too, so a flag asks for a look rather than condemning the replay.
A session with one trial has nothing held back: no verdict, with the reason.

Inside a fold the ARX orders are chosen on the training trials' simulation fit (the held-back
trial is never seen), the delay by the scan of :mod:`pipeline.identify.delay_arx`.

**Drift.** The session's class is refitted with a gain trend per minute of stimulation
(``drift=True``; an ARX keeps its coefficients and only the trend is fitted), whose SE gives a 95 %
interval (``1.96 SE``, asymptotic normal). The clock (``clock=``) is each trial's own stimulation
time (``"trial"``, the default: the muscle fatigues during a trial and recovers in the rest
between trials, as the simulator's leg does with a recovery time constant of ~10 min against
~20 min rests) or the session's accumulated stimulation time (``"session"``: a net decline
through the session, recovery not modelled). Each trial's own gain and delay (a continuous
plant: first order refitted when ARX was chosen), the other parameters held at the session
plant's, show the drift through the session trial by trial.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import optimize

from pipeline.params import IdentifyParams

from .arx import _ONE_BLAS_THREAD
from .delay_arx import ArxDelaySelection, _ls, arx_design, select_arx_delay_first
from .lsq import least_squares
from .plant import ArxPlant, HammersteinPlant, Plant
from .pooled import (
    PlantFit,
    as_experiments,
    covariance,
    fit_pooled,
    jacobian,
    simulate_experiments,
)
from .validation import fit_percent

__all__ = ["CLASSES", "REPRESENT_MIN_FIT_PCT", "DriftResult", "SessionIdentification",
           "SessionPlant", "fit_drift", "identify_session", "select_session_plant"]

#: Candidate classes, simplest first (the order ties are broken in).
CLASSES = ("first_order", "second_order", "third_order", "arx", "hammerstein", "recruitment")
#: The continuous linear classes, simplest first (a Hammerstein candidate's linear part).
_LINEAR = ("first_order", "second_order", "third_order")
Z95 = 1.959963984540054
#: Default of ``represent_min_fit_pct``, the parameter's own (``[identify]
#: represent_min_fit_pct``, where its docstring says how it was chosen).
REPRESENT_MIN_FIT_PCT = IdentifyParams.represent_min_fit_pct
#: Why a session with one trial has no verdict.
_SINGLE_TRIAL = "a single trial: nothing held back to judge the session plant by"
#: Why a trial outside ``judged`` (an open-loop test, in ``fes run``) has no verdict.
_NOT_JUDGED = ("not judged: the threshold was chosen on closed-loop trials, the ones replayed; "
               "an open-loop test is predicted from closed-loop trials alone")


@dataclass(frozen=True)
class SessionPlant:
    """The chosen class, its fit on every trial, and the cross-validation table.

    Attributes
    ----------
    model : str
        The chosen class (one of :data:`CLASSES`).
    plant : Plant or None
        The session plant (parameters, covariance, SEs), fitted on every trial.
    fit : PlantFit or ArxDelaySelection or None
        The final fit's result object.
    table : tuple of dict
        One row per candidate class: ``model``, ``cv_fit_pct`` (mean held-back simulation fit),
        ``by_trial`` (held-back fit per trial), ``reason`` (why it has no score, or None).
    hammerstein_linear : str or None
        Linear part of the Hammerstein candidate.
    reasons : dict
    warnings : tuple of str
    params : dict
    representation : tuple of dict
        One row per trial, in session order: ``trial``, ``heldout_fit_pct`` (the chosen class's
        held-back simulation fit of the trial, %), ``represents`` (``heldout_fit_pct >=
        params["represent_min_fit_pct"]``), and ``reasons`` (why either is None: a single
        trial has nothing held back).
    """

    model: str
    plant: Plant | None
    fit: PlantFit | ArxDelaySelection | None
    table: tuple
    hammerstein_linear: str | None = None
    reasons: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    params: dict = field(default_factory=dict)
    representation: tuple = ()

    @property
    def not_represented(self) -> tuple[str, ...]:
        """Labels of the trials the session plant does not represent, in session order."""
        return tuple(r["trial"] for r in self.representation if r["represents"] is False)

    def represents(self, label: str) -> bool | None:
        """Return whether the session plant represents trial ``label`` (None: no verdict)."""
        rows = {r["trial"]: r for r in self.representation}
        if label not in rows:
            raise KeyError(f"no trial {label!r} in the session plant's fit; known: "
                           f"{', '.join(rows)}")
        return rows[label]["represents"]

    def to_dict(self) -> dict:
        """Plain-JSON form (the ``session_plant`` object of ``analysis.json``)."""
        return {"model": self.model,
                "plant": None if self.plant is None else self.plant.to_dict(),
                "fit": None if self.fit is None else _fit_summary(self.fit),
                "selection": f"leave-one-trial-out simulation fit; simplest class within "
                             f"{self.params.get('margin_pct')} points of the best",
                "table": [dict(r) for r in self.table],
                "hammerstein_linear": self.hammerstein_linear, "reasons": dict(self.reasons),
                "warnings": list(self.warnings),
                "representation": {
                    "min_fit_pct": self.params.get("represent_min_fit_pct"),
                    "criterion": "the chosen class's held-back simulation fit of the trial "
                                 "(fitted on the other trials) >= min_fit_pct; trials not "
                                 "judged (fes run: open-loop tests) have no verdict",
                    "by_trial": [{**r, "reasons": dict(r["reasons"])}
                                 for r in self.representation],
                    "not_represented": list(self.not_represented)}}


def _fit_summary(fit) -> dict:
    if isinstance(fit, ArxDelaySelection):
        return {"fit_pct": fit.fit_pct, "fit_pred_pct_one_step": fit.fit_pred_pct,
                "nk": fit.nk, "arx_delay_s": fit.arx_delay_s, "warnings": list(fit.warnings)}
    return {"fit_pct": fit.fit_pct, "fit_pct_by_trial": dict(fit.fit_pct_by_experiment),
            "sigma_deg": fit.sigma_deg, "warnings": list(fit.warnings)}


def _fit_class(model, train, fit_kw, arx_kw, linear):
    """(plant, fit) of one class on the training trials; raises ValueError when impossible."""
    if model == "arx":
        sel = select_arx_delay_first(train, train, **arx_kw)
        if sel.plant is None:
            raise ValueError(sel.reasons.get("plant", "no ARX model"))
        return sel.plant, sel
    kw = dict(fit_kw, linear=linear) if model in ("hammerstein", "recruitment") else fit_kw
    fit = fit_pooled(train, model, **kw)
    if fit.plant is None:
        raise ValueError(fit.reasons.get("plant", "no plant"))
    return fit.plant, fit


def _held_out_fit(plant, e) -> float | None:
    sim = simulate_experiments(plant, [e])[0]
    v = fit_percent(e.y_deg, sim)
    return v if math.isfinite(v) else None


def _cv_row(model, exps, fit_kw, arx_kw, linear):
    by_trial, reason = {}, None
    for j, held in enumerate(exps):
        train = exps[:j] + exps[j + 1:]
        try:
            plant, _ = _fit_class(model, train, fit_kw, arx_kw, linear)
        except ValueError as exc:
            by_trial[held.label] = None
            reason = f"trial {held.label} held back: {exc}"
            continue
        by_trial[held.label] = _held_out_fit(plant, held)
    scores = [v for v in by_trial.values() if v is not None]
    if len(scores) < len(exps):
        reason = reason or "a held-back simulation diverged"
        return {"model": model, "cv_fit_pct": None, "by_trial": by_trial, "reason": reason}
    return {"model": model, "cv_fit_pct": float(np.mean(scores)), "by_trial": by_trial,
            "reason": None}


def _representation(exps, row: dict | None, min_fit_pct: float,
                    judged: frozenset | None) -> tuple[dict, ...]:
    """Each trial's verdict from the chosen class's held-back fits (``row``; None: one trial).

    Only the trials in ``judged`` (None: all) get a verdict; the others keep their held-back
    fit, with the reason.
    """
    out = []
    for e in exps:
        fit = None if row is None else row["by_trial"].get(e.label)
        if row is None:
            why = _SINGLE_TRIAL
        elif fit is None:  # not reached for a chosen class (every fold scored); kept explicit
            why = "the held-back simulation of this trial diverged"
        else:
            why = None
        reasons = {} if why is None else {"heldout_fit_pct": why, "represents": why}
        fit = None if fit is None else float(fit)
        verdict = None if fit is None else bool(fit >= min_fit_pct)
        if verdict is not None and judged is not None and e.label not in judged:
            verdict, reasons = None, {"represents": _NOT_JUDGED}
        out.append({"trial": e.label, "heldout_fit_pct": fit, "represents": verdict,
                    "reasons": reasons})
    return tuple(out)


def _check_min_fit(represent_min_fit_pct) -> float:
    v = represent_min_fit_pct
    # a fit percent is at most 100 (a perfect simulation) and has no finite bound below
    if (isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer)
            or not (math.isfinite(v) and v < 100.0)):
        raise ValueError(f"represent_min_fit_pct must be a finite number below 100 (a fit "
                         f"percent), got {represent_min_fit_pct!r}")
    return float(v)


def select_session_plant(experiments, *, classes=CLASSES, margin_pct: float = 1.0,
                         fit_kw: dict | None = None, arx_kw: dict | None = None,
                         represent_min_fit_pct: float = REPRESENT_MIN_FIT_PCT,
                         judged=None) -> SessionPlant:
    """Choose the session's model class by held-back trials and fit it on every trial.

    Parameters
    ----------
    experiments : list of Experiment
        The session's trials (recorded angle relative to each trial's baseline).
    classes : iterable of str, default :data:`CLASSES`
        Candidate classes.
    margin_pct : float, default 1.0
        The simplest class within this many fit points of the best mean held-back fit wins.
    fit_kw : dict, optional
        Keywords of :func:`pipeline.identify.pooled.fit_pooled` (bounds, saturation).
    arx_kw : dict, optional
        Keywords of :func:`pipeline.identify.delay_arx.select_arx_delay_first`.
    represent_min_fit_pct : float, default :data:`REPRESENT_MIN_FIT_PCT`
        A trial whose held-back simulation fit of the chosen class is below this many percent
        is not represented by the session plant (:attr:`SessionPlant.representation`). Finite,
        below 100.
    judged : iterable of str, optional
        Labels of the trials to give a verdict (default: every trial). ``fes run`` passes its
        closed-loop trials: the default threshold was chosen on them, and only they are
        replayed; the others keep their held-back fit, with the reason for no verdict.

    Returns
    -------
    SessionPlant
    """
    min_fit = _check_min_fit(represent_min_fit_pct)
    exps = as_experiments(experiments)
    if judged is not None:
        judged = frozenset(judged)
        unknown = judged - {e.label for e in exps}
        if unknown:
            raise ValueError(f"judged names trials the session does not hold: "
                             f"{', '.join(sorted(unknown))}")
    asked = set(classes)
    if not asked or asked - set(CLASSES):
        raise ValueError(f"classes must be a non-empty subset of {CLASSES}, got {sorted(asked)}")
    classes = [c for c in CLASSES if c in asked]
    fit_kw, arx_kw = dict(fit_kw or {}), dict(arx_kw or {})
    params = {"classes": classes, "margin_pct": margin_pct, "fit": fit_kw, "arx": arx_kw,
              "score": "mean held-back simulation fit percent (leave one trial out)",
              "represent_min_fit_pct": min_fit}
    if len({round(e.dt_s, 12) for e in exps}) > 1 and "arx" in classes:
        classes.remove("arx")
        params["arx_excluded"] = "trials at different sample periods: one ARX cannot hold all"
    if len(exps) < 2:
        plant, fit = _fit_class("first_order", exps, fit_kw, arx_kw, "first_order")
        why = "a single trial: no trial to hold back, first order by default"
        return SessionPlant("first_order", plant, fit, (), reasons={"model": why},
                            params=params, representation=_representation(exps, None, min_fit, judged))
    rows = {}
    for c in (*_LINEAR, "arx"):
        if c in classes:
            rows[c] = _cv_row(c, exps, fit_kw, arx_kw, c)
    linear, best_linear = "first_order", -math.inf
    for c in _LINEAR:  # the best-scoring continuous class; ties go to the simpler
        score = (rows.get(c) or {}).get("cv_fit_pct")
        if score is not None and score > best_linear:
            linear, best_linear = c, score
    for c in ("hammerstein", "recruitment"):
        if c in classes:
            rows[c] = _cv_row(c, exps, fit_kw, arx_kw, linear)
    table = tuple(rows[c] for c in classes)
    scored = [r for r in table if r["cv_fit_pct"] is not None]
    if not scored:
        raise ValueError("no model class could be fitted and validated on this session")
    best = max(r["cv_fit_pct"] for r in scored)
    chosen = next(r for r in scored if r["cv_fit_pct"] >= best - margin_pct)
    plant, fit = _fit_class(chosen["model"], exps, fit_kw, arx_kw, linear)
    return SessionPlant(chosen["model"], plant, fit, table,
                        hammerstein_linear=(linear if {"hammerstein", "recruitment"} & set(classes)
                                            else None),
                        warnings=tuple(getattr(fit, "warnings", ())), params=params,
                        representation=_representation(exps, chosen, min_fit, judged))


@dataclass(frozen=True)
class DriftResult:
    """Gain drift through a session.

    Attributes
    ----------
    model : str
        Class the drift was fitted with.
    gain_trend_pct_per_min : float or None
        Relative gain change per minute of stimulation, percent of the session's starting gain.
    gain_trend_se_pct_per_min : float or None
    gain_trend_ci95_pct_per_min : tuple of float or None
        ``trend -/+ 1.96 SE``.
    plant : Plant or None
        The drift fit's plant: the session's class refitted jointly with the trend, its gain
        that at the session's first stimulation (clock 0).
    gain_trend_per_min : float or None
        The trend as a fraction per minute (``gain_trend_pct_per_min / 100``).
    per_trial : tuple of dict
        ``trial``, ``stim_start_min`` and ``stim_mid_min`` (session stimulation time before the
        trial and at its middle),
        ``kp_deg_per_v``, ``kp_se_deg_per_v``, ``delay_s``, ``delay_se_s``: the trial's own gain
        and delay, the other parameters held at the session plant's.
    reasons : dict
    params : dict
    """

    model: str
    gain_trend_pct_per_min: float | None
    gain_trend_se_pct_per_min: float | None
    gain_trend_ci95_pct_per_min: tuple | None
    per_trial: tuple
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    plant: Plant | None = None
    gain_trend_per_min: float | None = None

    @property
    def significant(self) -> bool:
        """True when the 95 % interval of the trend excludes zero."""
        ci = self.gain_trend_ci95_pct_per_min
        return ci is not None and (ci[0] > 0.0 or ci[1] < 0.0)

    def to_dict(self) -> dict:
        """Plain-JSON form (the ``drift`` object of ``analysis.json``)."""
        ci = self.gain_trend_ci95_pct_per_min
        return {"model": self.model, "gain_trend_pct_per_min": self.gain_trend_pct_per_min,
                "gain_trend_se_pct_per_min": self.gain_trend_se_pct_per_min,
                "gain_trend_ci95_pct_per_min": None if ci is None else list(ci),
                "significant": self.significant,
                "plant": None if self.plant is None else self.plant.to_dict(),
                "per_trial": [dict(r) for r in self.per_trial], "reasons": dict(self.reasons)}


#: The drift clocks of :func:`fit_drift`.
DRIFT_CLOCKS = ("trial", "session")


def _arx_refit(plant: ArxPlant, exps, g: float):
    """Refit the session's ARX orders on the input scaled by the trend: (simulation RSS, ARX)."""
    na, nb, nk = plant.a.size - 1, plant.b.size, int(plant.nk)
    scaled = [replace(e, u_vpp=e.u_vpp * (1.0 + g * e.stim_clock_min())) for e in exps]
    phi, y = arx_design(scaled, na, nb, nk)
    theta, _ = _ls(phi, y)
    cand = ArxPlant(np.concatenate([[1.0], theta[:na]]), theta[na:], nk, plant.dt_s)
    if not cand.stable:
        return math.inf, cand
    sims = simulate_experiments(cand, exps, drift_per_min=g)
    return sum(float(np.sum((s - e.y_deg) ** 2)) for s, e in zip(sims, exps, strict=True)), cand


def _arx_trend(plant: ArxPlant, exps, bound: float = 2.0) -> PlantFit:
    """Fit an ARX session plant's gain trend: its orders refitted at each trend (a profile).

    For a fixed trend the ARX is linear in its coefficients (least squares on the scaled
    input); the trend minimising the simulation error is found on a 0.05/min grid, then refined
    (bounded Brent). Its SE is conditional on the coefficients (the Jacobian of the simulation
    error in the trend alone), so the interval is narrower than a joint one would be.
    """
    grid = np.arange(-bound, bound + 1e-9, 0.05)
    losses = [_arx_refit(plant, exps, float(g))[0] for g in grid]
    g0 = float(grid[int(np.argmin(losses))])
    opt = optimize.minimize_scalar(lambda g: _arx_refit(plant, exps, g)[0], method="bounded",
                                   bounds=(max(-bound, g0 - 0.05), min(bound, g0 + 0.05)))
    g = float(opt.x)
    rss, cand = _arx_refit(plant, exps, g)
    y_all = np.concatenate([e.y_deg for e in exps])

    def resid(x):
        sims = simulate_experiments(cand, exps, drift_per_min=float(x[0]))
        return np.concatenate(sims) - y_all

    dof = y_all.size - 1 - cand.theta.size
    cov = covariance(jacobian(resid, np.array([g]), np.array([bound])),
                     rss / dof if dof > 0 else math.nan)
    se = None if cov is None else float(math.sqrt(max(cov[0, 0], 0.0)))
    fit = fit_percent(y_all, resid(np.array([g])) + y_all)
    return PlantFit(plant=cand, model="arx", fit_pct=fit if math.isfinite(fit) else None,
                    fit_pct_by_experiment=(), sigma_deg=math.sqrt(rss / max(dof, 1)),
                    n_samples=y_all.size, n_experiments=len(exps), gain_trend_per_min=g,
                    gain_trend_se_per_min=se, success=bool(math.isfinite(rss)),
                    message="profile over the trend, the ARX refitted at each",
                    reasons={} if cov is not None else {"cov": "trend not identifiable"})


def _continuous(plant: Plant, exps, fit_kw) -> Plant:
    """Return the plant itself, or a first-order refit of an ARX (no continuous delay)."""
    if isinstance(plant, ArxPlant):
        return fit_pooled(exps, "first_order", **fit_kw).plant
    return plant


def _trial_gain_delay(plant: Plant, e, hi_delay_s):
    """Refit the trial's own (gain, delay), with SEs, the other parameters held."""
    lin = plant.linear if isinstance(plant, HammersteinPlant) else plant
    theta = plant.theta
    i_delay = len(lin.names) - 1

    def resid(x):
        t = theta.copy()
        t[0], t[i_delay] = x
        return simulate_experiments(plant._with_theta(t), [e])[0] - e.y_deg

    x0 = np.array([theta[0], min(theta[i_delay], hi_delay_s)])
    res = least_squares(resid, x0, bounds=([-np.inf, 0.0], [np.inf, hi_delay_s]),
                        x_scale="jac", rel_step=1e-6)
    dof = e.y_deg.size - 2
    jac = jacobian(resid, res.x, np.array([np.inf, hi_delay_s]))
    cov = covariance(jac, 2.0 * res.cost / dof if dof > 0 else math.nan)
    se = (None, None) if cov is None else tuple(float(math.sqrt(max(v, 0.0)))
                                                for v in np.diag(cov))
    return float(res.x[0]), se[0], float(res.x[1]), se[1]


def fit_drift(experiments, plant: Plant, *, u_on_vpp: float = 0.0,
              fit_kw: dict | None = None, clock: str = "trial") -> DriftResult:
    """Gain trend per minute of stimulation, and each trial's own gain and delay.

    Parameters
    ----------
    experiments : list of Experiment
        The session's trials in session order, ``stim_before_s`` set (the drift clock).
    plant : Plant
        The session plant (an ARX is replaced by the first-order fit of the same trials).
    u_on_vpp : float, default 0.0
        Stimulation counts as on where ``u > u_on_vpp``.
    fit_kw : dict, optional
        Keywords of :func:`pipeline.identify.pooled.fit_pooled`.
    clock : {"trial", "session"}, default "trial"
        The trend's clock (module docstring).

    Returns
    -------
    DriftResult
    """
    if clock not in DRIFT_CLOCKS:
        raise ValueError(f"clock must be one of {DRIFT_CLOCKS}, got {clock!r}")
    exps = as_experiments(experiments)
    # the trend's clock: each trial from zero, or the session's stimulation so far
    timed = exps if clock == "session" else [replace(e, stim_before_s=0.0) for e in exps]
    fit_kw = dict(fit_kw or {})
    cont = _continuous(plant, exps, fit_kw)
    kw = dict(fit_kw, u_on_vpp=u_on_vpp)
    if isinstance(plant, HammersteinPlant):
        kw.update(linear=plant.linear.kind)
        if plant.kind == "hammerstein":  # the recruitment curve's saturation is fitted
            kw.update(saturation_vpp=plant.saturation_vpp)
    reasons = {}
    if isinstance(plant, ArxPlant):
        model, trend = "arx", _arx_trend(plant, timed)
    else:
        model = plant.kind
        trend = fit_pooled(timed, model, drift=True, start=np.append(plant.theta, 0.0), **kw)
    pct = se = ci = None
    if trend.gain_trend_per_min is None:
        reasons["gain_trend_pct_per_min"] = "drift fit failed"
    else:
        pct = 100.0 * trend.gain_trend_per_min
        if trend.gain_trend_se_per_min is None:
            reasons["gain_trend_se_pct_per_min"] = trend.reasons.get("cov", "no covariance")
        else:
            se = 100.0 * trend.gain_trend_se_per_min
            ci = (pct - Z95 * se, pct + Z95 * se)
    hi = float(fit_kw.get("delay_bounds_s", (0.0, 2.0))[1])
    rows = []
    for e in exps:
        k, k_se, d, d_se = _trial_gain_delay(cont, e, min(hi, e.dt_s * (e.y_deg.size - 3)))
        mid = (e.stim_before_s + 0.5 * e.stim_s) / 60.0
        rows.append({"trial": e.label, "stim_start_min": e.stim_before_s / 60.0,
                     "stim_mid_min": mid, "kp_deg_per_v": k,
                     "kp_se_deg_per_v": k_se, "delay_s": d, "delay_se_s": d_se})
    return DriftResult(model, pct, se, ci, tuple(rows), reasons=reasons, plant=trend.plant,
                       gain_trend_per_min=trend.gain_trend_per_min,
                       params={"clock": ("each trial's own stimulation time, minutes (u > "
                                         "u_on_vpp)" if clock == "trial" else "session "
                                         "stimulation time, minutes (u > u_on_vpp)"),
                               "clock_name": clock,
                               "u_on_vpp": u_on_vpp, "ci": "trend -/+ 1.96 SE",
                               "per_trial": "gain and delay refitted per trial, the other "
                                            "parameters held at the session plant's"})


@dataclass(frozen=True)
class SessionIdentification:
    """Everything :func:`identify_session` finds for one session.

    Attributes
    ----------
    session : SessionPlant
        The chosen class and the session plant.
    drift : DriftResult or None
        Gain trend and per-trial gain and delay (None when nothing could be fitted, reason in
        ``reasons["drift"]``).
    arx : dict
        Trial label -> :class:`pipeline.identify.delay_arx.ArxDelaySelection` (estimated on the
        trial, orders validated on the next trial of the session) or the reason it failed (str).
    reasons : dict
    """

    session: SessionPlant
    drift: DriftResult | None
    arx: dict
    reasons: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """``{"session_plant": ..., "drift": ...}`` for ``analysis.json``."""
        session = self.session.to_dict()
        session["reasons"].update(self.reasons)
        return {"session_plant": session,
                "drift": None if self.drift is None else self.drift.to_dict()}

    def arx_dict(self, label: str) -> dict:
        """Return the trial's ARX object for ``analysis.json`` (empty with the reason on failure)."""
        sel = self.arx.get(label)
        if isinstance(sel, ArxDelaySelection):
            return sel.to_dict()
        why = sel or "no ARX for this trial"
        return {"nk": None, "arx_delay_s": None, "val_fit_pct": None,
                "reasons": {"nk": why, "arx_delay_s": why, "val_fit_pct": why}}

    def replay_plant(self, label: str, dt_s: float):
        """Return ``(system, name)`` the recorded controller of trial ``label`` is replayed on.

        The session plant, or, when the session's gain trend is significant (its 95 % interval
        excludes zero) and was fitted with the session's class, the drift fit's plant with the
        trend running on the stimulation clock from the trial's start (zero on the trial clock;
        the session's stimulation before the trial on the session clock): the session model at
        the trial's place in the session. ``system`` is a python-control transfer function or a
        stepping object (:func:`pipeline.replay.replay` takes both); None without a plant.
        """
        plant = self.session.plant
        if plant is None:
            return None, None
        d, row = self.drift, self.drift_row(label)
        if (d is not None and d.significant and d.plant is not None and row is not None
                and d.plant.kind == plant.kind):
            start = row["stim_start_min"] if d.params.get("clock_name") == "session" else 0.0
            return (d.plant.stepper(dt_s, gain_trend_per_min=d.gain_trend_per_min,
                                    clock_min=start),
                    f"{plant.kind} with its gain trend")
        if isinstance(plant, HammersteinPlant):
            return plant.stepper(dt_s), plant.kind
        return plant.to_tf(dt_s), plant.kind

    def represents(self, label: str) -> bool | None:
        """Whether the session plant represents trial ``label`` (:meth:`SessionPlant.represents`)."""
        return self.session.represents(label)

    def drift_row(self, label: str) -> dict | None:
        """Return the trial's own gain and delay (the drift table's row), or None."""
        rows = {} if self.drift is None else {r["trial"]: r for r in self.drift.per_trial}
        return rows.get(label)


@_ONE_BLAS_THREAD
def identify_session(experiments, *, classes=CLASSES, margin_pct: float = 1.0,
                     fit_kw: dict | None = None, arx_kw: dict | None = None,
                     first_order_delays: dict | None = None,
                     drift_clock: str = "trial",
                     represent_min_fit_pct: float = REPRESENT_MIN_FIT_PCT,
                     judged=None) -> SessionIdentification:
    """Session plant, drift and per-trial delay-true ARX of one session's trials.

    Parameters
    ----------
    experiments : list of Experiment
        The session's trials in session order (recorded angle relative to each trial's baseline,
        ``stim_before_s`` the stimulation before each).
    classes, margin_pct, fit_kw
        As in :func:`select_session_plant`.
    arx_kw : dict, optional
        Keywords of :func:`pipeline.identify.delay_arx.select_arx_delay_first`.
    first_order_delays : dict, optional
        Trial label -> that trial's first-order delay, s (the ARX delay's cross-check).
    drift_clock : {"trial", "session"}, default "trial"
        The gain trend's clock (:func:`fit_drift`).
    represent_min_fit_pct : float, default :data:`REPRESENT_MIN_FIT_PCT`
        As in :func:`select_session_plant`.
    judged : iterable of str, optional
        As in :func:`select_session_plant`.

    Returns
    -------
    SessionIdentification
    """
    exps = as_experiments(experiments)
    fit_kw, arx_kw = dict(fit_kw or {}), dict(arx_kw or {})
    reasons = {}
    session = select_session_plant(exps, classes=classes, margin_pct=margin_pct, fit_kw=fit_kw,
                                   arx_kw=arx_kw, represent_min_fit_pct=represent_min_fit_pct,
                                   judged=judged)
    drift = None
    if session.plant is None:
        reasons["drift"] = "no session plant"
    else:
        drift = fit_drift(exps, session.plant, fit_kw=fit_kw, clock=drift_clock)
    arx = {}
    delays = first_order_delays or {}
    for i, e in enumerate(exps):
        nxt = exps[(i + 1) % len(exps)] if len(exps) > 1 else None
        if nxt is not None and not math.isclose(nxt.dt_s, e.dt_s, rel_tol=1e-6):
            nxt = None
        try:
            arx[e.label] = select_arx_delay_first(e, nxt, first_order_delay_s=delays.get(e.label),
                                                  **arx_kw)
        except ValueError as exc:
            arx[e.label] = str(exc)
    return SessionIdentification(session, drift, arx, reasons)

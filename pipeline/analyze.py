"""One session's analysis: the composition of the stages into an ``analysis.json`` document.

Pure: takes a :class:`pipeline.store.Session` and a parameter dictionary, returns a JSON-ready
dict (``schemas/analysis.schema.json``); the runner writes it. Per trial it runs

1. the stimulation window (first/last log row with stimulation on; onset refined by the first
   measured burst when a capture has one within one burst period after that row);
2. the Kalman/RTS smoother (R from the pre-stimulus baseline plus the goniometer's quantisation,
   from the manifest for logs in counts, else the grid the logged degrees lie on);
3. the response metrics of DOMAIN.md section 2;
4. the first-order-plus-delay fit and the source's 10-90 % rule on the trial's own input;
5. a delay-true ARX on the recorded angle (delay scan, then orders cross-validated on the next
   trial of the same session; :mod:`pipeline.identify.delay_arx`);
6. a replay of the recorded controller on the session plant (the model class chosen by held-back
   trials, fitted on every trial: :mod:`pipeline.identify.session_plant`), and another on the
   trial's own first-order fit.

and per session the PI design table on that plant and a recommended (Kc, Tc), whose replay is
stored beside each closed-loop trial so a report can overlay recorded and recommended responses.
"""

from __future__ import annotations

import math
import warnings as _warnings
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.analysis import metrics as _metrics_module
from pipeline.analysis.metrics import response_metrics, stimulation_window
from pipeline.analysis.slips import detect_slips
from pipeline.analysis.smoothing import smooth_angle
from pipeline.design.pi import design_pi_for
from pipeline.design.readback import ControllerMismatchWarning, fit_controller
from pipeline.design.recommend import recommend_pi
from pipeline.design.robust import plant_spread, recommend_pi_robust
from pipeline.document import (
    SCHEMA,  # noqa: F401  (re-exported: the analysis document's schema id)
    Alignment,
    ReplayComparison,
    SessionAnalysis,
    Smoothing,
    Trajectory,
    TrialAnalysis,
    Values,
    Window,
)
from pipeline.identify.convert import first_order_to_tf
from pipeline.identify.first_order import fit_first_order
from pipeline.identify.plant import ArxPlant, FirstOrderPlant, HammersteinPlant, root_radius
from pipeline.identify.pooled import Experiment
from pipeline.identify.session_plant import identify_session
from pipeline.ingest.envelope import held_envelope
from pipeline.params import default_params, resolve_params  # noqa: F401  (re-exported)
from pipeline.replay import controller_on_record, replay, start_ramp_s
from pipeline.store import Session, Trial


def _series(x: np.ndarray, decimals: int = 6) -> list:
    return [None if not math.isfinite(v) else v for v in np.round(x, decimals).tolist()]


def _envelope(trial: Trial) -> tuple[np.ndarray | None, np.ndarray | None]:
    muscle = trial.agonist
    env = trial.envelope
    if muscle is None or env.empty:
        return None, None
    rows = env[env["muscle"] == muscle]
    if rows.empty:
        return None, None
    return rows["t_s"].to_numpy(float), rows["vpp"].to_numpy(float)


def _zoh(t_grid: np.ndarray, t: np.ndarray, v: np.ndarray, *, tol_s: float = 1e-6) -> np.ndarray:
    """Zero-order hold of samples ``(t, v)`` on ``t_grid`` (NaN before the first sample).

    A grid point within ``tol_s`` before a sample counts as at it: grids built as ``t0 + k dt``
    land a rounding error short of log rows written with millisecond times (19.799999999999997
    for the row at 19.8), and without the tolerance a fifth of the points held the previous row.
    """
    idx = np.searchsorted(t, t_grid + tol_s, side="right") - 1
    out = np.full(t_grid.shape, np.nan)
    ok = idx >= 0
    out[ok] = v[idx[ok]]
    return out


def _quantisation_step(angle_deg: np.ndarray, *, grid_tol: float = 0.1) -> float:
    """Return the grid a log in degrees lies on (its ADC step, deg), or 0.0 when on none.

    A goniometer read through an ADC and logged in degrees holds ``count * deg_per_count``
    rounded to the log's decimals, and only a log in counts tells the manifest its step. Without
    the step, a baseline whose few samples all read the same count has zero variance and the
    smoother gets R = 0 (no smoothing at all). The step is the mean of the differences between
    neighbouring distinct values that are below 1.5 times the smallest one (adjacent counts,
    whose printed differences vary by the rounding). It is accepted when every value lies
    within ``grid_tol`` steps of the grid through the smallest value.
    """
    v = np.unique(angle_deg[np.isfinite(angle_deg)])
    if v.size < 3:
        return 0.0
    d = np.diff(v)
    step = float(np.mean(d[d < 1.5 * d.min()]))
    k = (v - v[0]) / step
    return step if float(np.max(np.abs(k - np.round(k)))) <= grid_tol else 0.0


def _uniform(t: np.ndarray, dt: float) -> np.ndarray:
    n = int(math.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    return t[0] + dt * np.arange(n)


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return None
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


#: ``[metrics]`` parameters that the preparation of a trial reads, not response_metrics.
_PREPARE_METRICS = ("onset_refine_early_periods", "onset_refine_late_bursts",
                    "envelope_silence_periods")


class _Prepared:
    """The arrays of one trial that every later step reads (on the log clock)."""

    def __init__(self, trial: Trial, session: Session, params: dict):
        self.trial = trial
        self.t = trial.angle["t_s"].to_numpy(float)
        self.angle = trial.angle["angle_deg"].to_numpy(float)
        cmd = trial.command
        # Commands are logged on the same rows as angles; held, as the stimulator holds them.
        self.u = _zoh(self.t, cmd["t_s"].to_numpy(float), cmd["agonist_vpp"].to_numpy(float))
        self.stim = _zoh(self.t, cmd["t_s"].to_numpy(float), cmd["on"].to_numpy(float))
        self.dt = trial.log_period_s
        self.env_t, self.env_v = _envelope(trial)
        self.stim_on, self.stim_off = stimulation_window(self.t, self.stim, self.u,
                                                         log_period_s=self.dt)
        self.onset_source = "log"
        mp = params["metrics"]
        self.held_t, self.held_v = self.env_t, self.env_v
        if self.env_t is not None:
            burst_hz = session.stimulator("burst_hz")
            # The bursts as a step function, 0 Vpp where they stop (the metrics and the
            # trajectory read it); the onset refinement below reads the bursts themselves.
            self.held_t, self.held_v = held_envelope(
                self.env_t, self.env_v, burst_hz=burst_hz, end_s=trial.capture_end_s,
                silence_periods=mp["envelope_silence_periods"])
        if self.env_t is not None and self.env_t.size:
            lo = self.stim_on - mp["onset_refine_early_periods"] * self.dt
            hi = self.stim_on + mp["onset_refine_late_bursts"] / burst_hz
            # Bursts before the window are noise (or another trial), not this onset.
            k = int(np.searchsorted(self.env_t, lo, side="left"))
            if k < self.env_t.size and self.env_t[k] <= hi:
                self.stim_on, self.onset_source = float(self.env_t[k]), "capture"
        gonio = session.metadata.get("goniometer") or {}
        counts = (session.metadata.get("log_format") or {}).get("angle_unit") == "counts"
        self.quantisation_deg = (float(gonio.get("deg_per_count", 0.0)) if counts
                                 else _quantisation_step(self.angle))
        base = (self.stim_on - mp["baseline_s"], self.stim_on)
        self.smoothed = smooth_angle(self.t, self.angle, quantisation_deg=self.quantisation_deg,
                                     baseline_window=base, **params["smoothing"])


def _metrics(p: _Prepared, params: dict, *, target_deg: float | None = None):
    # ``target_deg`` replaces the trial's target: the accuracy benchmark re-measures the first
    # passage with the target moved by its level uncertainty (the baseline's and the smoother's),
    # to ask whether the data fix the crossing at all; the trial's own target stays the default.
    mp = {k: v for k, v in params["metrics"].items() if k not in _PREPARE_METRICS}
    mp["rise_limits"] = tuple(mp["rise_limits"])
    target = p.trial.target_deg if target_deg is None else target_deg
    return response_metrics(
        p.t, p.angle, p.u, target, p.stim_on, p.stim_off,
        smoothed_deg=p.smoothed.angle, envelope_t_s=p.held_t, envelope_vpp=p.held_v,
        kind=p.trial.kind, **mp)


def _first_order(p: _Prepared, theta: np.ndarray, params: dict):
    ip = params["identify"]
    return fit_first_order(p.t, p.u, theta, delay_bounds_s=tuple(ip["delay_bounds_s"]),
                           rise_divisor=ip["rise_divisor"], kp_variant=ip["kp_variant"],
                           baseline_s=params["metrics"]["baseline_s"])


def _identify(prepared: list[_Prepared], metrics: dict, fits: dict, params: dict):
    """Identify the session plant, drift and per-trial ARX on the **recorded** angle."""
    ip = params["identify"]
    exps, before, skipped = [], 0.0, {}
    for p in prepared:
        grid = _uniform(p.t, p.dt)
        u = _zoh(grid, p.t, p.u)
        y = np.interp(grid, p.t, p.angle) - metrics[p.trial.id].baseline_deg
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            skipped[p.trial.id] = "angle or command not finite on the log grid"
            continue
        exps.append(Experiment(u, y, p.dt, label=p.trial.id, stim_before_s=before))
        before += exps[-1].stim_s
    if not exps:
        return None, dict(skipped, session="no trial to identify on")
    try:
        ident = identify_session(
            exps, classes=ip["session_classes"], margin_pct=ip["class_margin_pct"],
            fit_kw={"delay_bounds_s": tuple(ip["delay_bounds_s"])},
            arx_kw={"na": ip["arx_na"], "nb": ip["arx_nb"], "nk": ip["arx_nk"],
                    "parsimony_pct": ip["arx_parsimony_pct"]},
            first_order_delays={tid: f.delay for tid, f in fits.items()},
            drift_clock=ip["drift_clock"], represent_min_fit_pct=ip["represent_min_fit_pct"],
            judged=[p.trial.id for p in prepared
                    if p.trial.kind == "closed_loop" and p.trial.id not in skipped])
    except ValueError as exc:
        return None, dict(skipped, session=str(exc))
    return ident, skipped


def _arx_values(ident, skipped: dict, tid: str) -> Values:
    if ident is None or tid in skipped:
        why = skipped.get(tid) or skipped.get("session", "no identification")
        return Values({"nk": None, "reasons": {"nk": why, "fit_pct": why}})
    return Values(ident.arx_dict(tid))


def _plant_tf(plant: dict | tuple | None, dt: float):
    if isinstance(plant, tuple):  # (system, name) from SessionIdentification.replay_plant
        return plant[0]
    if plant is None or plant.get("kp_deg_per_v") is None:
        return None
    return first_order_to_tf(plant["kp_deg_per_v"], plant["tp_s"], plant["delay_s"], dt)


def _closed_loop_reference(p: _Prepared, grid: np.ndarray) -> np.ndarray:
    return np.where(grid >= 0.0, float(p.trial.target_deg), 0.0)


def _replay_grid(p: _Prepared) -> np.ndarray:
    return np.arange(0.0, p.stim_off - p.stim_on - 0.5 * p.dt, p.dt)


#: The setpoint a controller remembers from before its first row, per ``[replay]
#: setpoint_before_onset`` choice (None: the target, held from before the onset).
_SETPOINT_BEFORE = {"zero": 0.0, "target": None}


def _replay_loop(p: _Prepared, tf, controller: dict, params: dict, max_vpp: float,
                 check: dict):
    """Replay ``controller`` on ``tf`` for this trial's target, onset to t_off: (rel_t, result).

    ``check`` is :func:`_record_check`'s: the start ramp and the setpoint memory the log shows.
    """
    rel = _replay_grid(p)
    rp = params["replay"]
    res = replay(tf, controller, _closed_loop_reference(p, rel), dt_s=p.dt, max_vpp=max_vpp,
                 anti_windup=rp["anti_windup"], pi_form=rp["pi_form"], ramp_s=check["ramp_s"],
                 reference_before_deg=check["setpoint_before_deg"],
                 antagonist_ratio=float(p.trial.params.get("antagonist_ratio") or 0.0))
    return rel, res


def _law_on_record(p, params, max_vpp, angle, ref, rel, cmd, before):
    """(command RMS Vpp, ramp_s, reasons) of the recorded controller on the recorded angle."""
    rp = params["replay"]
    law = controller_on_record(p.trial.controller, angle, ref, dt_s=p.dt, max_vpp=max_vpp,
                               anti_windup=rp["anti_windup"], pi_form=rp["pi_form"],
                               reference_before_deg=before)
    reasons, ramp = {}, None
    if rp["start_ramp"] == "log":
        ramp = start_ramp_s(cmd, law.command_vpp, p.dt)
        if ramp is None:
            reasons["ramp_s"] = "no start ramp in the log (the command is the law's from the start)"
    else:
        reasons["ramp_s"] = "[replay] start_ramp = none"
    gain = 1.0 if ramp is None else np.clip(rel / ramp, 0.0, 1.0)
    return float(np.sqrt(np.mean((cmd - law.command_vpp * gain) ** 2))), ramp, reasons


def _record_check(p: _Prepared, params: dict, max_vpp: float) -> tuple[dict, dict]:
    """Feed the recorded controller the recorded angle: return ``(found, reasons)``.

    ``found`` holds ``ramp_s``, ``setpoint_before_deg`` and ``command_rms_vpp``. The law the
    replays run, with their memory at the onset, on the log's own angle (relative to the first
    stimulation row, as the source's controller reads it): the start ramp is read from the
    logged command over this output, and the RMS difference of the two (ramp applied) says
    whether the replays run the controller that ran (the log's rounding, ~0.003 Vpp, when so).
    With ``setpoint_before_onset = "log"`` both memories (zeroed, or the target held) are tried
    and the one reproducing the logged command better is kept: it decides the set-point kick of
    the error-based and ISA laws on the first row.
    """
    choice = params["replay"]["setpoint_before_onset"]
    fallback = _SETPOINT_BEFORE.get(choice, 0.0)
    out = {"ramp_s": None, "setpoint_before_deg": fallback, "command_rms_vpp": None}
    if p.trial.kind != "closed_loop" or not p.trial.controller:
        return out, {}
    rel = _replay_grid(p)
    k0 = int(np.searchsorted(p.t, p.stim_on - 1e-6 * p.dt))
    rows = slice(k0, k0 + rel.size)
    angle, cmd = p.angle[rows], p.u[rows]
    if angle.size != rel.size or not (np.all(np.isfinite(angle)) and np.all(np.isfinite(cmd))):
        why = "the log's rows do not cover the stimulation window with finite values"
        return out, {"ramp_s": why, "command_rms_vpp": why}
    ref = _closed_loop_reference(p, rel)
    tried = {}
    for name, before in _SETPOINT_BEFORE.items():
        if choice in ("log", name):
            try:
                tried[name] = (*_law_on_record(p, params, max_vpp, angle, ref, rel, cmd, before),
                               before)
            except ValueError as exc:  # e.g. a state-feedback law: the record has no state
                why = f"the controller cannot run on the recorded angle: {exc}"
                return out, {"ramp_s": why, "command_rms_vpp": why}
    rms, ramp, reasons, before = min(tried.values(), key=lambda v: v[0])
    out.update(ramp_s=ramp, setpoint_before_deg=before, command_rms_vpp=rms)
    return out, reasons


def _replay_recorded(p: _Prepared, theta: np.ndarray, plant: dict | tuple | None, params: dict,
                     max_vpp: float, check: tuple[dict, dict]
                     ) -> tuple[ReplayComparison, tuple | None]:
    """Replay the trial's recorded controller on ``plant`` and compare it with the trial."""
    if p.trial.kind != "closed_loop":
        return ReplayComparison.not_run("open-loop trial"), None
    tf = _plant_tf(plant, p.dt)
    if tf is None:
        return ReplayComparison.not_run("no identified plant for this session"), None
    found, why = check
    rel, res = _replay_loop(p, tf, p.trial.controller, params, max_vpp, found)
    recorded = np.interp(rel + p.stim_on, p.t, theta)
    r = _pearson(res.angle_deg, recorded) if res.success else None
    rmse = (float(np.sqrt(np.nanmean((res.angle_deg - recorded) ** 2)))
            if res.success else None)
    reasons = dict(why)
    if r is None:
        reasons["r"] = res.message if not res.success else "replay or record is constant"
    if rmse is None:
        reasons["rmse_deg"] = res.message
    name, source = ((plant[1], "session (pooled)") if isinstance(plant, tuple)
                    else (plant["model"], plant["source_trial"]))
    comparison = ReplayComparison(
        r=r, rmse_deg=rmse, reasons=reasons, plant=name,
        plant_trial=source, saturated_fraction=float(np.mean(res.saturated)),
        success=bool(res.success), message=res.message, form=res.params["pi_form"],
        ramp_s=found["ramp_s"], setpoint_before_deg=res.params["reference_before_deg"],
        command_rms_vpp=found["command_rms_vpp"])
    return comparison, (rel, res)


def _trajectory(p: _Prepared, baseline: float, replays: dict[str, tuple | None]) -> Trajectory:
    # Whole multiples of the log period from onset, so trials of one lab share the grid.
    k0 = math.ceil((p.t[0] - p.stim_on) / p.dt - 1e-9)
    k1 = math.floor((p.t[-1] - p.stim_on) / p.dt + 1e-9)
    grid_rel = p.dt * np.arange(k0, k1 + 1)
    grid = grid_rel + p.stim_on
    out = {
        "t_s": _series(grid_rel),
        "angle_deg": _series(np.interp(grid, p.t, p.angle) - baseline),
        "smoothed_deg": _series(np.interp(grid, p.t, p.smoothed.angle) - baseline),
        "command_vpp": _series(_zoh(grid, p.t, p.u)),
    }
    if p.env_t is not None and p.env_t.size:
        out["envelope_vpp"] = _series(_zoh(grid, p.held_t, p.held_v))
    for name, rep in replays.items():
        if rep is None:
            continue
        rel, res = rep
        out[name] = _series(np.interp(grid_rel, rel, res.angle_deg, left=np.nan, right=np.nan))
    return Trajectory(**out)


def _plant_doc(trial_id: str, fit) -> dict:
    d = fit.to_dict()
    return {"source_trial": trial_id, "model": "first_order_plus_delay",
            "kp_deg_per_v": d["kp_deg_per_v"], "tp_s": d["tp_s"], "delay_s": d["delay_s"],
            "fit_pct": d["fit_pct"], "kp_rule_deg_per_v": d["kp_rule_deg_per_v"],
            "tp_rule_s": d["tp_rule_s"], "rule_fit_pct": d["rule_fit_pct"],
            "reasons": d["reasons"]}


def _session_plant(prepared: list[_Prepared], fits: dict[str, Any]) -> dict | None:
    """Return the open-loop test's first-order fit (the source's per-session plant)."""
    for p in prepared:
        if p.trial.kind == "open_loop" and fits.get(p.trial.id) is not None:
            return _plant_doc(p.trial.id, fits[p.trial.id])
    return None


def _trial(p: _Prepared, params: dict, *, metrics, fit, theta, ident, plant, rec,
           max_vpp: float) -> TrialAnalysis:
    """Build the typed analysis of one prepared trial from the stages' result objects."""
    tid = p.trial.id
    ident, skipped = ident
    session_plant = None if ident is None or tid in skipped else ident.replay_plant(tid, p.dt)
    if session_plant is not None and session_plant[0] is None:
        session_plant = None
    check = _record_check(p, params, max_vpp)
    replay_doc, recorded_replay = _replay_recorded(p, theta, session_plant, params, max_vpp,
                                                   check)
    # The same replay on the trial's own fit separates "the session plant does not predict
    # this trial" (fatigue, a slipped goniometer) from "no first-order loop explains it".
    own_doc, own_replay = _replay_recorded(p, theta, _plant_doc(tid, fit), params, max_vpp,
                                           check)
    recommended_replay = None
    if rec is not None and rec.kc is not None and p.trial.kind == "closed_loop":
        system = plant.system(p.dt)
        recommended_replay = None if system is None else _replay_loop(p, system,
                                          {"type": "pi", "kc": rec.kc, "tc": rec.tc},
                                          params, max_vpp, check[0])
    slips = detect_slips(p.t, p.angle, smoothed=p.smoothed, **params["slips"])
    # Flagged, not corrected: every metric read after a slip is off by its step.
    warnings = tuple(
        f"suspected goniometer slip at {s.time_s:.3f} s: step {s.step_deg:+.2f} deg "
        f"(score {s.score:+.1f}); metrics read after it are off by the step"
        for s in slips if p.stim_on <= s.time_s <= p.stim_off)
    controller_fit = _controller_fit(p, params, max_vpp, check[0]["setpoint_before_deg"])
    if controller_fit is not None and controller_fit.warnings:
        warnings += controller_fit.warnings
        for text in controller_fit.warnings:  # run.json collects the stage's warnings
            _warnings.warn(f"trial {tid}: {text}", ControllerMismatchWarning, stacklevel=2)
    tp = p.trial.params
    return TrialAnalysis(
        trial=tid, kind=p.trial.kind, muscles=p.trial.muscles, target_deg=p.trial.target_deg,
        antagonist_ratio=tp.get("antagonist_ratio"),
        controller=Values.from_json(p.trial.controller or None),
        window=Window(p.stim_on, p.stim_off, p.onset_source, p.dt, int(p.t.size)),
        alignment=Alignment(tp.get("alignment_offset_s"), tp.get("alignment_residual_s"),
                            tp.get("alignment_residual_vpp")),
        smoothing=Smoothing(p.smoothed.params.get("model"), p.smoothed.q, p.smoothed.r,
                            p.smoothed.loglik, p.quantisation_deg,
                            tuple(tuple(g) for g in p.smoothed.gaps)),
        metrics=Values.of(metrics), first_order=Values.of(fit),
        arx=_arx_values(ident, skipped, tid),
        drift=None if ident is None else Values.from_json(ident.drift_row(tid)),
        replay=replay_doc, replay_own=own_doc,
        controller_fit=None if controller_fit is None else Values.of(controller_fit),
        trajectory=_trajectory(p, metrics.baseline_deg, {"replay_deg": recorded_replay,
                                                         "replay_own_deg": own_replay,
                                                         "recommended_deg": recommended_replay}),
        slips=tuple(s.to_dict() for s in slips), warnings=warnings)


def _controller_fit(p: _Prepared, params: dict, max_vpp: float,
                    setpoint_before_deg: float | None):
    """Read the PI controller back from a closed-loop trial's log (None for other trials).

    ``setpoint_before_deg`` is the controller's memory of the setpoint at the onset the replays
    use (:func:`_record_check`; None: the setpoint logged before the onset).
    """
    controller = p.trial.controller
    if p.trial.kind != "closed_loop" or not controller or controller.get("type") != "pi":
        return None
    sp = p.trial.setpoint
    setpoint = (_zoh(p.t, sp["t_s"].to_numpy(float), sp["target_deg"].to_numpy(float))
                if not sp.empty else np.full(p.t.shape, float(p.trial.target_deg)))
    setpoint = np.where(np.isfinite(setpoint), setpoint, setpoint[np.isfinite(setpoint)][0]
                        if np.isfinite(setpoint).any() else float(p.trial.target_deg))
    # the replays' form is what the analysis assumes the stimulator ran: check it too
    manifest = {"form": params["replay"]["pi_form"], **controller}
    return fit_controller(p.t, p.u, p.angle, setpoint, stim=p.stim > 0, max_vpp=max_vpp,
                          manifest=manifest, reference_before_deg=setpoint_before_deg,
                          **params["readback"])


class _DesignPlant:
    """The plant the session's PI designs stand on, and the system their replays run on.

    The session plant (:mod:`pipeline.identify.session_plant`) where there is one: a linear
    class (first, second, third order, ARX) is designed on as it is; a nonlinear one (dead-zone
    Hammerstein, recruitment curve) on its linearisation at the operating point
    (:meth:`~pipeline.identify.plant.HammersteinPlant.linearise_at` the session's median
    closed-loop target: the linear part with its gain times the static curve's slope at the
    steady input, the loop gain the replays see; the steady input itself is the offset the
    integrator supplies), and replayed on the whole model. Without a session plant, the
    open-loop test's first-order fit. ``table`` is None when there is nothing to design on;
    ``why_no_table`` then says why (None: no plant at all).
    """

    def __init__(self, plant_doc: dict | None, ident, target_deg: float | None):
        session = None if ident is None else ident.session.plant
        self.plant, self.operating_point_deg, self.linearisation = session, None, None
        self.why_no_table = None
        if session is None:
            self.table = None
            ok = plant_doc is not None and plant_doc["kp_deg_per_v"] and plant_doc["tp_s"]
            if ok:
                self.table = FirstOrderPlant(plant_doc["kp_deg_per_v"], plant_doc["tp_s"],
                                             plant_doc["delay_s"])
            self.source = f"the open-loop test's first-order fit (trial {(plant_doc or {}).get('source_trial')}): no session plant"
            self.model = "first_order"
            return
        self.model = session.kind
        if not isinstance(session, HammersteinPlant):
            self.table, self.source = session, "the session plant"
            return
        self.table, self.operating_point_deg = None, target_deg
        self.source = (f"the {session.kind} session plant linearised at {target_deg:.4g} deg "
                       "(the session's median closed-loop target), replayed on the whole model"
                       if target_deg is not None else f"the {session.kind} session plant")
        if target_deg is None:
            self.why_no_table = ("no closed-loop trial with a target: no operating point to "
                                 f"linearise the {session.kind} plant at")
            return
        try:
            self.linearisation = session.linearise_at(target_deg)
        except ValueError as exc:
            self.why_no_table = str(exc)
            return
        self.table = self.linearisation.plant

    def system(self, dt_s: float):
        """Return the replays' system at ``dt_s`` (the whole session plant), or None."""
        if self.plant is None:
            return None if self.table is None else self.table.to_tf(dt_s)
        if isinstance(self.plant, HammersteinPlant):
            return self.plant.stepper(dt_s)
        if isinstance(self.plant, ArxPlant) and not math.isclose(self.plant.dt_s, dt_s,
                                                                 rel_tol=1e-6):
            return None
        return self.plant.to_tf(dt_s)

    def time_constant(self) -> float | None:
        """Return the grid's Tp: None for design_pi_for's rule; an ARX's slowest pole's."""
        if isinstance(self.table, ArxPlant):
            slow = root_radius(self.table.a)
            return -self.table.dt_s / math.log(slow) if 0.0 < slow < 1.0 else None
        return None

    def describe(self) -> dict:
        """Return the document's ``design_plant``: the plant and the operating point it is taken at.

        ``{"model", "source", "table_model", "operating_point_deg", "v_eq_vpp", "slope",
        "reasons"}``: the last three are the linearisation's (steady input in Vpp, curve slope
        in Vpp/Vpp), None with the reason for a linear plant or when there is none.
        """
        lin = self.linearisation
        out = {"model": self.model, "source": self.source,
               "table_model": None if self.table is None else self.table.kind,
               "operating_point_deg": self.operating_point_deg,
               "v_eq_vpp": None if lin is None else float(lin.v_eq_vpp),
               "slope": None if lin is None else float(lin.slope)}
        why = (self.why_no_table if isinstance(self.plant, HammersteinPlant)
               else "a linear design plant: the same at every operating point")
        out["reasons"] = {k: why for k in ("operating_point_deg", "v_eq_vpp", "slope")
                          if out[k] is None}
        if self.why_no_table is not None:
            out["reasons"]["table_model"] = self.why_no_table
        return out


def _design(plant: dict | None, prepared: list[_Prepared], params: dict, max_vpp: float,
            fits: dict, ident=None):
    """``(pi_design, recommended, recommendation, design plant)`` (Nones without a plant)."""
    closed = [p for p in prepared if p.trial.kind == "closed_loop" and p.trial.target_deg]
    target = float(np.median([p.trial.target_deg for p in closed])) if closed else None
    dplant = _DesignPlant(plant, ident, target)
    if dplant.why_no_table is not None:
        return Values({"rows": [], "reasons": {"rows": f"no design on {dplant.source}: "
                                                        f"{dplant.why_no_table}"},
                       "design_plant": dplant.describe()}), None, None, dplant
    if dplant.table is None:
        return None, None, None, dplant
    dp = params["design"]
    try:
        design = design_pi_for(dplant.table, pm_deg=dp["pm_deg"], wc_tp=dp["wc_tp"],
                               kc_max=dp["kc_max"], time_constant=dplant.time_constant(),
                               basis="delayed" if dp["design_with_delay"] else "delay_free")
    except ValueError as exc:  # e.g. an ARX without a time scale, a plant with a negative gain
        return Values({"rows": [], "reasons": {"rows": f"no design on {dplant.source}: {exc}"},
                       "design_plant": dplant.describe()}), None, None, dplant
    design_doc = Values({**Values.of(design).to_json(), "design_plant": dplant.describe()})
    if not closed:
        return design_doc, None, None, dplant
    dt = float(np.median([p.dt for p in closed]))
    duration = float(np.median([p.stim_off - p.stim_on for p in closed]))
    system = dplant.system(dt)
    if system is None:
        return design_doc, None, None, dplant
    rec = recommend_pi(system, dt_s=dt, target_deg=target,
                       duration_s=duration, design=design, max_vpp=max_vpp,
                       overshoot_max_deg=params["replay"]["overshoot_max_deg"],
                       anti_windup=params["replay"]["anti_windup"],
                       pi_form=params["replay"]["pi_form"])
    recommended = {**rec.to_dict(), "dt_s": dt, "target_deg": target, "duration_s": duration,
                   "design_plant": dplant.describe(),
                   "robust": _robust(dplant, fits, closed, design, params, dt=dt, target=target,
                                     duration=duration, max_vpp=max_vpp)}
    return design_doc, Values(recommended), rec, dplant


def _robust(dplant: _DesignPlant, fits: dict, closed: list[_Prepared], design, params: dict, *,
            dt: float, target: float, duration: float, max_vpp: float) -> dict:
    """Return the robust recommendation (pipeline/design/robust.py), or why there is none.

    The draws come from the design plant's covariance (a Hammerstein's or recruitment plant's:
    each draw linearised at the target, as the nominal design is; ``draws_unreachable`` counts
    the draws that cannot hold it below their saturation, left out), moved by the spread of the
    trials' own first-order fits (not for an ARX, which has no gain or delay parameter to move).
    """
    rp = params["replay"]
    est = dplant.plant
    if est is None:
        source = next((f for f in fits.values() if f is not None), None)
        est = None if source is None else source.plant
    if est is None or est.cov is None:
        return {"kc": None, "tc": None, "reason": "the design plant has no covariance to draw "
                "from", "candidates": [], "recorded": {}}
    rng = np.random.default_rng(rp["robust_seed"])
    if isinstance(est, ArxPlant) and not math.isclose(est.dt_s, dt, rel_tol=1e-6):
        return {"kc": None, "tc": None, "reason": "the ARX session plant holds at another period",
                "candidates": [], "recorded": {}}
    try:
        base = est.sample(rng, rp["robust_draws"])
    except ValueError as exc:
        return {"kc": None, "tc": None, "reason": str(exc), "candidates": [], "recorded": {}}
    if isinstance(est, HammersteinPlant):
        # each draw linearised at the target, as the nominal design is; a draw that cannot
        # hold the target below its saturation has no operating point: counted, left out
        lins = [_linearised(d, target) for d in base]
        base = [lin.plant for lin in lins if lin is not None]
        unreachable = len(lins) - len(base)
        if not base:
            return {"kc": None, "tc": None, "reason": f"none of the {len(lins)} plant draws "
                    f"holds {target:g} deg below its saturation", "candidates": [],
                    "recorded": {}, "draws_unreachable": unreachable}
    else:
        unreachable = None
    if not isinstance(est, ArxPlant):
        trial = [(fits[p.trial.id].kp, fits[p.trial.id].delay) for p in closed
                 if fits.get(p.trial.id) is not None]
        base = plant_spread(base, rng, trial)
    # each recorded setting in the form the manifest states it ran (else [replay] pi_form)
    recorded = {p.trial.id: (p.trial.controller["kc"], p.trial.controller["tc"],
                             p.trial.controller.get("form") or rp["pi_form"]) for p in closed
                if (p.trial.controller or {}).get("type") == "pi"}
    robust = recommend_pi_robust(base, design, dt_s=dt, target_deg=target, duration_s=duration,
                                 max_vpp=max_vpp, overshoot_max_deg=rp["overshoot_max_deg"],
                                 quantile=rp["robust_quantile"],
                                 settling_band=params["metrics"]["settling_band"],
                                 recorded=recorded, anti_windup=rp["anti_windup"],
                                 pi_form=rp["pi_form"]).to_dict()
    return robust if unreachable is None else {**robust, "draws_unreachable": unreachable}


def _linearised(plant: HammersteinPlant, target_deg: float):
    """``plant.linearise_at(target_deg)``, None when the draw cannot hold the target."""
    try:
        return plant.linearise_at(target_deg)
    except ValueError:
        return None


def analyze(session: Session, *, params: dict | None = None) -> SessionAnalysis:
    """Analyse one session read from its MCAP into the typed document.

    Parameters
    ----------
    session : Session
        From :func:`pipeline.read_session`.
    params : dict, optional
        Overrides of :func:`default_params`, by section (``{"metrics": {"settling_band": 0.02}}``).
        Unknown sections or keys raise ``ValueError``.

    Returns
    -------
    SessionAnalysis
        Its :meth:`~pipeline.document.SessionAnalysis.to_json` is the ``analysis.json`` document.
    """
    params = resolve_params(params)
    meta = session.metadata
    max_vpp = session.stimulator("max_vpp")
    prepared, failures = [], {}
    for trial in session.trials.values():
        try:
            prepared.append(_Prepared(trial, session, params))
        except ValueError as exc:
            failures[trial.id] = str(exc)

    metrics, thetas, fits = {}, {}, {}
    for p in prepared:
        m = _metrics(p, params)
        metrics[p.trial.id] = m
        thetas[p.trial.id] = p.smoothed.angle - m.baseline_deg
        fits[p.trial.id] = _first_order(p, thetas[p.trial.id], params)

    plant = _session_plant(prepared, fits)
    ident = _identify(prepared, metrics, fits, params)
    design_doc, recommended, rec, dplant = _design(plant, prepared, params, max_vpp, fits,
                                                   ident[0])
    trials = []
    for p in prepared:
        tid = p.trial.id
        trials.append(_trial(p, params, metrics=metrics[tid], fit=fits[tid], theta=thetas[tid],
                             ident=ident, plant=dplant, rec=rec, max_vpp=max_vpp))
    trials.extend(_failed_trial(session.trials[tid], why) for tid, why in failures.items())
    return SessionAnalysis(
        volunteer=session.volunteer, session=session.name, date=meta.get("date"),
        joint=meta.get("joint"), side=meta.get("side"),
        condition=meta.get("condition") or None, params=params,
        plant=Values.from_json(plant), pi_design=design_doc, recommended=recommended,
        **_identification_values(*ident),
        failed_trials=failures, trials=tuple(trials), version=__version__)


def _identification_values(ident, skipped: dict) -> dict:
    """``session_plant`` and ``drift`` of the document (empty with the reason when none)."""
    if ident is None:
        why = skipped.get("session", "no identification")
        return {"session_plant": Values({"model": None, "plant": None,
                                         "reasons": {"model": why}}), "drift": None}
    d = ident.to_dict()
    return {"session_plant": Values(d["session_plant"]), "drift": Values.from_json(d["drift"])}


def analyze_session(session: Session, *, params: dict | None = None) -> dict:
    """Analyse one session into its ``analysis.json`` document: :func:`analyze`, as JSON.

    Takes the arguments of :func:`analyze` and returns ``analyze(...).to_json()``: the document
    of ``schemas/analysis.schema.json``, JSON-ready (no NaN; a null value carries its reason in
    the nearest ``reasons`` object), checked against the schema.
    """
    return analyze(session, params=params).to_json()


def _failed_trial(trial: Trial, why: str) -> TrialAnalysis:
    """Keep the row of a trial that could not be analysed, every value empty with the reason."""
    # Read when called, so a metric added to the result object is empty here too.
    names = _metrics_module.METRIC_NAMES
    metrics = {n: None for n in names}
    metrics["delta_v_source"] = None
    metrics["reasons"] = {n: why for n in names}
    return TrialAnalysis(
        trial=trial.id, kind=trial.kind, muscles=trial.muscles, target_deg=trial.target_deg,
        antagonist_ratio=trial.params.get("antagonist_ratio"),
        controller=Values.from_json(trial.controller or None),
        window=Window(None, None, None, trial.log_period_s), metrics=Values(metrics),
        error=why)

"""Fabricated analysis.json documents (INTERFACES.md shape) for the report tests.

Two volunteers: ``V01`` with two legs (right: open loop + three closed-loop trials, one of them
quadriceps + hamstrings; left: open loop + two closed-loop trials, and a document without
``arx``/``replay``/``pi_design``/``recommended``), and a volunteer named
``<script>alert(1)</script>`` whose session has a metric that never settles. Right-leg ``t02`` has a
suspected goniometer slip, a warning with markup in it and a replay on its own fit.
"""

from __future__ import annotations

import importlib
import math
import types

import numpy as np
import pytest

XSS = "<script>alert(1)</script>"
DT = 0.1


def _closed_loop(t, *, target, emd, tau, zeta):
    """Second-order step from rest starting at ``emd``: overshoot exp(-pi zeta / sqrt(1 - zeta^2))."""
    s = np.clip(t - emd, 0.0, None)
    wn = 1.0 / tau
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * s))
    return target * y


def _trajectory(t, angle, command, *, with_replay=True, seed=0):
    rng = np.random.default_rng(seed)
    measured = angle + rng.normal(0, 0.3, angle.size)
    traj = {
        "t_s": [round(float(v), 6) for v in t],
        "angle_deg": measured.tolist(),
        "smoothed_deg": angle.tolist(),
        "command_vpp": command.tolist(),
        "envelope_vpp": (0.95 * command).tolist(),
    }
    traj["angle_deg"][5] = None  # a dropped sample: series may hold nulls
    if with_replay:
        traj["replay_deg"] = (0.97 * angle).tolist()
        traj["recommended_deg"] = np.minimum(angle * 1.02, angle.max()).tolist()
    return traj


def _metrics(**values):
    keys = ("emd_s", "ppm_s", "overshoot_deg", "overshoot_pct", "settling_s", "delta_v_vpp",
            "delta_v_measured_vpp", "delta_v_source", "rise_time_s", "steady_error_deg")
    out = {k: values.get(k) for k in keys}
    out["reasons"] = values.get("reasons", {})
    return out


def _open_loop_trial(trial_id, seed):
    t = np.round(np.arange(-1.0, 10.0 + DT / 2, DT), 6)
    command = np.where((t >= 0) & (t < 5.0), 60.0, 0.0)
    kp, tp, delay = 0.5, 0.9, 0.3
    a = math.exp(-DT / tp)
    nd = int(round(delay / DT))
    u = np.concatenate([np.zeros(nd), command[:-nd]])
    from scipy.signal import lfilter

    angle = lfilter([0.0, kp * (1 - a)], [1.0, -a], u)
    reasons = {k: "not defined for open-loop trials" for k in
               ("ppm_s", "overshoot_deg", "overshoot_pct", "settling_s", "delta_v_vpp",
                "delta_v_measured_vpp", "rise_time_s", "steady_error_deg")}
    return {
        "trial": trial_id, "kind": "open_loop", "muscles": "q", "target_deg": None,
        "antagonist_ratio": 0.0, "controller": None, "log_period_s": DT, "stim_on_s": 1.0,
        "stim_off_s": 6.0, "smoothing": {"model": "cv", "q": 1.0, "r": 0.01, "gaps": []},
        "metrics": _metrics(emd_s=0.35, reasons=reasons),
        "first_order": {"kp_deg_per_v": kp, "tp_s": tp, "delay_s": delay, "fit_pct": 93.5,
                        "kp_rule_deg_per_v": 0.48, "tp_rule_s": 1.1, "reasons": {}},
        "arx": {"na": 1, "nb": 1, "nk": nd + 1, "a": [1.0, -a], "b": [kp * (1 - a)], "dt_s": DT,
                "fit_pct": 91.0, "fit_pred_pct_one_step": 99.2,
                "delay_convention": "nk = total input delay in samples (MATLAB)",
                "validation": {"trial": "t01", "fit_pct": 80.0}, "warnings": []},
        "replay": None,
        "trajectory": _trajectory(t, angle, command, with_replay=False, seed=seed),
    }


def _closed_trial(trial_id, *, kc, tc, muscles="q", target=30.0, emd=0.6, tau=0.8, zeta=0.5,
                  settle=True, seed=1, replay=True, arx=True, ratio=0.0):
    t = np.round(np.arange(-1.0, 20.0 + DT / 2, DT), 6)
    angle = _closed_loop(t, target=target, emd=emd, tau=tau, zeta=zeta)
    command = np.clip(t, 0, None) * 8.0
    command = np.minimum(command, 60.0) + np.clip(t - 5, 0, None) * 0.5
    overshoot = float(angle.max() - target)
    reasons = {} if settle else {"settling_s": "never settles within 5 % of target"}
    tr = {
        "trial": trial_id, "kind": "closed_loop", "muscles": muscles, "target_deg": target,
        "antagonist_ratio": ratio, "controller": {"type": "pi", "kc": kc, "tc": tc},
        "log_period_s": DT, "stim_on_s": 1.0, "stim_off_s": 21.0,
        "smoothing": {"model": "cv", "q": 1.0, "r": 0.01, "gaps": [[3.0, 3.2]]},
        "metrics": _metrics(emd_s=emd, ppm_s=emd + 1.8 * tau, overshoot_deg=round(overshoot, 3),
                            overshoot_pct=round(100 * overshoot / target, 2),
                            settling_s=(emd + 4 * tau) if settle else None,
                            delta_v_vpp=7.5, delta_v_measured_vpp=7.1 if seed % 2 else None,
                            delta_v_source="commanded", rise_time_s=1.1 * tau,
                            steady_error_deg=-0.2,
                            reasons={**reasons, **({} if seed % 2 else
                                                   {"delta_v_measured_vpp": "no scope capture"})}),
        "first_order": {"kp_deg_per_v": 0.55, "tp_s": 1.0, "delay_s": 0.3, "fit_pct": 85.0,
                        "kp_rule_deg_per_v": None, "tp_rule_s": 1.2,
                        "reasons": {"kp_rule_deg_per_v": "10 % level never reached"}},
        "arx": ({"na": 2, "nb": 1, "nk": 3, "a": [1.0, -1.4, 0.5], "b": [0.02], "dt_s": DT,
                 "fit_pct": 88.0, "fit_pred_pct_one_step": 99.1,
                 "delay_convention": "nk = total input delay in samples (MATLAB)",
                 "validation": {"trial": "ol", "fit_pct": 80.0}, "warnings": []} if arx else None),
        "replay": ({"plant": "first_order", "r": 0.97, "rmse_deg": 1.3, "reasons": {}} if replay
                   else None),
        "trajectory": _trajectory(t, angle, command, with_replay=replay, seed=seed),
    }
    return tr


#: A warning with markup in it: the page must show it as text.
SLIP_WARNING = ("suspected goniometer slip at 11.200 s: step -1.43 deg (score -10.1); "
                "metrics read after it are off by the step <b>bold</b>")


def _add_slip(trial):
    """A suspected goniometer slip, its warning and the replay on the trial's own fit."""
    trial["slips"] = [{"t_s": 11.2, "step_deg": -1.43, "score": -10.15}]
    trial["warnings"] = [SLIP_WARNING]
    trial["replay_own"] = {"plant": "first_order", "plant_trial": trial["trial"], "r": 0.995,
                           "rmse_deg": 0.97, "reasons": {}}
    trial["trajectory"]["replay_own_deg"] = (0.99 * np.asarray(trial["trajectory"]["smoothed_deg"])
                                             ).tolist()


def _params():
    return {
        "metrics": {"settling_band": 0.05, "rise_limits": [0.1, 0.9], "emd_hold_s": 0.2,
                    "emd_threshold_deg": 1.0, "settled_hold_s": 5.0},
        "smoothing": {"model": "cv", "q": 1.0, "r": 0.01},
        "identify": {"criterion": "aic", "na": [1, 4], "nb": [1, 4], "nk": [1, 10]},
        "design": {"pm_deg": [45, 90, 5], "wc_tp": [1.5, 4.0, 0.5], "kc_max": 4.0},
        "replay": {"max_vpp": 242.0},
    }


def _doc(volunteer, session, side, trials, *, full=True):
    doc = {
        "schema": "fes-analysis/1", "version": "0.1.0", "volunteer": volunteer,
        "session": session, "joint": "knee", "side": side, "condition": "tetraplegic",
        "params": _params(),
        "plant": {"source_trial": "ol", "kp_deg_per_v": 0.5, "tp_s": 0.9, "delay_s": 0.3,
                  "fit_pct": 93.5, "kp_rule_deg_per_v": 0.48, "tp_rule_s": 1.1,
                  "rule_fit_pct": 80.1, "reasons": {}},
        "trials": trials,
    }
    if full:
        doc["pi_design"] = {"rows": [
            {"pm_deg": 45, "wc": 1.2, "kc": 2.1, "tc": 3.2, "kc_capped": False},
            {"pm_deg": 60, "wc": 0.9, "kc": 1.6, "tc": 4.1, "kc_capped": False},
            {"pm_deg": 90, "wc": 2.4, "kc": 4.0, "tc": 1.2, "kc_capped": True}],
            "excluded": [{"pm_deg": 45, "wc_tp": 4.0, "reason": "needs 90 degrees of lead or more"}]}
        doc["recommended"] = {"kc": 2.5, "tc": 2.0, "criterion": "min settling with overshoot < 10 %",
                              "predicted": {"ppm_s": 3.1, "overshoot_deg": 1.2, "settling_s": 6.0}}
    return doc


def make_docs() -> list[dict]:
    """The fabricated cohort: 3 sessions, 2 volunteers, 13 trials (10 closed loop, one failed)."""
    right = _doc("V01", "2019-05-03_right", "right", [
        _open_loop_trial("ol", 10),
        _closed_trial("t01", kc=2.11, tc=3.20, emd=0.7, tau=0.9, zeta=0.45, seed=1),
        _closed_trial("t02", kc=1.85, tc=6.77, emd=0.9, tau=1.3, zeta=0.6, seed=2),
        _closed_trial("t03", kc=2.15, tc=4.98, muscles="q+i", emd=0.7, tau=1.0, zeta=0.7, seed=3,
                      ratio=0.065),
    ])
    _add_slip(right["trials"][2])
    left = _doc("V01", "2019-05-31_left", "left", [
        _open_loop_trial("ol", 11),
        _closed_trial("t01", kc=2.17, tc=3.01, emd=1.3, tau=1.1, zeta=0.5, seed=4, replay=False,
                      arx=False),
        _closed_trial("t02", kc=2.17, tc=3.01, muscles="q+i", emd=2.1, tau=0.7, zeta=0.3,
                      settle=False, seed=5, replay=False, arx=False),
    ], full=False)
    del left["plant"]
    xss = _doc(XSS, "2019-05-23_right", "right", [
        _open_loop_trial("ol", 12),
        _closed_trial("t01", kc=2.30, tc=2.77, emd=1.6, tau=0.8, zeta=0.4, seed=7),
        _closed_trial("t02", kc=1.62, tc=5.80, emd=2.3, tau=1.2, zeta=0.35, settle=False, seed=8),
        _closed_trial("t03", kc=3.96, tc=1.45, emd=1.2, tau=0.6, zeta=0.4, seed=9),
        _closed_trial("t04", kc=1.78, tc=2.74, muscles="q+i", emd=1.6, tau=0.9, zeta=0.8,
                      seed=11, ratio=0.075),
    ])
    why = "t05.csv:12: angle column is constant (goniometer unplugged?)"
    metric_names = ("emd_s", "ppm_s", "overshoot_deg", "overshoot_pct", "settling_s", "delta_v_vpp",
                    "delta_v_measured_vpp", "rise_time_s", "steady_error_deg")
    xss["trials"].append({
        "trial": "t05", "kind": "closed_loop", "muscles": "q", "target_deg": 30.0,
        "antagonist_ratio": 0.0, "controller": {"type": "pi", "kc": 2.0, "tc": 3.0},
        "log_period_s": DT, "stim_on_s": None, "stim_off_s": None, "error": why,
        "metrics": {**{n: None for n in metric_names}, "delta_v_source": None,
                    "reasons": {n: why for n in metric_names}},
        "first_order": None, "arx": None, "replay": None,
        "trajectory": {"t_s": [], "angle_deg": [], "smoothed_deg": [], "command_vpp": []}})
    xss["failed_trials"] = {"t05": why}
    return [right, left, xss]


def make_run_doc(docs) -> dict:
    sessions = [{"volunteer": d["volunteer"], "session": d["session"],
                 "path": f"/data/{d['volunteer']}/{d['session']}", "status": "ok", "error": None,
                 "stages": {"ingest": 0.4, "analyze": 1.2}, "input_hash": f"sha256:{i:064x}"}
                for i, d in enumerate(docs)]
    sessions.append({"volunteer": "V03", "session": "2019-06-06_left", "path": "/data/V03/x",
                     "status": "failed", "stages": {},
                     "error": "/data/V03/x/t01.csv:17: expected 4 columns, got 3 <b>bold</b>",
                     "input_hash": None})
    return {"version": "0.1.0", "started": "2026-12-13T12:00:00Z",
            "finished": "2026-12-13T12:00:09Z", "sessions": sessions}


@pytest.fixture
def correlation_module():
    """The real correlation module (tests patch it to exercise the table's fallback path)."""
    return importlib.import_module("pipeline.analysis.correlation")


@pytest.fixture(scope="session")
def rendered(tmp_path_factory):
    """Every page of the fabricated cohort, rendered once and written to a folder."""
    from pipeline.report import build_reports, write_pages
    from pipeline.report.tables import correlation_table, trials_table

    docs = make_docs()
    run_doc = make_run_doc(docs)
    trials_df, corr_df = trials_table(docs), correlation_table(docs)
    pages = build_reports(docs, trials_df=trials_df, corr_df=corr_df, run_doc=run_doc)
    folder = tmp_path_factory.mktemp("reports")
    write_pages(folder, pages)
    return types.SimpleNamespace(docs=docs, run_doc=run_doc, trials_df=trials_df,
                                 corr_df=corr_df, pages=pages, folder=folder)


@pytest.fixture
def docs():
    return make_docs()


@pytest.fixture
def run_doc(docs):
    return make_run_doc(docs)


@pytest.fixture(scope="session")
def example_rendered(example_analyzed):
    """The example cohort's reports, rendered by the real stages (ingest, analyze, tables)."""
    from pipeline.report import build_reports, write_pages
    from pipeline.report.tables import correlation_table, trials_table

    out, made = example_analyzed
    sessions, docs = [s for s, _ in made], [d for _, d in made]
    trials_df, corr_df = trials_table(docs), correlation_table(docs)
    pages = build_reports(docs, trials_df=trials_df, corr_df=corr_df)
    write_pages(out / "reports", pages)
    return types.SimpleNamespace(docs=docs, sessions=sessions, trials_df=trials_df,
                                 corr_df=corr_df, pages=pages, folder=out / "reports")

"""First-order fits on the simulator's example cohort against its ground truth (truth.json)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.identify import fit_first_order

KP_RTOL, TP_RTOL, DELAY_ATOL_S = 0.10, 0.15, 0.15


def _truth_first_order(truth: dict, trial_id: str) -> dict | None:
    """The true first-order plant of one trial, wherever truth.json keeps it."""
    trials = truth.get("trials", {})
    entry = trials.get(trial_id) if isinstance(trials, dict) else next(
        (t for t in trials if t.get("id", t.get("trial")) == trial_id), None)
    if entry is None:
        return None
    return entry.get("first_order") or entry.get("plant")


def _open_loop_cases(example_dir):
    if not example_dir.is_dir():
        pytest.fail(f"{example_dir} not generated yet (simulator owner: `make example`)")
    from pipeline.analysis.metrics import stimulation_window
    from pipeline.analysis.smoothing import smooth_angle
    from pipeline.ingest.controller_log import read_controller_log
    from pipeline.session import discover_sessions, read_manifest

    cases = []
    for folder in discover_sessions(example_dir):
        truth_file = folder / "truth.json"
        if not truth_file.is_file():
            continue
        truth = json.loads(truth_file.read_text())
        manifest = read_manifest(folder)
        for trial in manifest.trials:
            if trial.kind != "open_loop":
                continue
            expected = _truth_first_order(truth, trial.id)
            if expected is None:
                continue
            log = read_controller_log(trial.log, manifest.log_format, manifest.goniometer)
            t_on, _ = stimulation_window(log.t_s, log.stim, log.command_vpp)
            window = (t_on - 0.5, t_on)
            quant = (manifest.goniometer or {}).get("deg_per_count", 0.0)
            sm = smooth_angle(log.t_s, log.angle_deg, baseline_window=window,
                              quantisation_deg=quant)
            pre = (log.t_s >= window[0]) & (log.t_s < window[1])
            base = np.median(log.angle_deg[pre]) if pre.any() else np.median(log.angle_deg[:3])
            fit = fit_first_order(log.t_s - t_on, log.command_vpp, sm.angle - base)
            cases.append((f"{folder.name}/{trial.id}", fit, expected))
    if not cases:
        pytest.fail(f"no open-loop trial with a first-order truth in {example_dir}")
    return cases


def test_first_order_fit_recovers_simulator_truth(example_dir):
    cases = _open_loop_cases(example_dir)
    checked, failures = 0, []
    for name, fit, truth in cases:
        kp_t, tp_t, d_t = truth["kp_deg_per_v"], truth["tp_s"], truth["delay_s"]
        e_kp = (fit.kp - kp_t) / kp_t
        e_tp = (fit.tp - tp_t) / tp_t
        e_d = fit.delay - d_t
        print(f"{name}: Kp {fit.kp:.4f} vs {kp_t:.4f} ({100 * e_kp:+.1f} %), Tp {fit.tp:.3f} vs "
              f"{tp_t:.3f} s ({100 * e_tp:+.1f} %), delay {fit.delay:.3f} vs {d_t:.3f} s "
              f"({e_d:+.3f} s), fit {fit.fit_pct:.1f} %; source rule Kp {fit.kp_rule:.4f}, "
              f"Tp {fit.tp_rule:.3f} s, fit {fit.rule_fit_pct:.1f} %"
              f"{'' if truth.get('valid', True) else '  [truth not first order: not checked]'}")
        if not truth.get("valid", True):
            continue
        checked += 1
        if abs(e_kp) > KP_RTOL or abs(e_tp) > TP_RTOL or abs(e_d) > DELAY_ATOL_S:
            failures.append(name)
    assert checked > 0, "no trial whose truth is first order"
    assert not failures, failures

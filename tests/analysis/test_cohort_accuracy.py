"""Metrics on the simulated example cohort against the simulator's ground truth (truth.json).

Each trial's controller log (``pipeline.ingest.read_controller_log``, the noisy, quantised angle
exactly as written) goes through ``stimulation_window`` and ``response_metrics`` with the default
smoothing; the result is compared with the metrics the simulator computed on the noise-free angle.
Tolerances (issue 4): EMD 0.15 s, first passage 0.1 s, overshoot 0.5 deg, settling 0.5 s,
voltage rise 2 V. The worst error per metric is printed (``pytest -s``).
"""

from __future__ import annotations

import json
import math

import pytest

from pipeline.analysis.metrics import response_metrics, stimulation_window

TOLERANCES = {
    "emd_s": 0.15,
    "ppm_s": 0.1,
    "overshoot_deg": 0.5,
    "settling_s": 0.5,
    "delta_v_vpp": 2.0,
}


def _truth_trials(truth: dict) -> dict[str, dict]:
    """Trial id -> metrics dict, for the layouts a per-session truth.json may use."""
    trials = truth.get("trials")
    if isinstance(trials, dict):
        items = trials.items()
    elif isinstance(trials, list):
        items = ((t.get("id", t.get("trial")), t) for t in trials if isinstance(t, dict))
    else:
        return {}
    out = {}
    for key, entry in items:
        metrics = entry.get("metrics", entry) if isinstance(entry, dict) else None
        if key is not None and isinstance(metrics, dict) and "emd_s" in metrics:
            out[str(key)] = metrics
    return out


def _sessions(example_dir):
    if not example_dir.is_dir():
        pytest.skip(f"example cohort not generated yet ({example_dir} missing; `make example`)")
    try:
        from pipeline.ingest import read_controller_log
        from pipeline.session import discover_sessions, read_manifest
    except ImportError as exc:
        pytest.skip(f"ingest/session readers not available yet: {exc}")
    found = []
    for folder in discover_sessions(example_dir):
        truth_path = folder / "truth.json"
        if not truth_path.is_file():
            continue
        truth = _truth_trials(json.loads(truth_path.read_text()))
        if truth:
            found.append((read_manifest(folder), truth))
    if not found:
        pytest.skip(f"no session under {example_dir} has a truth.json with per-trial metrics")
    return found, read_controller_log


def test_metrics_match_simulator_truth(example_dir):
    sessions, read_controller_log = _sessions(example_dir)
    worst: dict[str, tuple[float, str]] = {name: (0.0, "") for name in TOLERANCES}
    failures = []
    for manifest, truth in sessions:
        log_format = manifest.log_format
        gonio = manifest.goniometer or {}
        quant = gonio.get("deg_per_count", 0.0) if log_format.get("angle_unit") == "counts" else 0.0
        for trial in manifest.trials:
            expected = truth.get(trial.id)
            if expected is None:
                continue
            log = read_controller_log(trial.log, log_format, manifest.goniometer)
            on, off = stimulation_window(log.t_s, log.stim, log.command_vpp)
            m = response_metrics(
                log.t_s,
                log.angle_deg,
                log.command_vpp,
                trial.target_deg,
                on,
                off,
                kind=trial.kind,
                smoothing={"quantisation_deg": quant},
            )
            names = ["emd_s"] if trial.kind == "open_loop" else list(TOLERANCES)
            where = f"{manifest.name}/{trial.id}"
            for name in names:
                want, got = expected.get(name), getattr(m, name)
                if want is None and got is None:
                    continue
                if want is None or got is None:
                    failures.append(
                        f"{where} {name}: truth {want}, measured {got} ({m.reasons.get(name)})"
                    )
                    continue
                err = abs(got - want)
                if err > worst[name][0]:
                    worst[name] = (err, where)
                if not err <= TOLERANCES[name]:
                    failures.append(f"{where} {name}: truth {want:.3f}, measured {got:.3f}")
    print("\nworst absolute error per metric (tolerance):")
    for name, (err, where) in worst.items():
        print(f"  {name:15s} {err:7.3f}  ({TOLERANCES[name]})  {where}")
    assert not failures, "\n".join(failures)
    assert any(math.isfinite(err) and where for err, where in worst.values())

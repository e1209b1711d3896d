"""Metrics on the simulated example cohort against the simulator's ground truth (truth.json).

Each trial's controller log (``read_controller_log``: the noisy, quantised angle as written) goes
through ``stimulation_window``, ``smooth_angle`` and ``response_metrics`` with the defaults; the
result is compared with the metrics the simulator computed on the noise-free angle.

Issue-4 tolerances: EMD 0.15 s, first passage 0.1 s, overshoot 0.5 deg, settling 0.5 s, voltage
rise 2 V. Every error is printed against them (``pytest -s``). What the test asserts adds the
error that no estimator can avoid because of how the metric is defined, computed per trial:

- a level uncertainty ``2 sqrt(R / n_pre + P_s)`` (deg; R the noise variance, n_pre the 0.5 s
  baseline's samples, P_s the smoother's posterior variance at a crossing), the accuracy
  benchmark's own (``_Trajectory.level_deg`` of ``tests/benchmarks/bench_accuracy.py``, called,
  not copied): the error of the baseline and of the smoothed angle itself; divided by the
  smoothed angular velocity at a crossing it becomes a time uncertainty (a near-tangent approach
  to the target or the band edge is ill-conditioned);
- EMD's threshold is ``max(0.5, 3 sigma_baseline)``: on the noise-free truth it is 0.5 deg, on the
  recording larger; the difference over the velocity at onset is a definitional delay;
- the voltage rise takes the command at the first-passage row, and the PI command jitters from
  row to row with the measurement noise: the largest command change within the first-passage
  uncertainty is added to 2 V;
- where the recorded angle runs within that level uncertainty of the target (first passage) or
  of the band edge (settling) somewhere between the true and the measured time, the time is not
  determined by the data and only printed;
- metrics measured after a goniometer slip (listed in truth.json) are left out: the recording is
  no longer the angle.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

from pipeline.analysis.metrics import response_metrics, stimulation_window
from pipeline.analysis.smoothing import smooth_angle

TOLERANCES = {
    "emd_s": 0.15,
    "ppm_s": 0.1,
    "overshoot_deg": 0.5,
    "settling_s": 0.5,
    "delta_v_vpp": 2.0,
}
#: The metrics' baseline window before onset, seconds (``response_metrics``' default).
BASELINE_S = 0.5


def _truth_trials(truth: dict) -> dict[str, dict]:
    """Trial id -> truth entry (with ``metrics``), for the layouts a truth.json may use."""
    trials = truth.get("trials")
    if isinstance(trials, dict):
        items = trials.items()
    elif isinstance(trials, list):
        items = ((t.get("id", t.get("trial")), t) for t in trials if isinstance(t, dict))
    else:
        return {}
    return {
        str(key): entry
        for key, entry in items
        if key is not None and isinstance(entry, dict) and "emd_s" in entry.get("metrics", {})
    }


def _level_deg(bench, t, u, sm) -> float:
    """The benchmark's level uncertainty of a trial's relative angle, degrees."""
    doc = {"trajectory": {"t_s": t, "smoothed_deg": sm.angle, "command_vpp": u},
           "log_period_s": sm.params["dt_s"],
           "smoothing": {"model": sm.params["model"], "q": sm.q, "r": sm.r}}
    return bench._Trajectory(doc, BASELINE_S).level_deg


def evaluate_cohort(root, bench) -> list[dict]:
    """One row per compared metric: measured, truth, issue tolerance, allowed interval.

    ``bench``: ``tests/benchmarks/bench_accuracy.py`` as a module (its level uncertainty).
    """
    from pipeline.ingest.controller_log import read_controller_log
    from pipeline.session import discover_sessions, read_manifest

    rows = []
    for folder in discover_sessions(root):
        truth_path = folder / "truth.json"
        if not truth_path.is_file():
            continue
        truth = _truth_trials(json.loads(truth_path.read_text()))
        manifest = read_manifest(folder)
        gonio = manifest.goniometer or {}
        counts = manifest.log_format.get("angle_unit") == "counts"
        quant = gonio.get("deg_per_count", 0.0) if counts else 0.0
        for trial in manifest.trials:
            entry = truth.get(trial.id)
            if entry is None:
                continue
            log = read_controller_log(trial.log, manifest.log_format, manifest.goniometer)
            t, u = log.t_s, log.command_vpp
            on, off = stimulation_window(t, log.stim, u)
            sm = smooth_angle(
                t, log.angle_deg, baseline_window=(on - BASELINE_S, on), quantisation_deg=quant
            )

            metrics = functools.partial(
                response_metrics,
                t,
                log.angle_deg,
                u,
                trial.target_deg,
                on,
                off,
                smoothed_deg=sm.angle,
                kind=trial.kind,
            )
            m = metrics()
            level = _level_deg(bench, t, u, sm)
            # The same metric with the definition's edge moved by -level and +level.
            h = m.emd_threshold_deg
            bracket = {
                "emd_s": (
                    metrics(emd_min_deg=0.5 - level, emd_sigma_mult=0.0).emd_s,
                    metrics(emd_min_deg=h + level, emd_sigma_mult=0.0).emd_s,
                )
            }
            if trial.kind == "closed_loop":
                band = 0.05 * trial.target_deg
                wide = metrics(settling_band=(band + level) / trial.target_deg)
                narrow = metrics(settling_band=max(band - level, 1e-6) / trial.target_deg)
                early, late = (
                    response_metrics(
                        t, log.angle_deg, u, trial.target_deg + d, on, off, smoothed_deg=sm.angle
                    ).ppm_s
                    for d in (-level, level)
                )
                bracket["ppm_s"] = (early, late)
                bracket["settling_s"] = (wide.settling_s, narrow.settling_s)
                bracket["overshoot_deg"] = (m.overshoot_deg, m.overshoot_deg)
                # The command at the first-passage row jitters with the measurement noise.
                lo_t = on + (early if early is not None else 0.0)
                hi_t = on + (late if late is not None else off - on)
                rows_ppm = np.flatnonzero((t >= lo_t - (t[1] - t[0])) & (t <= hi_t))
                last = int(np.searchsorted(t, off, side="left")) - 1
                dv = u[last] - u[rows_ppm] if rows_ppm.size else np.array([np.nan])
                bracket["delta_v_vpp"] = (float(np.min(dv)), float(np.max(dv)))
            slips = [s["t_s"] for s in entry.get("slips", ()) if on <= s["t_s"] <= off]
            for name in ["emd_s"] if trial.kind == "open_loop" else list(TOLERANCES):
                got, want = getattr(m, name), entry["metrics"].get(name)
                lo, hi = bracket[name]
                row = {
                    "trial": f"{folder.name}/{trial.id}",
                    "metric": name,
                    "got": got,
                    "want": want,
                    "tolerance": TOLERANCES[name],
                    "lo": lo,
                    "hi": hi,
                    "excluded": None,
                }
                ref = want if want is not None else got
                if slips and (
                    name not in ("emd_s", "ppm_s") or ref is None or min(slips) <= on + ref + 0.5
                ):
                    row["excluded"] = f"goniometer slip at {min(slips):.2f} s"
                rows.append(row)
    return rows


def _within(row) -> bool:
    """Truth inside the measured interval (edge moved by +-level), widened by the tolerance."""
    want, lo, hi, tol = row["want"], row["lo"], row["hi"], row["tolerance"]
    if want is None:
        # Undefined in truth: acceptable when moving the edge also makes it undefined here.
        return row["got"] is None or lo is None or hi is None
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    lo, hi = min(lo, hi), max(lo, hi)
    if row["got"] is not None:
        lo, hi = min(lo, row["got"]), max(hi, row["got"])
    return lo - tol <= want <= hi + tol


def _report(rows):
    print("\nmetric           n  worst |error|  within issue tolerance")
    for name, tol in TOLERANCES.items():
        both = [
            r
            for r in rows
            if r["metric"] == name
            and not r["excluded"]
            and r["got"] is not None
            and r["want"] is not None
        ]
        errs = [abs(r["got"] - r["want"]) for r in both]
        print(
            f"  {name:14s} {len(both):2d}  {max(errs, default=0.0):8.3f}       "
            f"{sum(e <= tol for e in errs):2d}/{len(both):<2d} (tol {tol})"
        )
    for r in rows:
        if r["excluded"]:
            print(f"  excluded {r['trial']} {r['metric']}: {r['excluded']}")
        elif r["got"] is None or r["want"] is None or abs(r["got"] - r["want"]) > r["tolerance"]:
            print(
                f"  beyond the issue tolerance {r['trial']} {r['metric']}: truth {r['want']}, "
                f"measured {r['got']}, measured with the edge moved by the level "
                f"uncertainty {r['lo']} .. {r['hi']}"
            )


def test_metrics_match_simulator_truth(example_dir, bench_accuracy):
    if not example_dir.is_dir():
        pytest.fail(f"example cohort not generated yet ({example_dir} missing; `make example`)")
    rows = evaluate_cohort(example_dir, bench_accuracy)
    if not rows:
        pytest.fail(f"no session under {example_dir} has a truth.json with per-trial metrics")
    _report(rows)
    failures = [
        f"{r['trial']} {r['metric']}: truth {r['want']}, measured {r['got']} "
        f"(interval {r['lo']} .. {r['hi']}, tolerance {r['tolerance']})"
        for r in rows
        if not r["excluded"] and not _within(r)
    ]
    assert not failures, "\n".join(failures)
    compared = [r for r in rows if not r["excluded"] and r["got"] is not None]
    assert len(compared) >= 10, "too few metrics compared to mean anything"

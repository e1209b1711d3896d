"""Accuracy regression: the whole analysis against the simulator's truth on three sessions.

Three sessions of the souza2019 cohort (V01's two legs and V02: 15 closed-loop trials and 3
open-loop tests; a session's files depend only on its definition and the seed, so these are the
same sessions as in the full cohort of ``tests/benchmarks/bench_accuracy.py``) are simulated into
a temporary folder, ingested to MCAP, read back and analysed (``analyze_session``), and every
trial is compared with ``truth.json`` by the benchmark's own comparison (one definition of the
errors and of their causes).

Asserted, per comparison, the issue tolerances (EMD 0.15 s, first passage 0.1 s, overshoot 0.5 deg,
settling 0.5 s, voltage rise 2 V; Kp 10 %, Tp 15 %, delay 0.15 s on the open-loop tests the truth
marks first order): an error beyond its tolerance, or a metric measured on one side only, must have
a cause the data prove (``docs/ACCURACY.md``): a goniometer slip listed in truth.json, a crossing
whose re-measurement with the definition's edge moved by -+ the level uncertainty of our relative
angle (the baseline's error and the smoother's posterior SD at the crossing) spans the truth, an EMD threshold that differs from the truth's, or a voltage rise that follows the first
passage's held command. The measured voltage rise (no issue tolerance; its 2 V review threshold)
must have one too: a slip, or our own bursts that, put at the electrode's burst times, give the
truth's rise (the capture's clock, or where the first passage falls among the bursts).
Anything else fails. The worst error per metric is printed (``-s``).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline._io import dump_json
from pipeline.analyze import analyze_session
from pipeline.ingest import ingest_session
from pipeline.session import read_manifest
from pipeline.simulate.cohorts import souza2019_protocol, write_sessions
from pipeline.store import read_session

SEED = 3
SESSIONS = (("V01", "2019-05-03_right"), ("V01", "2019-05-31_left"), ("V02", "2019-05-23_right"))


@pytest.fixture(scope="module")
def comparison(tmp_path_factory, bench_accuracy):
    bench = bench_accuracy
    tmp = tmp_path_factory.mktemp("accuracy")
    root, out = tmp / "cohort", tmp / "out"
    # The cohort's default law (the twin's calibrated ISA law, docs/simulation.md), which the
    # manifests state and the analysis replays; the I-P legs, refitted whenever that law is
    # searched again, are not what the benchmark measures.
    wanted = [s for s in souza2019_protocol() if (s.volunteer, s.name) in SESSIONS]
    assert len(wanted) == len(SESSIONS), "souza2019 protocol no longer has these sessions"
    for folder in write_sessions(wanted, root, seed=SEED, cohort="souza2019"):
        manifest = read_manifest(folder)
        mcap = out / "mcap" / manifest.volunteer / f"{manifest.name}.mcap"
        mcap.parent.mkdir(parents=True, exist_ok=True)
        ingest_session(manifest, mcap)
        doc = analyze_session(read_session(mcap))
        target = out / "analysis" / manifest.volunteer / f"{manifest.name}.json"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(dump_json(doc), encoding="utf-8")
    rows, extras = bench.compare_cohort(root, out)
    return bench, rows, extras


def test_every_error_beyond_tolerance_has_a_proven_cause(comparison):
    bench, rows, extras = comparison
    summary = bench.summarize(rows)
    print()
    print(bench.format_report(summary, extras))
    for r in rows:
        if r.cause:
            print(f"  {r.metric} {r.trial}: truth {bench._fmt(r.truth)}, ours "
                  f"{bench._fmt(r.ours)}: {r.cause} ({r.detail})")
    # The measured voltage rise has no issue tolerance, but its review threshold (2 V) is held
    # to the same standard since its burst-timing causes are proven (capture clock, follows ppm).
    unexplained = [r for r in rows if r.cause == "unexplained" and r.metric in bench.TOLERANCES
                   and (bench.TOLERANCES[r.metric] is not None
                        or r.metric == "delta_v_measured_vpp")]
    assert not unexplained, "\n".join(
        f"{r.trial} {r.metric}: truth {r.truth}, ours {r.ours} (ours None: {r.reason})"
        for r in unexplained)


def test_comparison_covers_the_sessions(comparison):
    """Guards the test above against passing on nothing: every trial compared, all metrics."""
    bench, rows, extras = comparison
    assert sum(e["kind"] == "closed_loop" for e in extras) == 15
    assert sum(e["kind"] == "open_loop" for e in extras) == 3
    summary = bench.summarize(rows)
    # settling: V02's tests 8 and 11 miss their target on the twin (undefined on both sides)
    least = {"settling_s": 12}
    for metric in ("emd_s", "ppm_s", "overshoot_deg", "settling_s", "delta_v_vpp"):
        assert summary[metric]["n_compared"] >= least.get(metric, 8), (metric, summary[metric])
    assert summary["kp_deg_per_v"]["n_compared"] >= 2


def test_typical_errors_are_far_inside_the_tolerances(comparison):
    """Medians: a systematic bias (a shifted onset, a wrong baseline, a truth defined apart from
    the recording, as the EMD threshold was: docs/ACCURACY.md) moves every trial."""
    bench, rows, _ = comparison
    summary = bench.summarize(rows)
    for metric, tol in bench.TOLERANCES.items():
        # Optional metrics (OPTIONAL_METRICS) are scored only where truth.json has them.
        if tol is None or (metric in bench.OPTIONAL_METRICS and metric not in summary):
            continue
        median = summary[metric]["no_slip"]["median"]
        assert median is not None and median <= tol / 3, (metric, median, tol)


def test_open_loop_plants_and_replay(comparison):
    bench, rows, extras = comparison
    fits = [r for r in rows if r.metric in bench.FIT_METRICS and r.cause != "slip"]
    assert fits
    for r in fits:
        assert r.error <= bench.TOLERANCES[r.metric], r
    replay_r = np.array([e["replay_r"] for e in extras if e["kind"] == "closed_loop"], float)
    assert np.all(np.isfinite(replay_r))
    # Regression floor, not issue 6's r > 0.95 per trial (14 of these 15 reach it on the
    # seventh-round twin under its ISA law, median 0.990, min 0.934; 13 on the sixth:
    # docs/ACCURACY.md, "Identification").
    assert np.median(replay_r) > 0.95, replay_r

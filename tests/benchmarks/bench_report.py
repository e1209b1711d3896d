"""Report and Rerun stages: the bulk paths against their one-at-a-time baselines.

1. ``correlation_table`` of 120 closed-loop trials (7,140 pairs) through the vectorised
   ``pairwise_correlations`` vs the same table pair by pair with ``trial_correlation`` (equal r
   checked to 1e-9).
2. A 20,000-sample series written to an .rrd with one ``send_columns`` call (what
   ``write_session_recording`` does) vs per-sample ``set_time`` + ``log`` on a RecordingStream.

Prints, never asserts a time. Run with ``make bench`` or ``python tests/benchmarks/bench_report.py``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import rerun as rr
from _util import wall_time

from pipeline.analysis import correlation
from pipeline.report.tables import correlation_table

N_TRIALS, N_SAMPLES, DT = 120, 20_000, 0.1


def _docs(n_trials: int) -> list[dict]:
    rng = np.random.default_rng(0)
    t = np.round(np.arange(-1.0, 30.0, DT), 6)
    trials = []
    for i in range(n_trials):
        tau = rng.uniform(0.5, 1.5)
        y = 30 * (1 - np.exp(-np.clip(t - rng.uniform(0.3, 2.0), 0, None) / tau))
        trials.append({"trial": f"t{i:03d}", "kind": "closed_loop",
                       "trajectory": {"t_s": t.tolist(),
                                      "smoothed_deg": (y + rng.normal(0, 0.2, t.size)).tolist()}})
    return [{"volunteer": "V01", "session": "s", "trials": trials}]


def run() -> dict:
    docs = _docs(N_TRIALS)
    fast_s, fast = wall_time(lambda: correlation_table(docs))
    matrix = correlation.pairwise_correlations
    try:
        del correlation.pairwise_correlations
        slow_s, slow = wall_time(lambda: correlation_table(docs))
    finally:
        correlation.pairwise_correlations = matrix
    assert np.allclose(fast["r"], slow["r"], rtol=1e-9, atol=1e-12)

    t = np.arange(N_SAMPLES) * 0.01
    y = np.sin(t)
    with tempfile.TemporaryDirectory() as tmp:
        def bulk():
            rec = rr.RecordingStream("bench", recording_id="bulk")
            rec.save(Path(tmp) / "bulk.rrd")
            rec.send_columns("/y", indexes=[rr.TimeColumn("time", duration=t)],
                             columns=rr.Scalars.columns(scalars=y))
            rec.flush()
            rec.disconnect()

        def per_sample():
            rec = rr.RecordingStream("bench", recording_id="loop")
            rec.save(Path(tmp) / "loop.rrd")
            for ti, yi in zip(t, y, strict=True):
                rec.set_time("time", duration=float(ti))
                rec.log("/y", rr.Scalars(float(yi)))
            rec.flush()
            rec.disconnect()

        bulk_s, _ = wall_time(bulk)
        loop_s, _ = wall_time(per_sample)
    return {"corr_fast_s": fast_s, "corr_slow_s": slow_s, "corr_ratio": slow_s / fast_s,
            "pairs": len(fast), "rrd_bulk_s": bulk_s, "rrd_loop_s": loop_s,
            "rrd_ratio": loop_s / bulk_s}


def test_bench_report():
    r = run()
    print(f"\ncorrelation_table, {N_TRIALS} trials ({r['pairs']} pairs): vectorised "
          f"{r['corr_fast_s'] * 1e3:.0f} ms vs pair by pair {r['corr_slow_s'] * 1e3:.0f} ms: "
          f"{r['corr_ratio']:.1f}x; rerun {N_SAMPLES} samples: send_columns "
          f"{r['rrd_bulk_s'] * 1e3:.0f} ms vs per-sample log {r['rrd_loop_s'] * 1e3:.0f} ms: "
          f"{r['rrd_ratio']:.0f}x")


if __name__ == "__main__":
    test_bench_report()

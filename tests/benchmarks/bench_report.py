"""Report and Rerun stages: the bulk paths against their one-at-a-time baselines.

1. ``correlation_table`` of 120 closed-loop trials (7,140 pairs) through the vectorised
   ``pairwise_correlations`` vs the same table pair by pair with ``trial_correlation`` (equal r
   checked to 1e-9).
2. A 20,000-sample series written to an .rrd with one ``send_columns`` call (what
   ``write_session_recording`` does) vs per-sample ``set_time`` + ``log`` on a RecordingStream.
3. The report stage assembling the pages of the report tests' cohort (3 sessions, 13 trials) from
   the figures stage's output vs rendering the same pages with their session figures inline (what
   the report stage did before the figures stage); the figures stage's time is printed beside.
4. ``fig_to_data_uri`` (one Agg draw, one PNG encode) vs ``savefig`` then dropping the alpha
   channel by decoding and re-encoding the PNG (the previous renderer), on the overlay figure.

Prints, never asserts a time. Run with ``make bench`` or ``python tests/benchmarks/bench_report.py``.
"""

from __future__ import annotations

import base64
import importlib.util
import io
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
import rerun as rr
from _util import wall_time
from PIL import Image

from pipeline.analysis import cohort, correlation
from pipeline.report import build_reports, figures
from pipeline.report.session_view import session_label
from pipeline.report.tables import correlation_table, trials_table

N_TRIALS, N_SAMPLES, DT = 120, 20_000, 0.1


def _docs(n_trials: int) -> list[dict]:
    rng = np.random.default_rng(0)
    t = np.round(np.arange(-1.0, 30.0, DT), 6)
    trials = []
    for i in range(n_trials):
        tau = rng.uniform(0.5, 1.5)
        y = 30 * (1 - np.exp(-np.clip(t - rng.uniform(0.3, 2.0), 0, None) / tau))
        smoothed = (y + rng.normal(0, 0.2, t.size)).tolist()
        trials.append({"trial": f"t{i:03d}", "kind": "closed_loop", "muscles": "q",
                       "log_period_s": DT, "stim_on_s": 1.0, "stim_off_s": 31.0,
                       "target_deg": 30.0,
                       "trajectory": {"t_s": t.tolist(), "angle_deg": smoothed,
                                      "smoothed_deg": smoothed,
                                      "command_vpp": [0.0] * t.size}})
    # the members the typed document requires (pipeline.document.SessionAnalysis)
    return [{"volunteer": "V01", "session": "s", "joint": "knee", "side": "right",
             "trials": trials}]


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


def _report_fixture_docs() -> list[dict]:
    """The report tests' fabricated cohort (tests/report/conftest.py), loaded by path."""
    path = Path(__file__).resolve().parent.parent / "report" / "conftest.py"
    spec = importlib.util.spec_from_file_location("report_fixtures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.make_docs()


def _savefig_reencode(fig) -> str:
    """The previous renderer: savefig to PNG, decode, drop alpha, encode again."""
    buf = io.BytesIO()
    with matplotlib.rc_context({"text.parse_math": False}):
        fig.savefig(buf, format="png", dpi=figures.MAX_DPI, facecolor="white")
    fig.clear()
    image = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    out = io.BytesIO()
    image.save(out, format="PNG")
    return "data:image/png;base64," + base64.b64encode(out.getvalue()).decode("ascii")


def run_assembly() -> dict:
    """Pages from the figures stage's output vs pages rendering their session figures inline."""
    docs = _report_fixture_docs()
    trials, corr = trials_table(docs), correlation_table(docs)
    closed = trials[trials["kind"] == "closed_loop"]
    tables = {"trials_df": trials, "corr_df": corr, "trends_df": cohort.cohort_trends(closed),
              "groups_df": cohort.group_medians(closed)}
    stage_s, figs = wall_time(lambda: {
        (d["volunteer"], d["session"]): figures.session_figures(d, label=session_label(d))
        for d in docs})
    assemble_s, pages = wall_time(lambda: build_reports(docs, figures=figs, **tables))
    inline_s, inline = wall_time(lambda: build_reports(docs, **tables))
    assert set(pages) == set(inline)
    trial = docs[0]["trials"]
    new_s, _ = wall_time(lambda: figures.fig_to_data_uri(figures.overlay_figure(trial, title="x")),
                         repeats=3)
    old_s, _ = wall_time(lambda: _savefig_reencode(figures.overlay_figure(trial, title="x")),
                         repeats=3)
    return {"sessions": len(docs), "figures_stage_s": stage_s, "assemble_s": assemble_s,
            "inline_s": inline_s, "assembly_ratio": inline_s / assemble_s,
            "uri_new_s": new_s, "uri_old_s": old_s, "uri_ratio": old_s / new_s}


def test_bench_report():
    a = run_assembly()
    print(f"\nreport stage, {a['sessions']} sessions: assembled from the figures stage "
          f"{a['assemble_s']:.1f} s vs session figures rendered inline {a['inline_s']:.1f} s: "
          f"{a['assembly_ratio']:.1f}x (the figures stage itself: {a['figures_stage_s']:.1f} s, "
          f"per session and parallel in a run); overlay PNG: one draw and encode "
          f"{a['uri_new_s'] * 1e3:.0f} ms vs savefig + re-encode {a['uri_old_s'] * 1e3:.0f} ms: "
          f"{a['uri_ratio']:.1f}x")
    r = run()
    print(f"\ncorrelation_table, {N_TRIALS} trials ({r['pairs']} pairs): vectorised "
          f"{r['corr_fast_s'] * 1e3:.0f} ms vs pair by pair {r['corr_slow_s'] * 1e3:.0f} ms: "
          f"{r['corr_ratio']:.1f}x; rerun {N_SAMPLES} samples: send_columns "
          f"{r['rrd_bulk_s'] * 1e3:.0f} ms vs per-sample log {r['rrd_loop_s'] * 1e3:.0f} ms: "
          f"{r['rrd_ratio']:.0f}x")


if __name__ == "__main__":
    test_bench_report()

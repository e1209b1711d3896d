"""The accuracy benchmark's burst-timing causes of a measured voltage rise, on known answers.

``capture clock`` and ``follows ppm`` (``_burst_timing_cause`` in
``tests/benchmarks/bench_accuracy.py``, docs/ACCURACY.md) re-read our own burst amplitudes at the
electrode's burst times. Synthetic bursts at 50 Hz whose amplitude steps from 100 to 85 Vpp at
burst 50 and ends at 120 Vpp: the truth reads burst 49 at its first passage (2 ms before burst 50),
so its rise is 120 - 100 = 20 V; a capture 9 ms early (plus 1 ms of onset sample) reads burst 50,
35 V. The rule must name the clock there, and refuse where our amplitudes are not the electrode's,
where the alignment is off by more than ``CAPTURE_CLOCK_MAX_S``, or where only the truth's first
passage reproduces the truth (``follows ppm``).
"""

from __future__ import annotations

import numpy as np
import pytest

HZ = 50.0
ON_S, OFF_S = 1.0, 4.0
FIRST_S = 1.02  # the electrode's first burst (20 ms latency)
TRUE_OFFSET_S = 1.05


def _electrode():
    """Electrode burst times (trial clock) and amplitudes: 100, 85 from burst 50, 120 at the end."""
    # From the latency on to the end of stimulation plus the latency (the last at 4.00 s), as
    # the stimulator emits them; the truth reads the one at 3.98 s, before the end.
    tb = FIRST_S + np.arange(150) / HZ
    vpp = np.where(np.arange(tb.size) < 50, 100.0, 85.0)
    vpp[-2:] = 120.0  # the last log row's command
    return tb, vpp


def _capture(bench, clock_s, vpp=None, onset_early_s=0.001):
    tb, true_vpp = _electrode()
    return bench._Capture(t_s=tb + clock_s - onset_early_s,
                          vpp=true_vpp if vpp is None else vpp, end_s=OFF_S + 0.5 + clock_s,
                          our_offset_s=TRUE_OFFSET_S + clock_s, true_offset_s=TRUE_OFFSET_S,
                          first_burst_s=FIRST_S, burst_hz=HZ, silence_periods=2.5)


def _ours(cap, t_ppm_s):
    """Our rise as the analysis reads it from ``cap`` on our clock."""
    from pipeline.analysis.metrics import _held_difference
    from pipeline.ingest.envelope import held_envelope

    ht, hv = held_envelope(cap.t_s, cap.vpp, burst_hz=HZ, end_s=cap.end_s, silence_periods=2.5)
    return _held_difference(ht, hv, t_ppm_s, OFF_S, "envelope", {}, "delta_v_measured_vpp")


def _classified(bench, cap, ppm_truth_s, ppm_ours_s, truth=20.0):
    ppm = bench.Comparison("V/s/t01", "closed_loop", "ppm_s", ppm_truth_s, ppm_ours_s)
    ours = _ours(cap, ON_S + ppm_ours_s)
    c = bench.Comparison("V/s/t01", "closed_loop", "delta_v_measured_vpp", truth, ours)
    return bench._classify(c, None, {}, 30.0, [], ON_S, OFF_S, {"ppm_s": ppm},
                           capture=lambda: cap)


T_PPM = _electrode()[0][50] - 0.002 - ON_S  # 2 ms before the step burst, from onset


def test_a_capture_early_by_one_burst_phase_is_the_capture_clock(bench_accuracy):
    bench = bench_accuracy
    cap = _capture(bench, -0.009)
    assert _ours(cap, ON_S + T_PPM) == pytest.approx(35.0)  # reads the 85 V burst
    r = _classified(bench, cap, T_PPM, T_PPM)
    assert r.error == pytest.approx(15.0)
    assert r.cause == "capture clock", r
    assert "-9.0 ms" in r.detail and "20.000 V at our first passage" in r.detail


def test_amplitudes_that_are_not_the_electrodes_stay_unexplained(bench_accuracy):
    bench = bench_accuracy
    _, vpp = _electrode()
    vpp = vpp.copy()
    vpp[49] = 95.0  # our burst 49 reads 5 V low: re-read on the electrode's clock gives 25 V
    r = _classified(bench, _capture(bench, -0.009, vpp=vpp), T_PPM, T_PPM)
    assert r.cause == "unexplained", r


def test_an_alignment_beyond_the_limit_is_not_the_capture_clock(bench_accuracy):
    bench = bench_accuracy
    clock = -(bench.CAPTURE_CLOCK_MAX_S + 0.005)
    cap = _capture(bench, clock)
    assert _ours(cap, ON_S + T_PPM) != pytest.approx(20.0)
    assert _classified(bench, cap, T_PPM, T_PPM).cause == "unexplained"
    # the same re-read within the limit would have named it
    assert _classified(bench, _capture(bench, -bench.CAPTURE_CLOCK_MAX_S + 0.005), T_PPM,
                       T_PPM).cause == "capture clock"


def test_a_first_passage_two_bursts_late_follows_ppm(bench_accuracy):
    bench = bench_accuracy
    cap = _capture(bench, 0.0)
    r = _classified(bench, cap, T_PPM, T_PPM + 0.04)  # ours on burst 51 (85 V)
    assert r.ours == pytest.approx(35.0)
    assert r.cause == "follows ppm", r
    assert "first-passage error 0.040 s" in r.detail


def test_within_tolerance_is_not_classified(bench_accuracy):
    bench = bench_accuracy
    r = _classified(bench, _capture(bench, 0.0), T_PPM, T_PPM)
    assert r.error == pytest.approx(0.0) and r.cause is None

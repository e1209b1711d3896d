"""align_capture recovers a known clock offset between a capture and its log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.ingest.align import Alignment, align_capture
from pipeline.ingest.envelope import Envelope
from pipeline.ingest.model import ControllerLog

BURST_S = 0.02


def make_log(t_s, command_vpp, *, with_stim=True):
    n = t_s.size
    return ControllerLog(
        path=Path("log.csv"), t_s=t_s, angle_deg=np.zeros(n), angle_raw=None,
        command_vpp=command_vpp, antagonist_vpp=None, setpoint_deg=None,
        stim=(command_vpp > 0) if with_stim else None, line=np.arange(2, n + 2), sep=",",
        decimal=".")


def bursts_of(log, *, offset_s, span_trial_s, scale=0.9, phase_s=0.007, noise_vpp=0.0, seed=0):
    """The envelope the scope would measure: one burst per 20 ms at the held command amplitude.

    Trial time of burst k is ``phase_s + k * BURST_S``; the capture clock is the trial clock minus
    ``offset_s`` (so ``offset_s`` is the answer align_capture must give).
    """
    rng = np.random.default_rng(seed)
    s = phase_s + BURST_S * np.arange(int(log.t_s[-1] / BURST_S))
    row = np.searchsorted(log.t_s, s, side="right") - 1
    amp = np.where(row >= 0, log.command_vpp[np.maximum(row, 0)], 0.0) * scale
    keep = (amp > 0) & (s >= span_trial_s[0]) & (s <= span_trial_s[1])
    vpp = np.abs(amp[keep] + rng.normal(0.0, noise_vpp, keep.sum()))
    t = s[keep] - offset_s
    return Envelope(t, vpp, t + 0.005, (span_trial_s[0] - offset_s, span_trial_s[1] - offset_s), 0.0)


def open_loop(period_s=0.1):
    t = np.arange(0.0, 10.0, period_s)
    return make_log(t, np.where((t >= 1.0) & (t < 6.0), 150.0, 0.0))


def closed_loop(period_s=0.02):
    t = np.arange(0.0, 30.0, period_s)
    # PI-like command: rises, overshoots, wanders; off after 28 s.
    u = np.clip(12.0 * (t - 2.0) * np.exp(-(t - 2.0) / 6.0) + 8.0 * np.sin(0.7 * t), 0.0, 242.0)
    return make_log(t, np.where((t >= 2.0) & (t < 28.0), np.round(u, 1), 0.0))


@pytest.mark.parametrize("true_offset", [1.0123, -0.35, 7.5])
def test_open_loop_offset_recovered_within_a_burst_period(true_offset):
    log = open_loop()
    env = bursts_of(log, offset_s=true_offset, span_trial_s=(0.4, 8.0))
    al = align_capture(log, env)
    assert al.method == "onset+xcorr"
    assert abs(al.offset_s - true_offset) <= BURST_S
    assert al.correlation == pytest.approx(1.0, abs=0.02)
    assert al.scale == pytest.approx(0.9, rel=0.05)
    # on and off transitions both inside the capture; each off by the burst phase at most.
    assert al.n_edges == 2
    assert al.residual_s <= BURST_S
    assert al.warnings == ()
    assert al.params["search_s"] == 1.0


@pytest.mark.parametrize("period_s", [0.02, 0.1], ids=["20ms-log", "100ms-log"])
def test_closed_loop_noisy_ramp_recovered_within_a_log_period(period_s):
    log = closed_loop(period_s)
    true_offset = 2.31
    env = bursts_of(log, offset_s=true_offset, span_trial_s=(1.5, 29.5), scale=1.1,
                    noise_vpp=2.0, seed=1)
    al = align_capture(log, env)
    assert abs(al.offset_s - true_offset) <= min(period_s, BURST_S)
    assert al.scale == pytest.approx(1.1, rel=0.03)
    assert al.residual_vpp < 5.0


def test_refinement_corrects_a_late_first_burst():
    # The ramp starts below the scope threshold: the first bursts seen come 0.2 s after the log's
    # onset, so the coarse offset is off by 0.2 s and the cross-correlation must fix it.
    log = closed_loop(0.02)
    true_offset = 0.5
    env = bursts_of(log, offset_s=true_offset, span_trial_s=(0.0, 29.9))
    late = env.t_s >= env.t_s[0] + 0.2
    env = Envelope(env.t_s[late], env.vpp[late], env.end_s[late], env.span_s, 0.0)
    al = align_capture(log, env)
    assert abs(al.coarse_offset_s - true_offset) > 0.15
    assert abs(al.offset_s - true_offset) <= BURST_S


def test_isolated_spike_before_the_train_is_not_the_onset():
    log = open_loop()
    true_offset = 1.0
    env = bursts_of(log, offset_s=true_offset, span_trial_s=(0.0, 9.0))
    spike = env.t_s[0] - 0.6
    env = Envelope(np.insert(env.t_s, 0, spike), np.insert(env.vpp, 0, 5.0),
                   np.insert(env.end_s, 0, spike), env.span_s, 0.0)
    al = align_capture(log, env, search_s=0.2)
    assert abs(al.coarse_offset_s - true_offset) <= BURST_S
    assert abs(al.offset_s - true_offset) <= BURST_S


def test_ramp_below_the_detection_threshold_is_not_an_edge_mismatch():
    # Command ramping from 0 to 150 Vpp over 1 s: with a 10 V detection threshold (20 Vpp) the
    # capture shows the train from about 0.15 s after the log's onset. That delay comes from the
    # ramp, not from the clocks: the residual compares with the first row shown.
    t = np.arange(0.0, 10.0, 0.05)
    cmd = np.where((t >= 1.0) & (t < 6.0), np.round(np.minimum(150.0 * (t - 1.0), 150.0), 1), 0.0)
    log = make_log(t, cmd)
    env = bursts_of(log, offset_s=0.6, span_trial_s=(0.2, 9.0), scale=1.0)
    shown = env.vpp > 20.0
    env = Envelope(env.t_s[shown], env.vpp[shown], env.end_s[shown], env.span_s, 0.0, detect_v=10.0)
    al = align_capture(log, env)
    assert abs(al.offset_s - 0.6) <= BURST_S
    assert al.n_edges == 2 and al.residual_s <= BURST_S
    # Without the threshold (an envelope that says it saw everything above 0) the on edge
    # is about 0.15 s off.
    blind = Envelope(env.t_s, env.vpp, env.end_s, env.span_s, 0.0)
    assert align_capture(log, blind).residual_s > 3 * BURST_S


def test_log_without_stim_column_uses_the_command():
    log = open_loop()
    log = make_log(log.t_s, log.command_vpp, with_stim=False)
    env = bursts_of(log, offset_s=0.8, span_trial_s=(0.5, 9.0))
    assert abs(align_capture(log, env).offset_s - 0.8) <= BURST_S


def test_bad_alignment_gives_a_warning():
    # A capture whose bursts do not follow the command (constant train over a varying command
    # that switches off and on): the on/off transitions cannot be matched.
    log = closed_loop(0.1)
    log = make_log(log.t_s, np.where((log.t_s % 8.0) < 4.0, log.command_vpp, 0.0))
    t = 3.0 + BURST_S * np.arange(1000)
    env = Envelope(t, np.full(t.size, 100.0), t + 0.005, (0.0, 25.0), 0.0)
    al = align_capture(log, env)
    assert any("poor" in w for w in al.warnings)


def test_nothing_to_align():
    log = make_log(np.arange(0.0, 5.0, 0.1), np.zeros(50))
    env = bursts_of(open_loop(), offset_s=0.0, span_trial_s=(0.0, 9.0))
    al = align_capture(log, env)
    assert al.method == "none" and al.offset_s is None and al.residual_s is None
    assert "no row with stimulation on" in al.reasons["offset_s"]
    assert al.warnings

    empty = Envelope(np.empty(0), np.empty(0), np.empty(0), (0.0, 9.0), 0.0)
    al = align_capture(open_loop(), empty)
    assert al.method == "none" and "no stimulation burst" in al.reasons["offset_s"]


def test_alignment_invariants_and_parameter_checks():
    with pytest.raises(ValueError, match="method"):
        Alignment(0.0, 0.0, "magic")
    with pytest.raises(ValueError, match="without a reason"):
        Alignment(0.0, None, "onset", correlation=1.0, scale=1.0, residual_vpp=0.0)
    with pytest.raises(ValueError, match="search_s"):
        align_capture(open_loop(), Envelope(np.empty(0), np.empty(0), np.empty(0), (0, 1), 0.0),
                      search_s=0.0)

"""burst_envelope on synthetic pulse trains whose burst onsets and amplitudes are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import optimize, stats

from pipeline.ingest import _prepare
from pipeline.ingest.envelope import Envelope, burst_envelope
from pipeline.session import discover_sessions, read_manifest

PULSE_S = 300e-6       # each phase of a biphasic pulse (as the conftest pulse_train)
PULSE_PERIOD_S = 1e-3  # in-burst pulse rate 1 kHz


def peak_detect(fine_t, fine_v, per_bin):
    """(t, vmin, vmax) of a peak-detect acquisition keeping min and max of ``per_bin`` samples."""
    n = fine_v.size // per_bin * per_bin
    blocks = fine_v[:n].reshape(-1, per_bin)
    return fine_t[:n:per_bin], blocks.min(axis=1), blocks.max(axis=1)


FS = 100_000.0
T = np.arange(int(1.2 * FS)) / FS - 0.1          # capture from 0.1 s before the trigger
ONSETS = 0.05 + np.arange(50) * 0.02             # 50 bursts at 50 Hz from t = 0.05 s
RAMP = np.linspace(10.0, 240.0, ONSETS.size)     # amplitude ramp, Vpp


def test_normal_capture_exact_onsets_and_amplitudes(pulse_train):
    v = pulse_train(T, ONSETS, RAMP)
    env = burst_envelope(T, v, burst_hz=50.0)
    assert env.n_bursts == ONSETS.size
    np.testing.assert_allclose(env.t_s, ONSETS, atol=1 / FS)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)
    np.testing.assert_allclose(env.end_s - env.t_s, 4 * PULSE_PERIOD_S + 2 * PULSE_S - 1 / FS,
                               atol=1.5 / FS)
    assert env.span_s == (T[0], T[-1])
    assert env.warnings == ()
    assert env.params == {"burst_hz": 50.0, "threshold_v": 1.0, "noise_k": 10.0,
                          "min_train_bursts": 2, "gap_fraction": 0.5}
    # Noise-free: the threshold is threshold_v itself.
    assert env.detect_v == 1.0 and env.noise_v == 0.0 and env.n_isolated == 0


def test_noise_and_dc_offset(pulse_train):
    rng = np.random.default_rng(3)
    sigma = 0.1
    v = pulse_train(T, ONSETS, RAMP) + 2.5 + rng.normal(0.0, sigma, T.size)
    env = burst_envelope(T, v)
    assert env.n_bursts == ONSETS.size
    np.testing.assert_allclose(env.t_s, ONSETS, atol=1 / FS)
    # max - min over a burst picks up at most a few noise sigmas on each side.
    np.testing.assert_allclose(env.vpp, RAMP, atol=10 * sigma)
    assert env.baseline_v == pytest.approx(2.5, abs=0.05)


@pytest.mark.parametrize("per_bin", [200, 800], ids=["2ms-bins", "8ms-bins"])
def test_peak_detect_capture(per_bin, pulse_train):
    t, vmin, vmax = peak_detect(T, pulse_train(T, ONSETS, RAMP), per_bin)
    env = burst_envelope(t, vmin, vmax)
    assert env.n_bursts == ONSETS.size
    bin_s = per_bin / FS
    # The onset is the start of the bin holding the first pulse.
    assert np.all(env.t_s <= ONSETS + 1e-12) and np.all(env.t_s > ONSETS - bin_s)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)


def test_peak_detect_bins_as_long_as_the_gap_do_not_split_bursts(pulse_train):
    # 10 ms bins at 50 Hz: each burst straddles two bins, every bin is active, and the bins'
    # spacing is the 10 ms gap itself; a minute into the capture that spacing rounds to a hair
    # above or below 10 ms (63.75 - 63.74 = 0.010000000000005), which split bursts at random
    # (souza2019 seed 2, V05 right t27: 5289 bursts for 4900). One burst per period, each onset
    # the start of the bin holding its first pulse.
    onsets = ONSETS + 0.007
    t, vmin, vmax = peak_detect(T, pulse_train(T, onsets, RAMP), 1000)
    env = burst_envelope(t + 60.0, vmin, vmax)
    assert env.n_bursts == onsets.size
    assert np.all(env.t_s - 60.0 <= onsets + 1e-9) and np.all(env.t_s - 60.0 > onsets - 0.01)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)


def test_bursts_longer_than_half_the_period_are_cut_at_the_burst_period(pulse_train):
    # 15 pulses (about 15 ms) every 20 ms: the 5 ms rests between bursts are shorter than the
    # 10 ms gap, so the run is one long block cut into 20 ms windows from its first pulse.
    v = pulse_train(T, ONSETS, RAMP, n_pulses=15)
    env = burst_envelope(T, v)
    assert env.n_bursts == ONSETS.size
    np.testing.assert_allclose(env.t_s, ONSETS, atol=1 / FS)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)


def test_silent_channel_gives_empty_envelope_and_a_warning():
    rng = np.random.default_rng(5)
    env = burst_envelope(T, rng.normal(0.0, 0.1, T.size), threshold_v=1.0)
    assert env.n_bursts == 0
    assert env.vpp.shape == (0,)
    assert len(env.warnings) == 1 and "silent channel" in env.warnings[0]


def test_threshold_is_what_separates_signal_from_silence(pulse_train):
    small = np.full(ONSETS.size, 3.0)  # +-1.5 V pulses
    v = pulse_train(T, ONSETS, small)
    assert burst_envelope(T, v, threshold_v=1.0).n_bursts == ONSETS.size
    assert burst_envelope(T, v, threshold_v=2.0).n_bursts == 0


def test_large_capture_is_handled(pulse_train):
    t = np.arange(1_000_000) / 50_000.0  # 20 s at 50 kHz
    onsets = 1.0 + np.arange(900) * 0.02
    amps = np.full(onsets.size, 120.0)
    env = burst_envelope(t, pulse_train(t, onsets, amps))
    assert env.n_bursts == onsets.size
    np.testing.assert_allclose(env.vpp, 120.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"burst_hz": 0.0}, "burst_hz"),
    ({"threshold_v": -1.0}, "threshold_v"),
    ({"noise_k": 0.0}, "noise_k"),
    ({"min_train_bursts": 0}, "min_train_bursts"),
    ({"min_train_bursts": 2.5}, "min_train_bursts"),
    ({"gap_fraction": 1.5}, "gap_fraction"),
])
def test_invalid_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        burst_envelope(T[:10], np.zeros(10), **kwargs)


def test_invalid_arrays():
    with pytest.raises(ValueError, match="equal length"):
        burst_envelope(T[:10], np.zeros(9))
    with pytest.raises(ValueError, match="strictly increasing"):
        burst_envelope(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        burst_envelope(np.arange(3.0), np.array([0.0, np.nan, 0.0]))


def test_envelope_checks_its_invariants():
    with pytest.raises(ValueError, match="increase"):
        Envelope(np.array([1.0, 0.5]), np.ones(2), np.array([1.0, 0.6]), (0.0, 2.0), 0.0)


# ----------------------------------------------------------------------------- noise (issue: spurious bursts
# outside stimulation on the example cohort, from a fixed 1 V threshold under 0.3 V sd noise)
STIM_ON_S, STIM_OFF_S = 1.0, 6.0
STIM_ONSETS = STIM_ON_S + 0.004 + 0.02 * np.arange(250)
# From motor threshold (20 Vpp) up to 120 Vpp and back, holding 20 Vpp for the last second.
STIM_VPP = np.clip(20.0 + 100.0 * np.sin(np.pi * np.arange(250) / 200.0), 20.0, None)


def noisy_normal(pulse_train, sigma, seed):
    """Normal capture, 50 kHz from -1 s to 9 s."""
    rng = np.random.default_rng(seed)
    t = -1.0 + np.arange(500_000) / 50_000.0
    return t, pulse_train(t, STIM_ONSETS, STIM_VPP) + rng.normal(0.0, sigma, t.size), None


def noisy_peak_detect(sigma, seed, per_bin, *, bin_s=0.004, t0_s=-4.0, t1_s=36.0,
                      onsets=STIM_ONSETS, vpp=STIM_VPP):
    """Peak-detect capture: per ``bin_s`` bin the min and max of the noisy waveform.

    ``per_bin`` samples of N(0, sigma) per bin, their extremes drawn exactly (the max of
    ``per_bin`` standard normals is ``Phi^-1(U^(1/per_bin))``); ``per_bin=None``: the simulator's
    model (``pipeline.simulate.instruments.peak_detect``: max ``|n|``, min ``-|n'|``). A bin that
    holds a pulse reads ``+-vpp/2`` plus one sample's noise.
    """
    rng = np.random.default_rng(seed)
    t = t0_s + bin_s * np.arange(round((t1_s - t0_s) / bin_s))
    if per_bin is None:
        vmax, vmin = np.abs(rng.normal(0.0, sigma, (2, t.size)))
        vmin = -vmin
    else:
        vmax, vmin = stats.norm.ppf(rng.random((2, t.size)) ** (1.0 / per_bin)) * sigma
        vmin = -vmin
    half = np.zeros(t.size)
    first = np.floor((onsets - t0_s) / bin_s).astype(int)
    last = np.floor((onsets + 4 * PULSE_PERIOD_S + 2 * PULSE_S - t0_s) / bin_s).astype(int)
    for k in range(int((last - first).max()) + 1):
        np.maximum.at(half, np.minimum(first + k, last), vpp / 2)
    pulse = half > 0
    vmax = np.where(pulse, half + rng.normal(0.0, sigma, t.size), vmax)
    vmin = np.where(pulse, -half - rng.normal(0.0, sigma, t.size), vmin)
    return t, vmin, vmax


CAPTURES = {"normal": noisy_normal,
            "peak-detect-simulator": lambda _train, s, seed: noisy_peak_detect(s, seed, None),
            "peak-detect-400": lambda _train, s, seed: noisy_peak_detect(s, seed, 400)}


@pytest.mark.parametrize("sigma", [0.3, 0.5], ids=["sd0.3V", "sd0.5V"])
@pytest.mark.parametrize("kind", list(CAPTURES))
def test_noise_gives_no_burst_outside_stimulation_and_every_real_one_inside(kind, sigma, pulse_train):
    t, vmin, vmax = CAPTURES[kind](pulse_train, sigma, seed=11)
    env = burst_envelope(t, vmin, vmax)
    # Every burst found, each at its own onset (within a sample or a bin), none outside.
    dt = t[1] - t[0]
    assert env.n_bursts == STIM_ONSETS.size, (env.detect_v, env.n_isolated)
    assert np.all(np.abs(env.t_s - STIM_ONSETS) <= dt + 1e-9)
    np.testing.assert_allclose(env.vpp, STIM_VPP, atol=12 * sigma)
    assert env.n_isolated == 0
    # The fixed 1 V threshold alone would have found noise bursts in the quiet part.
    assert env.detect_v > 1.0
    legacy = burst_envelope(t, vmin, vmax, noise_k=1e-9, min_train_bursts=1)
    assert np.any((legacy.t_s < STIM_ON_S) | (legacy.t_s > STIM_OFF_S)), kind


def test_noise_level_and_spread_of_gaussian_noise(pulse_train):
    # Normal capture of N(0, sigma): its excursions are |n|, whose median is Phi^-1(0.75) sigma;
    # measured on the stimulated capture (so from its quiet part).
    sigma = 0.3
    t, v, _ = noisy_normal(pulse_train, sigma, seed=2)
    env = burst_envelope(t, v)
    median = stats.norm.ppf(0.75) * sigma
    assert env.noise_level_v == pytest.approx(median, rel=0.02)
    assert env.noise_v == pytest.approx(1.482602218505602 * half_normal_mad(sigma), rel=0.03)
    assert env.detect_v == pytest.approx(env.noise_level_v + 10.0 * env.noise_v)
    assert 6.5 * sigma < env.detect_v < 7.0 * sigma  # the module docstring's claim


def half_normal_mad(sigma):
    """Median absolute deviation of |N(0, sigma)| about its median: the a with
    P(|n| in m +- a) = 1/2, i.e. Phi(m + a) - Phi(m - a) = 1/4 for m = Phi^-1(0.75)."""
    m = stats.norm.ppf(0.75)
    return optimize.brentq(lambda a: stats.norm.cdf(m + a) - stats.norm.cdf(m - a) - 0.25,
                           1e-9, m) * sigma


def test_noise_estimated_when_stimulation_fills_most_of_the_capture():
    # 8 ms bins, stimulation over 28 of the 30 s: about 60 % of the bins hold a pulse, so the
    # median excursion of the whole capture is a burst's; the quiet part is still found.
    onsets = 1.0 + 0.004 + 0.02 * np.arange(1400)
    vpp = np.full(onsets.size, 60.0)
    t, vmin, vmax = noisy_peak_detect(0.4, 5, 1000, bin_s=0.008, t0_s=0.0, t1_s=30.0,
                                      onsets=onsets, vpp=vpp)
    assert np.median(np.maximum(vmax, -vmin)) > 20.0
    env = burst_envelope(t, vmin, vmax)
    # Excursion of a quiet bin: the largest |n| of its 1000 samples; its median solves
    # (2 Phi(x) - 1)^1000 = 1/2.
    extreme = stats.norm.ppf((1 + 0.5 ** (1 / 1000)) / 2) * 0.4
    assert env.noise_level_v == pytest.approx(extreme, rel=0.05)
    assert env.n_bursts == onsets.size
    assert np.all(np.abs(env.t_s - onsets) <= 0.008 + 1e-9)


@pytest.mark.parametrize("sigma", [0.3, 0.5], ids=["sd0.3V", "sd0.5V"])
def test_short_train_near_motor_threshold_is_kept_a_lone_spike_is_not(sigma):
    # Five 20 Vpp bursts alone in a long noisy capture, and one 20 Vpp spike two seconds later.
    onsets = np.append(10.0 + 0.02 * np.arange(5), 12.0)
    vpp = np.full(onsets.size, 20.0)
    t, vmin, vmax = noisy_peak_detect(sigma, 3, 400, onsets=onsets, vpp=vpp)
    env = burst_envelope(t, vmin, vmax)
    assert env.n_bursts == 5 and env.n_isolated == 1
    assert np.all(np.abs(env.t_s - onsets[:5]) <= 0.004 + 1e-9)
    np.testing.assert_allclose(env.vpp, 20.0, atol=12 * sigma)
    lone = burst_envelope(t, vmin, vmax, min_train_bursts=1)
    assert lone.n_bursts == 6 and lone.n_isolated == 0
    assert burst_envelope(t, vmin, vmax, min_train_bursts=6).n_bursts == 0


def test_train_rule_counts_chains_of_bursts_one_period_apart(pulse_train):
    # Noise-free: a pair, a triple, a lone burst, and two bursts 1.5 periods apart.
    onsets = np.array([0.1, 0.12, 0.3, 0.32, 0.34, 0.6, 0.8, 0.83])
    v = pulse_train(T, onsets, np.full(onsets.size, 50.0))
    for m, kept in ((1, onsets), (2, onsets[:5]), (3, onsets[2:5]), (4, onsets[:0])):
        env = burst_envelope(T, v, min_train_bursts=m)
        np.testing.assert_allclose(env.t_s, kept, atol=1 / FS)
        assert env.n_isolated == onsets.size - kept.size


def test_quantised_capture_one_step_spikes_are_noise():
    # An 8-bit scope at 50 V/div: 2 V steps. Noise of 0.4 V sd reads 0 except for isolated
    # +-2 V spikes (a MAD of 0); the threshold sits above them through the quantisation noise.
    t, vmin, vmax = noisy_peak_detect(0.4, 4, None, bin_s=0.008, t0_s=-1.0, t1_s=9.0)
    vmin, vmax = np.round(vmin / 2.0) * 2.0, np.round(vmax / 2.0) * 2.0
    quiet = (t < STIM_ON_S) | (t > STIM_OFF_S + 0.02)
    assert np.sum(((vmax >= 2.0) | (vmin <= -2.0))[quiet]) >= 10
    env = burst_envelope(t, vmin, vmax, min_train_bursts=1)
    assert env.resolution_v == 2.0
    assert env.noise_v == pytest.approx(2.0 / np.sqrt(12.0))
    assert env.n_bursts == STIM_ONSETS.size
    assert np.all((env.t_s >= STIM_ON_S) & (env.t_s <= STIM_OFF_S + 0.02))
    # Without the quantisation floor (a noise spread of 0), the fixed 1 V threshold takes them.
    legacy = burst_envelope(t, vmin, vmax, noise_k=1e-9, min_train_bursts=1)
    assert legacy.n_bursts > STIM_ONSETS.size


def test_example_cohort_has_no_burst_outside_stimulation(example_dir):
    """Every envelope of the simulator's example cohort, on the trial clock, lies within
    [stim_on, stim_off + one burst period] of its truth.json; the agonist channels are live."""
    n = 0
    for folder in discover_sessions(example_dir):
        manifest = read_manifest(folder)
        truth = {t["id"]: t for t in json.loads((folder / "truth.json").read_text())["trials"]}
        period_s = 1.0 / float(manifest.stimulator["burst_hz"])
        for trial in _prepare(manifest):
            on, off = truth[trial.id]["stim_on_s"], truth[trial.id]["stim_off_s"]
            for channel, env in trial.envelopes.items():
                t_trial = env.t_s + trial.offset_s
                assert np.all((t_trial >= on) & (t_trial <= off + period_s)), (
                    folder.name, trial.id, channel, t_trial[(t_trial < on) | (t_trial > off + period_s)])
                n += env.n_bursts
            agonist = next(iter(trial.manifest.scope.channels))
            # Open loop 5 s, closed loop 30 s at 50 Hz; only the start ramp (below the noise) is lost.
            assert trial.envelopes[agonist].n_bursts >= 0.95 * (off - on) / period_s
    assert n > 7_500


def test_held_envelope_is_zero_where_the_bursts_stop():
    from pipeline.ingest.envelope import held_envelope

    period = 1.0 / 50.0
    t = np.arange(10) * period  # a train of 10 bursts, then silence to the capture's end at 1 s
    v = np.linspace(20.0, 29.0, 10)
    ht, hv = held_envelope(t, v, burst_hz=50.0, end_s=1.0)
    np.testing.assert_allclose(ht, np.r_[t, t[-1] + 2.5 * period])
    np.testing.assert_allclose(hv, np.r_[v, 0.0])
    # end unknown: nothing after the last burst was observed, so it stays held
    ht, hv = held_envelope(t, v, burst_hz=50.0, end_s=None)
    np.testing.assert_allclose(ht, t)
    # a capture that ends within the silence threshold of the last burst: no stop seen
    ht, _ = held_envelope(t, v, burst_hz=50.0, end_s=t[-1] + 2.0 * period)
    np.testing.assert_allclose(ht, t)
    # a gap inside the train: 0 from silence_periods after the burst before it; one missed
    # burst (a gap of two periods) is the train going on
    t2 = np.r_[t, 1.0 + t]
    ht, hv = held_envelope(t2, np.r_[v, v], burst_hz=50.0, end_s=None)
    assert (ht[10], hv[10]) == (pytest.approx(t[-1] + 2.5 * period), 0.0)
    assert ht.size == 21 and np.all(np.diff(ht) > 0)
    t3 = np.delete(t, 5)
    ht, _ = held_envelope(t3, np.delete(v, 5), burst_hz=50.0, end_s=None)
    np.testing.assert_allclose(ht, t3)
    with pytest.raises(ValueError, match="silence_periods"):
        held_envelope(t, v, silence_periods=1.0)


def test_measured_voltage_rise_reads_zero_after_the_stimulator_stops():
    """A controller output clipped to 0 before the end of stimulation: the measured rise is
    0 minus the amplitude at the first passage, not the last burst held."""
    from pipeline.analysis.metrics import response_metrics
    from pipeline.ingest.envelope import held_envelope

    dt = 0.05
    t = np.arange(0.0, 20.0, dt)
    angle = np.clip(t - 1.0, 0.0, None) * 10.0  # crosses 30 deg at 4 s
    u = np.where(t < 10.0, 50.0, 0.0)  # the command drops to 0 at 10 s; stimulation ends at 15 s
    bursts = np.arange(0.0, 10.0, 0.02)
    et, ev = held_envelope(bursts, np.full(bursts.size, 48.0), burst_hz=50.0, end_s=16.0)
    m = response_metrics(t, angle, u, 30.0, 0.0, 15.0, envelope_t_s=et, envelope_vpp=ev)
    assert m.delta_v_vpp == pytest.approx(-50.0)
    assert m.delta_v_measured_vpp == pytest.approx(-48.0)
    held = response_metrics(t, angle, u, 30.0, 0.0, 15.0, envelope_t_s=bursts,
                            envelope_vpp=np.full(bursts.size, 48.0))
    assert held.delta_v_measured_vpp == pytest.approx(0.0)  # what the held tail said


def test_measured_voltage_rise_reads_the_last_burst_of_a_capture_on_the_commands_clock():
    """Bursts aligned to the command's clock with onsets one capture sample early (what the
    alignment can give: docs/ACCURACY.md, "The measured ΔV, burst by burst"): the last burst
    starts 21 ms before the end of stimulation. A 0 Vpp sample one period after it fell 1 ms
    before the end, and the rise read -48 V instead of 12 V; the silence is only known once
    the gap exceeds ``silence_periods``, so the 0 comes there."""
    from pipeline.analysis.metrics import response_metrics
    from pipeline.ingest.envelope import held_envelope

    dt = 0.05
    t = np.arange(0.0, 20.0, dt)
    angle = np.clip(t - 1.0, 0.0, None) * 10.0  # crosses 30 deg at 4 s
    u = np.where(t < 10.0, 50.0, 62.5)
    sample_s = 0.001
    bursts = np.arange(750) * 0.02 - sample_s  # 0 .. 14.98 s on the command's clock, 1 ms early
    amp = np.where(bursts < 10.0, 48.0, 60.0)
    et, ev = held_envelope(bursts, amp, burst_hz=50.0, end_s=16.0, silence_periods=2.5)
    assert et[-1] == pytest.approx(bursts[-1] + 2.5 * 0.02) and ev[-1] == 0.0
    m = response_metrics(t, angle, u, 30.0, 0.0, 15.0, envelope_t_s=et, envelope_vpp=ev)
    assert m.delta_v_vpp == pytest.approx(12.5)
    assert m.delta_v_measured_vpp == pytest.approx(12.0)

"""burst_envelope on synthetic pulse trains whose burst onsets and amplitudes are known."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ingest.envelope import Envelope, burst_envelope

PULSE_S = 300e-6       # each phase of a biphasic pulse
PULSE_PERIOD_S = 1e-3  # in-burst pulse rate 1 kHz


def pulse_train(t_s, onsets_s, vpp, *, n_pulses=5):
    """Electrode voltage: at each onset a burst of ``n_pulses`` biphasic pulses of +-vpp/2."""
    k = np.searchsorted(onsets_s, t_s, side="right") - 1
    since = t_s - onsets_s[np.maximum(k, 0)]
    in_burst = (k >= 0) & (since < n_pulses * PULSE_PERIOD_S)
    phase = np.mod(since, PULSE_PERIOD_S)
    sign = np.where(phase < PULSE_S, 1.0, np.where(phase < 2 * PULSE_S, -1.0, 0.0))
    return np.where(in_burst, sign * 0.5 * vpp[np.maximum(k, 0)], 0.0)


def peak_detect(fine_t, fine_v, per_bin):
    """(t, vmin, vmax) of a peak-detect acquisition keeping min and max of ``per_bin`` samples."""
    n = fine_v.size // per_bin * per_bin
    blocks = fine_v[:n].reshape(-1, per_bin)
    return fine_t[:n:per_bin], blocks.min(axis=1), blocks.max(axis=1)


FS = 100_000.0
T = np.arange(int(1.2 * FS)) / FS - 0.1          # capture from 0.1 s before the trigger
ONSETS = 0.05 + np.arange(50) * 0.02             # 50 bursts at 50 Hz from t = 0.05 s
RAMP = np.linspace(10.0, 240.0, ONSETS.size)     # amplitude ramp, Vpp


def test_normal_capture_exact_onsets_and_amplitudes():
    v = pulse_train(T, ONSETS, RAMP)
    env = burst_envelope(T, v, burst_hz=50.0)
    assert env.n_bursts == ONSETS.size
    np.testing.assert_allclose(env.t_s, ONSETS, atol=1 / FS)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)
    np.testing.assert_allclose(env.end_s - env.t_s, 4 * PULSE_PERIOD_S + 2 * PULSE_S - 1 / FS,
                               atol=1.5 / FS)
    assert env.span_s == (T[0], T[-1])
    assert env.warnings == ()
    assert env.params == {"burst_hz": 50.0, "threshold_v": 1.0, "gap_fraction": 0.5}


def test_noise_and_dc_offset():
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
def test_peak_detect_capture(per_bin):
    t, vmin, vmax = peak_detect(T, pulse_train(T, ONSETS, RAMP), per_bin)
    env = burst_envelope(t, vmin, vmax)
    assert env.n_bursts == ONSETS.size
    bin_s = per_bin / FS
    # The onset is the start of the bin holding the first pulse.
    assert np.all(env.t_s <= ONSETS + 1e-12) and np.all(env.t_s > ONSETS - bin_s)
    np.testing.assert_allclose(env.vpp, RAMP, rtol=1e-12)


def test_bursts_longer_than_half_the_period_are_cut_at_the_burst_period():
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


def test_threshold_is_what_separates_signal_from_silence():
    small = np.full(ONSETS.size, 3.0)  # +-1.5 V pulses
    v = pulse_train(T, ONSETS, small)
    assert burst_envelope(T, v, threshold_v=1.0).n_bursts == ONSETS.size
    assert burst_envelope(T, v, threshold_v=2.0).n_bursts == 0


def test_large_capture_is_handled():
    t = np.arange(1_000_000) / 50_000.0  # 20 s at 50 kHz
    onsets = 1.0 + np.arange(900) * 0.02
    amps = np.full(onsets.size, 120.0)
    env = burst_envelope(t, pulse_train(t, onsets, amps))
    assert env.n_bursts == onsets.size
    np.testing.assert_allclose(env.vpp, 120.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"burst_hz": 0.0}, "burst_hz"),
    ({"threshold_v": -1.0}, "threshold_v"),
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

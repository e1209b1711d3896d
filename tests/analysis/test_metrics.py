"""Response metrics: closed forms, python-control's step_info, delays, None + reason cases."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from pipeline.analysis.metrics import (
    METRIC_NAMES,
    ResponseMetrics,
    response_metrics,
    stimulation_window,
)
from pipeline.analysis.smoothing import smooth_angle

T_ON = 0.0


def _grid(dt, t_end, t_start=-1.0):
    return np.round(np.arange(round(t_start / dt), round(t_end / dt) + 1) * dt, 12)


def _first_order(t, kp, tp, delay=0.0):
    return np.where(t >= delay, kp * (1 - np.exp(-np.clip(t - delay, 0, None) / tp)), 0.0)


def _second_order(t, k, zeta, wn):
    tt = np.clip(t, 0, None)
    wd = wn * math.sqrt(1 - zeta**2)
    y = k * (
        1
        - np.exp(-zeta * wn * tt)
        * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tt))
    )
    return np.where(t >= 0, y, 0.0)


def _metrics(t, y, target, t_off, **kwargs):
    u = np.where(t >= T_ON, 50.0 + 3.0 * np.clip(t, 0, None), 0.0)
    kwargs.setdefault("smoothed_deg", y)
    return response_metrics(t, y, u, target, T_ON, t_off, **kwargs)


def test_first_order_closed_forms():
    dt, tp = 0.01, 1.3
    t = _grid(dt, 15.0)
    y = _first_order(t, 30.0, tp)
    m = _metrics(t, y, 30.0, 15.0)
    assert m.rise_time_s == pytest.approx(tp * math.log(9), abs=dt)
    assert m.settling_s == pytest.approx(tp * math.log(20), abs=dt)
    # A first-order response approaches but never reaches its final value.
    assert m.ppm_s is None and m.reasons["ppm_s"] == "target never reached"


def test_second_order_closed_forms():
    dt, zeta, wn = 0.001, 0.3, 2.0
    t = _grid(dt, 20.0)
    y = _second_order(t, 30.0, zeta, wn)
    m = _metrics(t, y, 30.0, 20.0)
    mp = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert m.overshoot_pct == pytest.approx(100 * mp, rel=1e-4)
    assert m.overshoot_deg == pytest.approx(30 * mp, rel=1e-4)
    wd = wn * math.sqrt(1 - zeta**2)
    assert m.ppm_s == pytest.approx((math.pi - math.acos(zeta)) / wd, abs=dt)


SYSTEMS = {
    "first-order": ct.tf([30.0], [1.3, 1.0]),
    "second-order-underdamped": ct.tf([30.0 * 4.0], [1.0, 2 * 0.3 * 2.0, 4.0]),
    "second-order-zeta0.7": ct.tf([30.0 * 9.0], [1.0, 2 * 0.7 * 3.0, 9.0]),
}


@pytest.mark.parametrize("name", list(SYSTEMS), ids=list(SYSTEMS))
def test_agrees_with_step_info_given_the_same_definitions(name):
    dt = 0.01
    t_pos = np.arange(0, 3001) * dt
    resp = ct.step_response(SYSTEMS[name], t_pos)
    y_pos = np.asarray(resp.outputs)
    final = float(ct.dcgain(SYSTEMS[name]))
    t = np.r_[-np.arange(100, 0, -1) * dt, t_pos]
    y = np.r_[np.zeros(100), y_pos]
    # Same definitions: band and rise levels relative to the final value (= our target).
    info = ct.step_info(
        y_pos, t_pos, yfinal=final, SettlingTimeThreshold=0.05, RiseTimeLimits=(0.1, 0.9)
    )
    m = _metrics(t, y, final, float(t_pos[-1]))
    # step_info reports sample times; we interpolate between the bracketing samples.
    assert m.rise_time_s == pytest.approx(info["RiseTime"], abs=dt)
    assert m.settling_s == pytest.approx(info["SettlingTime"], abs=dt)
    assert info["SettlingTime"] - dt <= m.settling_s <= info["SettlingTime"]
    if info["Overshoot"] > 0:
        assert m.overshoot_pct == pytest.approx(info["Overshoot"], rel=1e-9)


def test_settling_band_differs_from_step_info_default():
    """step_info: 2 % of the FINAL value by default; ours: 5 % of the TARGET."""
    dt, tp = 0.01, 1.3
    t_pos = np.arange(0, 2001) * dt
    y_pos = _first_order(t_pos, 30.0, tp)
    info = ct.step_info(y_pos, t_pos)
    assert info["SettlingTime"] == pytest.approx(tp * math.log(50), abs=dt)
    t = np.r_[-np.arange(100, 0, -1) * dt, t_pos]
    y = np.r_[np.zeros(100), y_pos]
    ours = _metrics(t, y, 30.0, 20.0)
    assert ours.settling_s == pytest.approx(tp * math.log(20), abs=dt)
    assert info["SettlingTime"] - ours.settling_s == pytest.approx(tp * math.log(2.5), abs=2 * dt)
    # With a target above the final value the two bands part further: ours never settles.
    shifted = _metrics(t, y, 32.0, 20.0)
    assert shifted.settling_s is None
    assert shifted.reasons["settling_s"].startswith("never settles within 5 % of target")


@pytest.mark.parametrize("delay", [0.0, 0.37, 0.73, 2.05])
def test_emd_recovers_the_delay_within_one_log_period(delay):
    dt = 0.1
    t = _grid(dt, 20.0, t_start=-2.0)
    y = _first_order(t, 30.0, 0.9, delay) + 12.0
    m = _metrics(t, y, 30.0, 20.0)
    assert abs(m.emd_s - delay) <= dt
    assert m.baseline_deg == 12.0 and m.sigma_baseline_deg == 0.0
    assert m.emd_threshold_deg == 0.5


def test_emd_on_noisy_angle_smoothed_internally():
    rng = np.random.default_rng(4)
    dt, delay = 0.1, 0.8
    t = _grid(dt, 20.0, t_start=-2.0)
    y = _first_order(t, 30.0, 0.9, delay) + rng.normal(0, 0.2, t.size)
    u = np.where(t >= 0, 60.0, 0.0)
    m = response_metrics(t, y, u, 30.0, 0.0, 20.0)
    assert abs(m.emd_s - delay) <= 0.15
    assert m.emd_threshold_deg == pytest.approx(max(0.5, 3 * m.sigma_baseline_deg))
    assert m.params["smoothing"]["r_source"] == "baseline"
    assert m.params["smoothing"]["baseline_window"] == (-0.5, 0.0)


def test_delta_v_commanded_and_measured_zero_order_hold():
    dt = 0.1
    t = _grid(dt, 12.0)
    y = _second_order(t, 30.0, 0.5, 2.0)
    u = np.where(t >= 0, 50.0 + 3.0 * np.clip(t, 0, None), 0.0)
    env_t = np.arange(0, 600) * 0.02
    env_v = 0.9 * (50.0 + 3.0 * env_t)
    t_off = 10.0
    m = response_metrics(
        t, y, u, 30.0, 0.0, t_off, smoothed_deg=y, envelope_t_s=env_t, envelope_vpp=env_v
    )
    row_ppm = np.searchsorted(t, m.ppm_s, side="right") - 1
    row_last = np.searchsorted(t, t_off, side="left") - 1
    assert m.delta_v_vpp == pytest.approx(u[row_last] - u[row_ppm], abs=1e-12)
    assert m.delta_v_source == "commanded"
    burst_ppm = np.searchsorted(env_t, m.ppm_s, side="right") - 1
    burst_last = np.searchsorted(env_t, t_off, side="left") - 1
    assert m.delta_v_measured_vpp == pytest.approx(env_v[burst_last] - env_v[burst_ppm])
    without = response_metrics(t, y, u, 30.0, 0.0, t_off, smoothed_deg=y)
    assert without.delta_v_measured_vpp is None
    assert without.reasons["delta_v_measured_vpp"] == "no scope capture"


def test_steady_error_and_overshoot_of_a_biased_response():
    dt = 0.05
    t = _grid(dt, 30.0)
    y = _first_order(t, 31.0, 1.0)
    m = _metrics(t, y, 30.0, 30.0)
    assert m.steady_error_deg == pytest.approx(1.0, abs=1e-6)
    assert m.overshoot_deg == pytest.approx(1.0, abs=1e-6)
    assert m.ppm_s == pytest.approx(-math.log(1 / 31), abs=dt)


def test_target_never_reached():
    t = _grid(0.1, 20.0)
    y = _first_order(t, 20.0, 1.0)
    m = _metrics(t, y, 30.0, 20.0)
    for name in ("ppm_s", "overshoot_deg", "overshoot_pct", "delta_v_vpp", "delta_v_measured_vpp"):
        assert getattr(m, name) is None
        assert m.reasons[name] == "target never reached"
    assert m.rise_time_s is None and m.reasons["rise_time_s"] == "90 % of target never reached"
    assert m.settling_s is None and m.reasons["settling_s"].startswith("never settles")
    assert m.steady_error_deg == pytest.approx(-10.0, abs=1e-6)
    assert m.emd_s is not None


def test_sustained_oscillation_never_settles():
    t = _grid(0.05, 30.0)
    y = _first_order(t, 30.0, 0.8) + np.where(t > 3, 4.0 * np.sin(2.5 * t), 0.0)
    m = _metrics(t, y, 30.0, 30.0)
    assert m.settling_s is None
    assert m.reasons["settling_s"] == (
        "never settles within 5 % of target (outside the band at the end of stimulation)"
    )
    assert m.settling_first_entry_s is not None and m.settling_first_entry_s < 5.0


def test_short_stimulation_has_no_steady_window():
    t = _grid(0.1, 3.0)
    y = _first_order(t, 30.0, 0.3)
    m = _metrics(t, y, 30.0, 1.5)
    assert m.steady_error_deg is None
    assert "shorter than the steady window (2.0 s)" in m.reasons["steady_error_deg"]
    assert _metrics(t, y, 30.0, 1.5, steady_window_s=1.0).steady_error_deg is not None


def test_emd_none_when_the_leg_does_not_move_or_only_twitches():
    t = _grid(0.1, 10.0)
    still = _metrics(t, np.zeros(t.size), 30.0, 10.0)
    assert still.emd_s is None
    assert still.reasons["emd_s"] == "smoothed angle never exceeds the onset threshold 0.5 deg"
    twitch = np.where((t > 1.0) & (t < 1.15), 2.0, 0.0)
    m = _metrics(t, twitch, 30.0, 10.0)
    assert m.emd_s is None and "never stays above 0.5 deg for 0.2 s" in m.reasons["emd_s"]
    # A twitch followed by a real movement: EMD is the movement's onset.
    moving = twitch + _first_order(t, 30.0, 1.0, delay=3.0)
    assert _metrics(t, moving, 30.0, 10.0).emd_s == pytest.approx(3.0, abs=0.1)


def test_open_loop_computes_only_emd():
    t = _grid(0.1, 5.0)
    y = _first_order(t, 25.0, 0.6, 0.4)
    m = _metrics(t, y, None, 5.0, kind="open_loop")
    assert m.emd_s == pytest.approx(0.4, abs=0.1)
    for name in METRIC_NAMES[1:]:
        assert getattr(m, name) is None and m.reasons[name] == "open-loop trial"


def test_params_echo_the_source_defaults():
    t = _grid(0.1, 10.0)
    m = _metrics(t, _first_order(t, 30.0, 1.0), 30.0, 10.0)
    expected = {
        "settling_band": 0.05,
        "rise_limits": (0.1, 0.9),
        "emd_min_deg": 0.5,
        "emd_sigma_mult": 3.0,
        "emd_hold_s": 0.2,
        "baseline_s": 0.5,
        "steady_window_s": 2.0,
        "kind": "closed_loop",
        "angle_signal": "smoothed",
        "baseline_signal": "smoothed",
        "baseline_source": "pre_stimulus",
    }
    assert {k: m.params[k] for k in expected} == expected


def test_baseline_median_and_population_sd():
    rng = np.random.default_rng(9)
    t = _grid(0.1, 10.0, t_start=-3.0)
    y = _first_order(t, 30.0, 1.0, 0.5) + 7.0 + rng.normal(0, 0.3, t.size)
    m = _metrics(t, y, 30.0, 10.0, baseline_signal="recorded")
    sel = (t >= -0.5) & (t < 0)
    pre = y[sel]
    assert m.baseline_deg == pytest.approx(np.median(pre))
    assert m.sigma_baseline_deg == pytest.approx(np.std(pre, ddof=0))
    # Default: median of the smoothed angle over the window; sigma still of the recorded angle.
    smoothed = smooth_angle(t, y, baseline_window=(-0.5, 0.0)).angle
    d = response_metrics(t, y, np.zeros(t.size), 30.0, 0.0, 10.0)
    assert d.params["baseline_signal"] == "smoothed"
    assert d.baseline_deg == pytest.approx(np.median(smoothed[sel]))
    assert d.sigma_baseline_deg == pytest.approx(np.std(pre, ddof=0))
    assert abs(d.baseline_deg - 7.0) < abs(m.baseline_deg - 7.0)
    # No pre-stimulus data: the first 3 samples.
    t2 = t[t >= 0]
    m2 = _metrics(t2, y[t >= 0], 30.0, 10.0, baseline_signal="recorded")
    assert m2.params["baseline_source"] == "first_samples"
    assert m2.baseline_deg == pytest.approx(np.median(y[t >= 0][:3]))


def test_raw_and_smoothed_signals_agree_on_clean_data():
    t = _grid(0.05, 20.0)
    y = _second_order(t, 30.0, 0.4, 1.5)
    a = _metrics(t, y, 30.0, 20.0)
    b = _metrics(t, y, 30.0, 20.0, angle_signal="raw")
    assert b.params["angle_signal"] == "raw"
    for name in METRIC_NAMES:
        assert getattr(a, name) == getattr(b, name)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"settling_band": 0.0}, "settling_band must be in"),
        ({"rise_limits": (0.9, 0.1)}, "rise_limits must satisfy"),
        ({"emd_hold_s": -1.0}, "emd_hold_s must be >= 0"),
        ({"kind": "sideways"}, "kind must be one of"),
        ({"angle_signal": "filtered"}, "angle_signal must be"),
        ({"envelope_t_s": [0.0]}, "must be given together"),
    ],
    ids=["band", "rise", "hold", "kind", "signal", "envelope"],
)
def test_invalid_parameters(kwargs, message):
    t = _grid(0.1, 5.0)
    with pytest.raises(ValueError, match=message):
        _metrics(t, _first_order(t, 30.0, 1.0), 30.0, 5.0, **kwargs)


def test_invalid_trial_inputs():
    t = _grid(0.1, 5.0)
    y = _first_order(t, 30.0, 1.0)
    with pytest.raises(ValueError, match="target_deg must be > 0"):
        _metrics(t, y, None, 5.0)
    with pytest.raises(ValueError, match="must be after stim_on_s"):
        _metrics(t, y, 30.0, -1.0)


def test_result_invariants():
    base = dict.fromkeys(METRIC_NAMES)
    reasons = {name: "x" for name in METRIC_NAMES}
    kw = {"baseline_deg": 0.0, "sigma_baseline_deg": 0.0, "emd_threshold_deg": 0.5}
    ResponseMetrics(**base, **kw, reasons=reasons)
    with pytest.raises(ValueError, match="ppm_s is None without a reason"):
        ResponseMetrics(**base, **kw, reasons={**reasons, "ppm_s": ""})
    with pytest.raises(ValueError, match="overshoot_deg must be >= 0"):
        ResponseMetrics(
            **{**base, "overshoot_deg": -1.0},
            **kw,
            reasons={k: v for k, v in reasons.items() if k != "overshoot_deg"},
        )
    with pytest.raises(ValueError, match="has a value and a reason"):
        ResponseMetrics(**{**base, "ppm_s": 1.0}, **kw, reasons=reasons)


def test_stimulation_window():
    t = np.arange(0, 40) * 0.1
    stim = np.where((t >= 1.0) & (t < 3.0), 1, 0)
    u = np.where(stim == 1, 40.0, 0.0)
    on, off = stimulation_window(t, stim, u)
    assert on == pytest.approx(1.0) and off == pytest.approx(2.9 + 0.1)
    # Without a stim column the commanded amplitude decides.
    assert stimulation_window(t, None, u) == (on, off)
    assert stimulation_window(t, stim, u, log_period_s=0.05)[1] == pytest.approx(2.95)
    with pytest.raises(ValueError, match="stimulation never starts: none of the 40 log rows"):
        stimulation_window(t, np.zeros(40), u)
    with pytest.raises(ValueError, match="stimulation never starts"):
        stimulation_window(t, None, np.zeros(40))


def _ip_pi_loop(kc, tc, kp, tp, delay_s, ts, t_end, target, threshold_vpp=20.0, pre_s=2.0):
    """Noise-free I-P PI loop (DOMAIN.md section 5) on a first-order plant with dead time and a
    recruitment threshold; returns times (onset at 0), angle and commanded amplitude."""
    n_pre, n = round(pre_s / ts), round(t_end / ts)
    t = np.round((np.arange(n_pre + n) - n_pre) * ts, 12)
    a, nd = math.exp(-ts / tp), round(delay_s / ts)
    u, y = np.zeros(t.size), np.zeros(t.size)
    x = u_prev = y_prev = 0.0
    for k in range(n_pre, t.size):
        x = a * x + kp * (1 - a) * max(u[k - nd - 1] - threshold_vpp, 0.0)
        y[k] = x
        u[k] = min(
            max(
                u_prev + kc * ts * target - kc * (ts / 2 + tc) * x + kc * (tc - ts / 2) * y_prev, 0
            ),
            242.0,
        )
        u_prev, y_prev = u[k], x
    return t, y, u


def test_noisy_quantised_closed_loop_matches_noise_free_metrics():
    """Issue-4 tolerances on a simulated PI trial: 0.25 deg noise, 0.35 deg ADC steps."""
    t, y, u = _ip_pi_loop(
        kc=2.1, tc=0.5, kp=0.5, tp=0.9, delay_s=0.5, ts=0.1, t_end=30.0, target=30.0
    )
    y = y + 12.0
    truth = response_metrics(t, y, u, 30.0, 0.0, 30.0, smoothed_deg=y)
    assert 2.0 < truth.overshoot_deg < 8.0 and truth.settling_s is not None
    tolerances = {
        "emd_s": 0.15,
        "ppm_s": 0.1,
        "overshoot_deg": 0.5,
        "settling_s": 0.5,
        "delta_v_vpp": 2.0,
    }
    for seed in range(5):
        rng = np.random.default_rng(seed)
        noisy = np.round((y + rng.normal(0, 0.25, t.size)) / 0.35) * 0.35
        m = response_metrics(t, noisy, u, 30.0, 0.0, 30.0, smoothing={"quantisation_deg": 0.35})
        for name, tol in tolerances.items():
            assert getattr(m, name) == pytest.approx(getattr(truth, name), abs=tol), (seed, name)


# ---------------------------------------------------------------------------------------------
# First-peak overshoot (the source's UM), late oscillation, settling first/final entry (issue 16)


def _late_oscillation_trial(dt=0.01, t_end=30.5, t_osc=26.0, amp=8.3, f_hz=0.5):
    """Second-order step to 30 deg with a 3.4 deg first peak, then a sine from ``t_osc`` on."""
    os_frac = 3.4 / 30.0
    zeta = -math.log(os_frac) / math.sqrt(math.pi**2 + math.log(os_frac) ** 2)
    wn = 2.0
    t = _grid(dt, t_end)
    y = _second_order(t, 30.0, zeta, wn)
    y = y + np.where(t >= t_osc, amp * np.sin(2 * math.pi * f_hz * (t - t_osc)), 0.0)
    return t, y, zeta, wn


def test_first_peak_overshoot_is_the_sources_um_and_the_maximum_reports_the_late_oscillation():
    t, y, zeta, wn = _late_oscillation_trial()
    m = _metrics(t, y, 30.0, 30.5)
    # The case: 3.4 deg at the first peak, 8.3 deg at the late oscillation's crest.
    assert m.overshoot_first_peak_deg == pytest.approx(3.4, abs=1e-3)
    assert m.overshoot_deg == pytest.approx(8.3, abs=1e-3)
    # Closed form of the step part's peak time: pi / (wn sqrt(1 - zeta^2)); the settling band
    # is first entered (from above, after the peak) at the envelope's 1.5 deg crossing or earlier.
    assert m.ppm_s < math.pi / (wn * math.sqrt(1 - zeta**2))


def test_late_oscillation_is_the_first_band_exit_after_settling_closed_form():
    t, y, zeta, wn = _late_oscillation_trial()
    m = _metrics(t, y, 30.0, 30.5)
    # The step part is settled to ~1e-9 deg by 26 s, so the sine leaves the 1.5 deg band when
    # 8.3 sin(2 pi 0.5 (t - 26)) = 1.5.
    expected = 26.0 + math.asin(1.5 / 8.3) / (2 * math.pi * 0.5)
    assert m.late_oscillation_s == pytest.approx(expected, abs=2e-3)
    # The oscillation keeps the trial out of the band at the end: no final settling; the first
    # entry is that of the step response (its 95 % crossing), before the first peak.
    assert m.settling_s is None and "outside the band at the end" in m.reasons["settling_s"]
    step = _metrics(t, _second_order(t, 30.0, zeta, wn), 30.0, 30.5)
    assert m.settling_first_entry_s == pytest.approx(step.settling_first_entry_s)
    assert m.settling_first_entry_s < m.ppm_s
    # Held entry (the source's TA): the stay that ends at the late oscillation began where the
    # step response alone settles for good.
    assert m.settling_held_s == pytest.approx(step.settling_s, abs=1e-9)
    assert m.settling_held_s < m.late_oscillation_s


def test_no_late_oscillation_has_a_reason_and_first_peak_equals_maximum():
    dt, zeta, wn = 0.001, 0.3, 2.0
    t = _grid(dt, 20.0)
    y = _second_order(t, 30.0, zeta, wn)
    m = _metrics(t, y, 30.0, 20.0)
    peak = 30.0 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert m.overshoot_first_peak_deg == pytest.approx(peak, abs=1e-4)
    assert m.overshoot_first_peak_deg == pytest.approx(m.overshoot_deg)
    assert m.late_oscillation_s is None
    assert m.reasons["late_oscillation_s"].startswith("stays within the 5 % band from its first")
    # Final entry: the 1.5 deg envelope crossing bounds it; first entry is the 95 % crossing.
    assert m.settling_first_entry_s < m.ppm_s < m.settling_s
    # Settled to the end: the held entry is the final one.
    assert m.settling_held_s == m.settling_s


def test_first_peak_ignores_dips_smaller_than_the_drop():
    # Rise to 30.5, dip to 29.8 (a 0.7 deg fall, under the 1.5 deg drop), then peak at 33.4:
    # the first peak is the 33.4 deg one; with a 0.5 deg drop it is the 30.5 deg one.
    t = _grid(0.01, 20.0)
    knots_t = [-1.0, 0.0, 2.0, 3.0, 5.0, 8.0, 20.0]
    knots_y = [0.0, 0.0, 30.5, 29.8, 33.4, 30.0, 30.0]
    y = np.interp(t, knots_t, knots_y)
    assert _metrics(t, y, 30.0, 20.0).overshoot_first_peak_deg == pytest.approx(3.4, abs=1e-6)
    small = _metrics(t, y, 30.0, 20.0, first_peak_drop=0.5 / 30.0)
    assert small.overshoot_first_peak_deg == pytest.approx(0.5, abs=1e-6)


def test_a_short_stay_in_the_band_is_not_settling_for_the_late_oscillation():
    # In the band from 1.9 to 3.25 s only (shorter than settled_hold_s = 5 s), then out for good.
    t = _grid(0.01, 20.0)
    y = np.interp(t, [-1.0, 0.0, 2.0, 3.0, 4.0, 20.0], [0.0, 0.0, 30.0, 30.0, 36.0, 36.0])
    m = _metrics(t, y, 30.0, 20.0)
    for name in ("late_oscillation_s", "settling_held_s"):
        assert getattr(m, name) is None
        assert m.reasons[name] == "never stays within the 5 % band for 5 s"
    short = _metrics(t, y, 30.0, 20.0, settled_hold_s=0.5)
    assert short.late_oscillation_s == pytest.approx(3.0 + 1.5 / 6.0, abs=1e-6)
    # Entered on the ramp 0 -> 30 deg over 0-2 s at 28.5 deg.
    assert short.settling_held_s == pytest.approx(28.5 / 15.0, abs=1e-6)


def test_held_settling_skips_a_pass_shorter_than_the_hold_and_takes_the_stay():
    # Up to 30 deg at 2 s, in the band until 3.25 s (out to 36 deg at 4 s), back down through
    # 31.5 deg at 6.75 s and held at 30 deg: a 1.35 s pass, then a stay to the end.
    t = _grid(0.01, 20.0)
    y = np.interp(t, [-1.0, 0.0, 2.0, 3.0, 4.0, 6.0, 8.0, 20.0],
                  [0.0, 0.0, 30.0, 30.0, 36.0, 36.0, 30.0, 30.0])
    m = _metrics(t, y, 30.0, 20.0)
    assert m.settling_held_s == pytest.approx(6.0 + 4.5 / 3.0, abs=1e-6)
    assert m.settling_held_s == pytest.approx(m.settling_s, abs=1e-9)
    assert m.settling_first_entry_s == pytest.approx(1.9, abs=1e-6)
    # With a hold shorter than the pass, the pass is the settling.
    assert _metrics(t, y, 30.0, 20.0, settled_hold_s=1.0).settling_held_s == pytest.approx(
        1.9, abs=1e-6)


def test_new_metrics_are_none_with_reasons_on_open_loop_and_unreached_targets():
    t = _grid(0.01, 10.0)
    y = _first_order(t, 20.0, 1.0)
    m = _metrics(t, y, 30.0, 10.0)
    assert m.overshoot_first_peak_deg is None
    assert m.reasons["overshoot_first_peak_deg"] == "target never reached"
    assert m.reasons["late_oscillation_s"] == "never enters the 5 % band"
    ol = _metrics(t, y, None, 10.0, kind="open_loop")
    assert m.reasons["settling_held_s"] == "never enters the 5 % band"
    for name in ("overshoot_first_peak_deg", "late_oscillation_s", "settling_first_entry_s",
                 "settling_held_s"):
        assert getattr(ol, name) is None and ol.reasons[name] == "open-loop trial"
    assert set(METRIC_NAMES) <= set(m.as_dict())

"""The twin's calibration: control-law algebra, the surrogate against the full simulator, the loss."""

from __future__ import annotations

import json
import re
from pathlib import Path

import control as ct
import numpy as np
import pytest

from pipeline.simulate import calibrate as cal
from pipeline.simulate.cohorts import souza2019_protocol, write_sessions
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains, law_increment, pi_increment
from pipeline.simulate.twin import TWIN_PARAMS, twin_default_law, twin_leg, twin_legs, twin_ramp_s


def _run(law, kc, tc, r, y, ts):
    """Cumulative law on sequences, the setpoint stepping from 0 at the first row."""
    ki, kp, b = law_gains(kc, tc, law)
    rp = np.r_[0.0, r[:-1]]
    yp = np.r_[0.0, y[:-1]]
    return np.cumsum(law_increment(r, rp, y, yp, ki=ki, kp=kp, b=b, ts_s=ts))


def test_ip_reading_is_the_printed_increment():
    rng = np.random.default_rng(0)
    r, rp, y, yp = rng.normal(size=(4, 50))
    ki, kp, b = law_gains(2.1, 3.2, "ip")
    np.testing.assert_allclose(law_increment(r, rp, y, yp, ki=ki, kp=kp, b=b, ts_s=0.05),
                               pi_increment(r, rp, y, yp, kc=2.1, tc=3.2, ts_s=0.05), atol=1e-12)


@pytest.mark.parametrize(("law", "num"), [("pi", lambda kc, tc: [kc * tc, kc]),
                                          ("isa", lambda kc, tc: [kc, kc / tc])])
def test_error_based_laws_are_the_tustin_controllers(law, num):
    # b = 1: the law is C(z) on the error, C the Tustin discretisation of (num)/s
    kc, tc, ts = 1.8, 2.7, 0.05
    rng = np.random.default_rng(1)
    y = np.cumsum(rng.normal(0, 0.5, 200))
    r = np.full(200, 30.0)
    cz = ct.sample_system(ct.tf(num(kc, tc), [1, 0]), ts, method="tustin")
    u_ref = ct.forced_response(cz, U=r - y).outputs
    np.testing.assert_allclose(_run(law, kc, tc, r, y, ts), u_ref, rtol=1e-9, atol=1e-9)


def test_kick_and_ramp_with_the_leg_still():
    # y = 0: I-P ramps at Kc r per second from 0; error-based PI kicks Kc Tc r; ISA kicks Kc r and
    # ramps at Kc r / Tc
    kc, tc, ts, r = 2.0, 4.0, 0.1, np.full(11, 30.0)
    y = np.zeros(11)
    t1 = 1.0  # row 10
    assert _run("pi", kc, tc, r, y, ts)[0] == pytest.approx(kc * tc * 30 + kc * ts / 2 * 30)
    assert _run("isa", kc, tc, r, y, ts)[10] == pytest.approx(kc * 30 + kc / tc * 30 * (t1 + ts / 2))
    assert _run("ip", kc, tc, r, y, ts)[10] == pytest.approx(kc * 30 * (t1 + ts / 2))


def test_twin_data_has_every_leg_under_every_law():
    keys = {f"V{s.volunteer_no:02d}_{s.side}" for s in souza2019_protocol()}
    assert len(keys) == 15
    for law in CONTROL_LAWS:
        legs = twin_legs(law)
        assert set(legs) == keys
        for params in legs.values():
            for name in TWIN_PARAMS:
                lo, hi = cal.BOUNDS[name]
                assert lo <= params[name] <= hi, (law, name)
            twin_leg(params)  # a valid ShankParams
    assert twin_default_law() in CONTROL_LAWS


def test_twin_legs_of_every_law_keep_their_torque_headroom():
    # of the torque the stimulator's clip reaches, not of m_max_nm alone (a wide span kept V08
    # right's clip at 6.3 N m, 96 % of its hold, with m_max_nm above the floor)
    floor = cal.m_max_floor_nm(cal.source_trials())
    for law in CONTROL_LAWS:
        for key, params in twin_legs(law).items():
            assert cal.keeps_headroom(params, floor[key]), (law, key, params)


def test_reachable_torque_is_the_recruitment_at_the_clip_and_the_search_projects_onto_it():
    from pipeline.simulate.leg import recruitment

    assert cal.reachable_torque_nm(20.0, 40.0, 120.0) == 20.0  # the clip past the span
    want = 9.15 * float(recruitment(cal.MAX_VPP, 62.0, 62.0 + 286.0))
    assert cal.reachable_torque_nm(9.15, 62.0, 286.0) == pytest.approx(want, rel=1e-12)
    assert cal.reachable_torque_nm(30.0, cal.MAX_VPP + 1, 50.0) == 0.0
    trials = [t for t in cal.source_trials() if t.leg == "V08_right"]
    prob = cal._Problem(trials, [], "isa")
    floor = cal.m_max_floor_nm(trials)["V08_right"]
    base = {**twin_legs("isa")["V08_right"], "m_max_nm": floor, "v_th_vpp": 62.0}
    z = np.log([[[{**base, "v_span_vpp": span}[p] for p in TWIN_PARAMS]
                 for span in (100.0, 286.0, 300.0)]])
    got = np.exp(prob.project(z))[0]
    m = TWIN_PARAMS.index("m_max_nm")
    assert got[0, m] == pytest.approx(floor)  # the clip past the span: untouched
    for row in got[1:]:  # raised until the clip reaches the floor, exactly
        p = dict(zip(TWIN_PARAMS, row, strict=True))
        assert cal.reachable_torque_nm(p["m_max_nm"], 62.0, p["v_span_vpp"]) == pytest.approx(floor)
        assert p["m_max_nm"] > floor
    # a candidate above the floor already keeps its m_max_nm; none passes the upper bound
    high = z.copy()
    high[..., m] = np.log(60.0)
    assert np.array_equal(prob.project(high), high)
    rng = np.random.default_rng(1)
    anywhere = prob.lo[:, None, :] + (prob.hi - prob.lo)[:, None, :] * rng.random((1, 200, 8))
    assert np.all(prob.project(anywhere) <= prob.hi[:, None, :] + 1e-12)


def test_per_trial_twin_data_has_every_trial_and_session_leg_under_every_law():
    # the souza2019-trials cohort's legs: the 15 session legs (run by the open-loop tests) and a
    # leg of its own for each of the 46 source trials, within the bounds and each keeping the
    # torque headroom for its own target (the floor the per-trial search applies)
    trials = cal.source_trials()
    own = cal.with_own_legs(trials)
    floor = cal.m_max_floor_nm(own)
    assert twin_ramp_s(per_trial=True) == 2.5
    for law in CONTROL_LAWS:
        legs = twin_legs(law, per_trial=True)
        assert set(legs) == set(twin_legs(law)) | {t.leg for t in own}
        for t in own:
            params = legs[t.leg]
            for name in TWIN_PARAMS:
                lo, hi = cal.BOUNDS[name]
                assert lo <= params[name] <= hi, (law, t.leg, name)
            assert cal.keeps_headroom(params, floor[t.leg]), (law, t.leg, params)
            twin_leg(params)
        # the session legs (the open-loop tests) are the per-leg twin's, headroom and all
        assert {k: legs[k] for k in twin_legs(law)} == twin_legs(law), law
    assert twin_default_law(per_trial=True) in CONTROL_LAWS


def test_loss_is_zero_at_the_source_and_robust():
    src = {"emd_s": np.array(1.0), "ppm_s": np.array(3.0), "overshoot_first_peak_deg": np.array(2.0),
           "settling_held_s": np.array(6.0), "delta_v_vpp": np.array(10.0),
           "loop_decay_per_s": np.array(1.0)}  # 6 e-folds within the source's settling time
    assert float(cal.trial_loss(src, src)) == 0.0
    near = dict(src, emd_s=np.array(1.0 + cal.SCALES["emd_s"]))
    far = dict(src, emd_s=np.array(1.0 + 100 * cal.SCALES["emd_s"]))
    # soft-L1: quadratic near zero, linear far away (one wild trial cannot dominate)
    assert float(cal.trial_loss(near, src)) == pytest.approx(2 * (np.sqrt(2) - 1))
    assert float(cal.trial_loss(far, src)) < 2 * 100
    missed = dict(src, ppm_s=np.array(np.nan))
    assert float(cal.trial_loss(missed, src)) >= cal.MISS_PENALTY
    # reaching but never settling where the source settled costs the settling penalty on top
    unsettled = dict(src, settling_held_s=np.array(np.nan))
    assert float(cal.trial_loss(unsettled, src)) == pytest.approx(
        cal.UNSETTLED_PENALTY + 2 * (np.sqrt(10) - 1))


def test_loop_penalty_charges_a_loop_that_cannot_settle_where_the_source_did():
    ta = np.array([6.0, 6.0, 6.0, 6.0, np.nan, 6.0])
    # decays by LOOP_E_FOLDS within TA (none), by half of it, not at all, unstable, source
    # never settled, the leg cannot hold the target (NaN: it cannot settle there either)
    decay = np.array([cal.LOOP_E_FOLDS / 6.0, cal.LOOP_E_FOLDS / 12.0, 0.0, -0.5, -0.5, np.nan])
    np.testing.assert_allclose(cal.loop_penalty(decay, ta),
                               [0.0, cal.LOOP_PENALTY / 2, cal.LOOP_PENALTY, cal.LOOP_PENALTY,
                                0.0, cal.LOOP_PENALTY])
    assert float(cal.loop_penalty(np.nan, np.nan)) == 0.0


@pytest.mark.parametrize("law", CONTROL_LAWS)
def test_loop_decay_matches_python_control_on_the_linearised_leg(law):
    """The batched closed-loop poles against python-control on :func:`linearise`'s plant."""
    import control as ct

    from pipeline.simulate.leg import linearise
    from pipeline.simulate.stimulator import law_gains

    s = ct.tf("s")
    # every fourth source trial on its fitted leg, and again on that leg with a recruitment
    # three times as steep (a loop gain three times as high): stable, ringing and unstable loops
    trials = cal.source_trials()[::4]
    fitted = twin_legs(law)
    steep = {k: {**v, "v_span_vpp": v["v_span_vpp"] / 3} for k, v in fitted.items()}
    f0 = np.linspace(1.0, 0.8, len(trials))
    got = np.concatenate([cal.loop_decay_per_s(cal._trial_cols(trials, legs, f0), law)
                          for legs in (fitted, steep)])
    signs = set()
    for i, (tr, legs) in enumerate([(t, lg) for lg in (fitted, steep) for t in trials]):
        leg = twin_leg(legs[tr.leg])
        lin = linearise(leg, tr.target_deg, fatigue=f0[i % len(trials)], ham_ratio=tr.ratio)
        if not np.isfinite(lin.v_eq_vpp):  # the leg cannot hold the target
            assert np.isnan(got[i]), (law, tr.test)
            continue
        num, den = ct.pade(lin.delay_s + cal.LATENCY_MEAN_S + tr.ts_s / 2, 2)
        wn, z = lin.wn_rad_s, lin.zeta
        plant = lin.kp_deg_per_v * ct.tf(num, den) / ((lin.tp_s * s + 1)
                                                      * (s**2 / wn**2 + 2 * z * s / wn + 1))
        ki, kp, _b = law_gains(tr.kc, tr.tc, law)
        poles = ct.feedback((kp + ki / s) * plant, 1).poles()
        want = -poles[(np.abs(poles.imag) > 1e-9) | (poles.real > 0)].real.max()
        assert got[i] == pytest.approx(want, rel=1e-6, abs=1e-9), (law, tr.test)
        signs.add(bool(want > 0))
    assert signs == {True, False}  # the rows hold both stable and unstable loops


def test_search_aid_slopes_towards_the_target_a_rise_and_settling():
    src = {"ppm_s": np.array([3.0, 3.0, np.nan]), "delta_v_vpp": np.array([10.0, -2.0, 10.0]),
           "settling_held_s": np.array([6.0, np.nan, 6.0])}
    target = np.array([30.0, 30.0, 30.0])
    clear = {"peak_deg": target + 2.0, "delta_v_vpp": np.array([5.0, -5.0, 5.0]),
             "stray_deg": np.array([-1.0, 3.0, -0.5])}
    # clears every margin (or the source has no rise / never reached / never settled): no aid
    np.testing.assert_array_equal(cal.reach_shaping(clear, src, target), 0.0)
    short = {"peak_deg": np.array([28.0, 28.0, 28.0]), "delta_v_vpp": np.array([-1.0, 5.0, 5.0]),
             "stray_deg": np.array([2.0, 2.0, 1.0])}
    got = cal.reach_shaping(short, src, target)
    reach = cal.REACH_SLOPE_PER_DEG * (2.0 + cal.REACH_MARGIN_DEG)
    rise = cal.RISE_SLOPE_PER_V * (cal.RISE_MARGIN_VPP + 1.0)
    settle = cal.SETTLE_SLOPE_PER_DEG
    np.testing.assert_allclose(got, [reach + rise + 2 * settle, reach, settle])
    # the rise and settling parts are capped at the penalties they stand in for
    deep = dict(short, delta_v_vpp=np.array([-100.0, 5.0, 5.0]),
                stray_deg=np.array([100.0, 0.0, 0.0]))
    assert cal.reach_shaping(deep, src, target)[0] == pytest.approx(
        reach + cal.FALL_PENALTY + cal.UNSETTLED_PENALTY)


def test_surrogate_first_peak_is_the_analysis_first_peak():
    # one column rises past the target, falls 3 deg (more than 5 % of 30), then rises higher:
    # the first peak, not the maximum
    from pipeline.analysis.metrics import response_metrics

    ts = 0.05
    t = np.arange(-20, 400) * ts  # 1 s at rest before onset: the analysis' baseline
    y = np.interp(t, [0, 2, 4, 7, 12, 20], [0, 34, 31, 36, 30, 30])
    on = t >= 0
    cols = {"ts_s": np.array([ts]), "n_stim": np.array([on.sum()]), "target_deg": np.array([30.0])}
    m = cal.surrogate_metrics(y[on, None], np.zeros((on.sum(), 1)), cols)
    ref = response_metrics(t, y, on.astype(float), 30.0, 0.0, t[-1] + ts, smoothed_deg=y,
                           angle_signal="raw")
    assert ref.overshoot_first_peak_deg == pytest.approx(4.0)
    assert ref.overshoot_deg == pytest.approx(6.0)
    assert m["overshoot_first_peak_deg"][0] == pytest.approx(ref.overshoot_first_peak_deg)
    assert m["peak_deg"][0] == pytest.approx(36.0)


@pytest.mark.parametrize(("knots", "held_s"), [
    # a 1.35 s pass through the band, out to 36 deg, back in at 7.5 s and held: held = final
    (([0, 2, 3, 4, 6, 8, 20], [0, 30, 30, 36, 36, 30, 30]), 7.5),
    # settled at 3.6 s, out again at 14.25 s (a late exit) and not back: held, no final entry
    (([0, 2, 3, 4, 5, 14, 15, 20], [0, 30, 33, 30.5, 30, 30, 36, 36]), 3.6),
    # in at 3.6 s for 4.2 s (under the 5 s hold), out, back at 12.25 s for good: held = final
    (([0, 2, 3, 4, 7.5, 8.5, 11, 13, 20], [0, 30, 33, 30.5, 30.5, 34, 34, 30, 30]), 12.25),
    # in at 3.6 s for 6.2 s, out, back at 14.25 s for good: held at 3.6 s, final at 14.25 s
    (([0, 2, 3, 4, 9.5, 10.5, 13, 15, 20], [0, 30, 33, 30.5, 30.5, 34, 34, 30, 30]), 3.6),
])
def test_surrogate_settling_is_the_analysis_held_and_final_entry(knots, held_s):
    from pipeline.analysis.metrics import response_metrics

    ts = 0.05
    t = np.arange(-20, 400) * ts
    y = np.interp(t, *knots)
    on = t >= 0
    cols = {"ts_s": np.array([ts]), "n_stim": np.array([on.sum()]), "target_deg": np.array([30.0])}
    m = cal.surrogate_metrics(y[on, None], np.zeros((on.sum(), 1)), cols)
    ref = response_metrics(t, y, on.astype(float), 30.0, 0.0, t[-1] + ts, smoothed_deg=y,
                           angle_signal="raw", settled_hold_s=cal.SETTLED_HOLD_S)
    for name in ("settling_held_s", "settling_s"):
        want = getattr(ref, name)
        if want is None:
            assert np.isnan(m[name][0]), name
        else:
            assert m[name][0] == pytest.approx(want, abs=1e-6), name
    assert ref.settling_held_s == pytest.approx(held_s, abs=1e-6)



def test_surrogate_held_entry_times_the_stay_as_the_analysis_does():
    # One call, columns of different n_stim (rows n_stim.. are after the stimulation), ts 0.05 s;
    # knots in rows. Entry between rows 59 and 60, 28 -> 29 deg: 2.975 s.
    from pipeline.analysis.metrics import response_metrics

    ts, n_rows = 0.05, 400
    rows = np.arange(n_rows)
    up = ([0, 59, 60, 65], [0, 28.0, 29.0, 30.0])
    cases = [  # (knot rows, knot degrees, n_stim, held entry, final entry; None: undefined)
        # a stay of exactly the 5 s hold: out between rows 159 and 160 (31 -> 32 deg) at 7.975 s
        ([*up[0], 159, 160, 170], [*up[1], 31.0, 32.0, 34.0], 400, 2.975, None),
        # 4.995 s (in at 2.96 s, out at 7.955 s): short of the hold, though 100 rows are in band
        ([0, 59, 60, 65, 159, 160, 170], [0, 28.3, 29.3, 30, 31.4, 32.4, 34], 400, None, None),
        # in to the last stimulated row: 4.975 s to row 159 (not held), 5.025 s to row 160
        ([*up[0], 399], [*up[1], 30.0], 160, None, 2.975),
        ([*up[0], 399], [*up[1], 30.0], 161, 2.975, 2.975),
        # in the band from row 0: 99 rows (4.95 s) to the end, then 100
        ([0, 399], [30.0, 30.0], 100, None, 0.0),
        ([0, 399], [30.0, 30.0], 101, 0.0, 0.0),
        # never enters
        ([0, 399], [20.0, 20.0], 300, None, None),
    ]
    angle = np.stack([np.interp(rows, k, v) for k, v, *_ in cases], axis=1)
    n_stim = np.array([c[2] for c in cases])
    cols = {"ts_s": np.full(len(cases), ts), "n_stim": n_stim,
            "target_deg": np.full(len(cases), 30.0)}
    m = cal.surrogate_metrics(angle, np.zeros_like(angle), cols)
    for j, (*_, n, held, final) in enumerate(cases):
        t = np.arange(-20, n) * ts
        y = np.r_[np.zeros(20), angle[:n, j]]
        ref = response_metrics(t, y, (t >= 0).astype(float), 30.0, 0.0, t[-1] + ts,
                               smoothed_deg=y, angle_signal="raw",
                               settled_hold_s=cal.SETTLED_HOLD_S)
        for name, want in (("settling_held_s", held), ("settling_s", final)):
            assert getattr(ref, name) == (None if want is None else pytest.approx(want, abs=1e-9))
            if want is None:
                assert np.isnan(m[name][j]), (j, name)
            else:
                assert m[name][j] == pytest.approx(want, abs=1e-9), (j, name)

def test_surrogate_follows_the_full_simulator(tmp_path):
    # The optimiser's cheap surrogate (12.5 ms steps, mean skin scale and latency, fixed force
    # and goniometer realisations) against the real simulator's truth.json on one session.
    law = twin_default_law()
    sessions = [s for s in souza2019_protocol(law=law) if (s.volunteer, s.side) == ("V07", "right")]
    folder = write_sessions(sessions, tmp_path, seed=0, cohort="souza2019")[0]
    truth = {t["source_test"]: {**t["metrics"], "delta_v_measured_vpp": t["measured"]["delta_v_vpp"]}
             for t in json.loads((folder / "truth.json").read_text())["trials"]
             if t["kind"] == "closed_loop"}
    trials = [t for t in cal.source_trials() if t.test in truth]
    prob = cal._Problem(trials, [], law)
    logp = np.log([[twin_legs(law)["V07_right"][p] for p in TWIN_PARAMS]])[:, None, :]
    _, detail = prob.evaluate(logp)
    diffs = []
    for i, t in enumerate(trials):
        got = {m: detail["metrics"][m][i, 0] for m in cal.METRICS}
        ref = truth[t.test]
        assert got["emd_s"] == pytest.approx(ref["emd_s"], abs=0.15), t.test
        if not np.isfinite(got["ppm_s"]) or ref["ppm_s"] is None:
            continue
        diffs.append((abs(got["ppm_s"] / ref["ppm_s"] - 1),
                      abs(got["overshoot_first_peak_deg"] - ref["overshoot_first_peak_deg"]),
                      abs(got["delta_v_vpp"] - ref["delta_v_measured_vpp"])))
    assert len(diffs) >= 2
    # The surrogate meets one fixed realisation of the force fluctuation and of the goniometer,
    # the simulator its seed's: on these lightly damped legs single trials differ (first passage
    # by up to 45 %, the first peak by 2 deg, the voltage rise by 30 V: docs/simulation.md), the
    # session's median follows.
    ppm, peak, rise = np.median(diffs, axis=0)
    assert ppm <= 0.1 and peak <= 1.0 and rise <= 10.0, diffs


#: Trials of the shipped default twin whose loop, linearised at the target, cannot settle where
#: the source settled (unstable, ringing short of LOOP_E_FOLDS, or unable to hold the target), and
#: the ceiling on them (docs/simulation.md, "The fifth round": 5 then and in the sixth round; the
#: fourth round had 34, 21 of them unstable).
LOOP_SHORT_CEILING = 8


def test_default_twin_loops_can_settle_where_the_source_settled():
    law = twin_default_law()
    trials = cal.source_trials()
    settled = [i for i, t in enumerate(trials) if np.isfinite(t.source["settling_held_s"])]
    f0 = np.ones(len(trials))  # a fresh leg: fatigue only lowers the loop gain
    decay = cal.loop_decay_per_s(cal._trial_cols(trials, twin_legs(law), f0), law)
    short = [trials[i].test for i in settled
             if not decay[i] * trials[i].source["settling_held_s"] >= cal.LOOP_E_FOLDS]
    assert len(short) <= LOOP_SHORT_CEILING, short


def test_profile_interval_of_a_quadratic_is_its_tolerance_width():
    d = np.linspace(-2.0, 2.0, 401)
    lo, hi, lo_open, hi_open = cal.profile_interval(d, 3.0 + (d / 0.5) ** 2, 1.0)
    assert (lo, hi) == pytest.approx((-0.5, 0.5), abs=1e-4)
    assert not lo_open and not hi_open
    # asymmetric and offset: (d - 0.2)^2 / 0.3^2 from a centre at 0 (loss 0.444) up by 2
    y = ((d - 0.2) / 0.3) ** 2
    lo, hi, _, _ = cal.profile_interval(d, y, 2.0)
    level = y[200] + 2.0
    assert (lo, hi) == pytest.approx((0.2 - 0.3 * np.sqrt(level), 0.2 + 0.3 * np.sqrt(level)), abs=1e-4)
    # flat: open at both ends; a NaN (an unmeasurable trial) closes the interval before it
    lo, hi, lo_open, hi_open = cal.profile_interval(d, np.zeros_like(d), 1.0)
    assert (lo, hi, lo_open, hi_open) == (-2.0, 2.0, True, True)
    y = np.where(d > 0.305, np.nan, 0.0)
    lo, hi, lo_open, hi_open = cal.profile_interval(d, y, 1.0)
    assert hi == pytest.approx(0.3) and not hi_open and lo_open


#: The default law's (leg, parameter) whose profile under the held-entry loss (2026-12-18) finds a
#: loss lower than the fitted value's by more than the tolerance: the legs were fitted to the
#: final-entry settling and kept, so that the default cohort stays as docs/ACCURACY.md measured it
#: (docs/simulation.md, "The source's TA read as the held entry").
NOT_CONDITIONAL_MINIMA = {("V05_left", "fatigue_min"), ("V10_right", "b_nms")}


def test_shipped_profiles_hold_every_fitted_value_and_are_reproducible():
    doc = json.loads((Path(cal.__file__).with_name("data") / "souza2019_twin.json").read_text())
    assert doc["profile"]["points"] == cal.PROFILE_POINTS
    law = twin_default_law()
    not_minima = set()
    for name, fit in doc["laws"].items():
        for key, leg in fit["legs"].items():
            prof = leg["profile"]
            assert set(prof["params"]) == set(TWIN_PARAMS)
            for p, q in prof["params"].items():
                assert q["value"] == pytest.approx(leg["params"][p], rel=1e-4)
                assert q["lo"] <= q["value"] * (1 + 1e-4) and q["value"] <= q["hi"] * (1 + 1e-4)
                if name == law and q["min_loss"] < prof["loss_data"] - prof["tolerance"]:
                    not_minima.add((key, p))
    # the default law's legs are conditional minima of the data loss, but for the listed ones
    assert not_minima == NOT_CONDITIONAL_MINIMA
    # recomputed on one leg's trials alone (its loss holds only its own trials and pairs)
    key = "V09_right"
    trials = [t for t in cal.source_trials() if t.leg == key]
    prob = cal._Problem(trials, cal.source_pairs(), law)
    got = cal.parameter_profiles(law, {key: twin_legs(law)[key]}, prob=prob)[key]
    want = doc["laws"][law]["legs"][key]["profile"]
    assert got["loss_data"] == pytest.approx(want["loss_data"], rel=1e-4)
    for p in TWIN_PARAMS:
        for f in ("lo", "hi", "min_loss"):
            assert got["params"][p][f] == pytest.approx(want["params"][p][f], rel=1e-3), (p, f)
        assert got["params"][p]["hi_open"] == want["params"][p]["hi_open"]


def test_profile_tolerance_is_the_mean_loss_per_observation():
    law = twin_default_law()
    key = "V01_right"  # 4 trials, 20 source metrics + 3 correlation factors
    trials = [t for t in cal.source_trials() if t.leg == key]
    prob = cal._Problem(trials, cal.source_pairs(), law)
    got = cal.parameter_profiles(law, {key: twin_legs(law)[key]}, prob=prob, points=5)[key]
    n = sum(np.isfinite(t.source[m]) for t in trials for m in cal.METRICS) + len(prob.pairs)
    assert got["n_obs"] == n
    assert got["tolerance"] == pytest.approx(max(1.0, got["loss_data"] / n))
    fit = cal.score_legs(law, {key: twin_legs(law)[key]}, prob)["legs"][key]["loss_surrogate"]
    z = np.log([twin_legs(law)[key][p] / cal.START[p] for p in TWIN_PARAMS])
    assert got["loss_data"] == pytest.approx(fit - float(cal._prior(z)), rel=1e-6)
    with pytest.raises(ValueError, match="odd"):
        cal.parameter_profiles(law, {key: twin_legs(law)[key]}, prob=prob, points=4)


def test_m_max_floor_is_the_holding_torque_over_the_largest_share():
    from pipeline.simulate.leg import rest_angle_rad, static_torque_nm

    leg = twin_leg(cal.START)
    need30 = float(static_torque_nm(rest_angle_rad(leg) + np.radians(30.0), leg))
    assert float(cal.hold_torque_nm(30.0)) == pytest.approx(need30)
    assert need30 == pytest.approx(6.058, abs=1e-3)  # the shank's gravity minus its elasticity
    floor = cal.m_max_floor_nm(cal.source_trials())
    assert floor["V02_right"] == pytest.approx(need30 / cal.HOLD_SHARE_MAX)
    assert floor["V03_left"] == floor["V02_right"]  # its largest target is 30 deg (tests 20-21: 22)
    assert floor["V09_right"] == pytest.approx(float(cal.hold_torque_nm(40.0)) / cal.HOLD_SHARE_MAX)


def test_select_legs_never_picks_a_leg_below_its_floor(monkeypatch):
    floor = cal.m_max_floor_nm(cal.source_trials())
    legs = twin_legs("isa")
    share = {k: cal.reachable_torque_nm(1.0, v["v_th_vpp"], v["v_span_vpp"]) for k, v in legs.items()}
    ok = {k: {**v, "m_max_nm": max(v["m_max_nm"], floor[k] / share[k])} for k, v in legs.items()}
    weak = {k: {**v, "m_max_nm": 0.9 * floor[k]} for k, v in legs.items()}

    def doc(ls):
        return {"laws": {"isa": {"legs": {k: {"params": v} for k, v in ls.items()}}}}

    ramps = []

    def full_path(_law, ls, seed=0, ramp_s=None):  # the weak legs score better everywhere
        assert seed == 2
        ramps.append(ramp_s)
        return {"legs": {k: (1.0 if v["m_max_nm"] < floor[k] else 2.0) for k, v in ls.items()}}

    def score(_law, ls, ramp_s=None):
        ramps.append(ramp_s)
        return {"legs": ls}

    monkeypatch.setattr(cal, "full_path_loss", full_path)
    monkeypatch.setattr(cal, "score_legs", score)
    fit = cal.select_legs("isa", {"weak": doc(weak), "ok": doc(ok)}, seeds=(2,), ramp_s=2.5)
    assert ramps == [2.5, 2.5, 2.5]  # both candidates' full paths and the score, at the ramp
    assert set(fit["selection"]["picked"].values()) == {"ok"}
    assert fit["selection"]["ineligible"]["V02_right"] == ["weak"]
    with pytest.raises(ValueError, match="no candidate has V01_left reaching 8.654 N m at the"):
        cal.select_legs("isa", {"weak": doc(weak)}, seeds=(2,))


def test_select_legs_by_acceptance_takes_the_mix_that_meets_more_criteria(monkeypatch):
    from pipeline.simulate.acceptance import _source_rows

    cols = {"emd_s": "emd_s", "ppm_s": "ppm_s", "overshoot_first_peak_deg": "overshoot_deg",
            "settling_held_s": "settling_s", "delta_v_vpp": "delta_v_V"}
    source = _source_rows()
    exact = {t: {m: float(source[t][c]) if source[t][c] != "" else np.nan
                 for m, c in cols.items()} for t in source}
    v02 = [t.test for t in cal.source_trials() if t.leg == "V02_right"]
    # "near" is the source everywhere but on V02 right, whose trials miss and do not rise
    near = {t: (dict(m, ppm_s=np.nan, delta_v_vpp=-1.0) if t in v02 else m) for t, m in exact.items()}
    r = {f"{a}-{b}": rr for a, b, rr in cal.source_pairs()}
    legs = twin_legs("isa")
    loss = {"exact": 2.0, "near": 1.0}  # the loss prefers "near" on every leg

    def full_path(_law, ls, **_kw):
        name = ls["name"]
        return {"legs": dict.fromkeys(legs, loss[name]),
                "metrics": exact if name == "exact" else near, "r": r}

    def doc(name):
        return {"laws": {"isa": {"legs": {"name": {"params": name},
                                          **{k: {"params": v} for k, v in legs.items()}}}}}

    monkeypatch.setattr(cal, "full_path_loss", full_path)
    monkeypatch.setattr(cal, "m_max_floor_nm", lambda _t: dict.fromkeys(legs, 0.0))
    monkeypatch.setattr(cal, "score_legs", lambda _law, ls, **_kw: {"legs": ls})
    cands = {"near": doc("near"), "exact": doc("exact")}
    by_loss = cal.select_legs("isa", cands, seeds=(2,))
    assert set(by_loss["selection"]["picked"].values()) == {"near"}
    fit = cal.select_legs("isa", cands, seeds=(2,), by="acceptance")
    picked = fit["selection"]["picked"]
    # only the leg that costs criteria comes from "exact"; the rest, tied on the count, by loss
    assert {k for k, n in picked.items() if n == "exact"} == {"V02_right"}
    assert fit["selection"]["criteria_met"] == [13] and fit["selection"]["by"] == "acceptance"
    with pytest.raises(ValueError, match="by must be one of"):
        cal.select_legs("isa", cands, seeds=(2,), by="count")
    for argv in (["--select-by", "acceptance"], ["--select", "a.json", "--select-starts", "3"],
                 ["--select", "a.json", "--select-by", "acceptance", "--select-starts", "-1"]):
        with pytest.raises(SystemExit):
            cal.main(argv)


def test_calibrate_searches_only_the_legs_asked_for_within_the_floor():
    fit = cal.calibrate("isa", generations=1, pop=4, legs=["V09_right"],
                        warm={"V09_right": {**twin_legs("isa")["V09_right"], "m_max_nm": 5.0}})
    assert set(fit["legs"]) == {"V09_right"}
    floor = cal.m_max_floor_nm(cal.source_trials())["V09_right"]
    assert cal.keeps_headroom(fit["legs"]["V09_right"]["params"], floor)
    with pytest.raises(ValueError, match="unknown legs"):
        cal.calibrate("isa", generations=1, pop=4, legs=["V99_left"])


def test_scale_overrides_are_validated():
    assert cal._scale_overrides(["dv_abs_v=0.5", "dv_rel=0.025"]) == {"dv_abs_v": 0.5,
                                                                      "dv_rel": 0.025}
    for bad, match in [("dv_abs=0.5", "NAME one of"), ("dv_abs_v", "NAME=VALUE"),
                       ("dv_abs_v=half", "not a number"), ("dv_abs_v=0", "must be > 0")]:
        with pytest.raises(ValueError, match=match):
            cal._scale_overrides([bad])


def test_penalty_overrides_are_validated_in_force_during_the_run_and_restored(monkeypatch):
    assert cal._penalty_overrides(["miss=120", "loop=0"]) == {"miss": 120.0, "loop": 0.0}
    for bad, match in [("misses=1", "NAME one of"), ("miss", "NAME=VALUE"),
                       ("miss=lots", "not a number"), ("fall=-1", "must be >= 0")]:
        with pytest.raises(ValueError, match=match):
            cal._penalty_overrides([bad])
    src = {"emd_s": np.array(1.0), "ppm_s": np.array(3.0), "overshoot_first_peak_deg": np.array(2.0),
           "settling_held_s": np.array(6.0), "delta_v_vpp": np.array(10.0),
           "loop_decay_per_s": np.array(-0.5)}  # unstable at the target
    missed = dict(src, ppm_s=np.array(np.nan))
    before = {name: getattr(cal, const) for name, const in cal.PENALTIES.items()}
    base = float(cal.trial_loss(missed, src))
    seen = {}

    def run(*_args):  # stands in for the search: what the loss charges while it runs
        seen["missed"] = float(cal.trial_loss(missed, src))
        seen["loop"] = float(cal.loop_penalty(-0.5, 6.0))
        return 0

    monkeypatch.setattr(cal, "_main", run)
    assert cal.main(["--penalty", "miss=120", "--penalty", "loop=100"]) == 0
    # the trial misses and its loop is unstable where the source settled: it pays both
    assert seen["missed"] == pytest.approx(base + (120 - before["miss"]) + (100 - before["loop"]))
    assert seen["loop"] == pytest.approx(100.0)
    assert {name: getattr(cal, const) for name, const in cal.PENALTIES.items()} == before
    assert float(cal.trial_loss(missed, src)) == base
    with pytest.raises(SystemExit):
        cal.main(["--penalty", "miss=-3"])


def test_aid_overrides_shape_the_search_only_while_it_runs(monkeypatch):
    """--aid RISE_MARGIN: a rise of 1 V under a 3 V margin pays the slope on 2 V, in the run only."""
    src = {"ppm_s": np.array(3.0), "delta_v_vpp": np.array(1.0), "settling_held_s": np.array(np.nan)}
    sim = {"peak_deg": np.array(40.0), "delta_v_vpp": np.array(1.0), "stray_deg": np.array(0.0)}
    before = {name: getattr(cal, const) for name, const in cal.AIDS.items()}
    assert float(cal.reach_shaping(sim, src, 30.0)) == 0.0  # clears the 1 V default margin
    seen = {}

    def run(*_args):
        seen["aid"] = float(cal.reach_shaping(sim, src, 30.0))
        seen["loss"] = float(cal.trial_loss(sim | {"emd_s": np.array(1.0), "ppm_s": np.array(3.0),
                                                    "overshoot_first_peak_deg": np.array(2.0),
                                                    "settling_held_s": np.array(np.nan),
                                                    "loop_decay_per_s": np.array(1.0)},
                                              src | {"emd_s": np.array(1.0),
                                                     "overshoot_first_peak_deg": np.array(2.0),
                                                     "loop_decay_per_s": np.array(1.0)}))
        return 0

    monkeypatch.setattr(cal, "_main", run)
    assert cal.main(["--aid", "rise_margin_vpp=3", "--aid", "rise_per_v=1.5"]) == 0
    assert seen["aid"] == pytest.approx(1.5 * (3.0 - 1.0))
    assert seen["loss"] == pytest.approx(0.0)  # the scored loss does not see the aid
    assert {name: getattr(cal, const) for name, const in cal.AIDS.items()} == before
    for bad in ("rise_margin=3", "rise_margin_vpp=-1"):
        with pytest.raises(SystemExit):
            cal.main(["--aid", bad])


def _law_doc(law, loss, total, ramp_s=1.0):
    return {"provenance": f"run {law}", "run_time_s": 1.0, "loss": loss, "selected_law": law,
            "ramp_s": ramp_s, "laws": {law: {"legs": {}, "total_loss_full_path": total}}}


def test_merge_refuses_laws_scored_under_other_losses_and_scales_are_restored(tmp_path, capsys):
    before = dict(cal.SCALES)
    loss = {"scales": before, "miss_penalty": cal.MISS_PENALTY}
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps(_law_doc("isa", loss, 10.0)))
    b.write_text(json.dumps(_law_doc("pi", loss, 9.0)))
    other = {**before, "dv_abs_v": 2 * before["dv_abs_v"]}
    c.write_text(json.dumps(_law_doc("pi", {**loss, "scales": other}, 8.0)))
    out = tmp_path / "twin.json"
    assert cal.main(["--merge", str(a), str(c), "--out", str(out)]) == 2
    assert "loss.scales" in capsys.readouterr().err and not out.exists()
    # a --scale of the run is in force while it runs and gone after it
    assert cal.main(["--merge", str(a), str(b), "--out", str(out),
                     "--scale", f"dv_abs_v={3 * before['dv_abs_v']}"]) == 0
    assert cal.SCALES == before
    doc = json.loads(out.read_text())
    assert doc["law_by_loss"] == "pi" and doc["selected_law"] == "pi"


def test_surrogate_start_ramp_scales_the_held_output():
    # A leg that never moves (threshold above every command): the controller's output is the
    # y = 0 law, and the stimulator's output is that times min(t / ramp_s, 1), row by row.
    law, ts, n_stim = "isa", 0.05, 200
    cols = {k: np.array([v]) for k, v in {**cal.START, "v_th_vpp": 1e4, "v_span_vpp": 10.0}.items()}
    cols.update(kc=np.array([1.5]), tc=np.array([4.0]), target_deg=np.array([30.0]),
                ratio=np.array([0.0]), ts_s=np.array([ts]), n_stim=np.array([n_stim]),
                f0=np.array([1.0]))
    t = np.arange(n_stim) * ts
    u = _run(law, 1.5, 4.0, np.full(n_stim, 30.0), np.zeros(n_stim), ts)
    for ramp in (1.0, 4.0):
        angle, out = cal.surrogate_run(cols, law, ramp_s=ramp)
        assert np.all(angle == 0.0)
        np.testing.assert_allclose(out[:n_stim, 0], u * np.minimum(t / ramp, 1.0), rtol=1e-12)
    # the default is the ramp the package's legs were calibrated at
    np.testing.assert_array_equal(cal.surrogate_run(cols, law)[1],
                                  cal.surrogate_run(cols, law, ramp_s=twin_ramp_s())[1])


def test_the_twin_runs_at_its_calibrated_ramp_and_a_candidate_at_its_own(tmp_path):
    doc = json.loads(Path(cal.__file__).with_name("data").joinpath("souza2019_twin.json")
                     .read_text(encoding="utf-8"))
    assert twin_ramp_s() == doc["ramp_s"]
    assert {s.ramp_s for s in souza2019_protocol()} == {doc["ramp_s"]}
    first = souza2019_protocol(ramp_s=3.5)[:1]
    assert first[0].ramp_s == 3.5
    folder = write_sessions(first, tmp_path, seed=0, cohort="souza2019")[0]
    assert json.loads((folder / "truth.json").read_text())["stimulator"]["ramp_s"] == 3.5
    with pytest.raises(ValueError, match="ramp_s must be > 0"):
        souza2019_protocol(ramp_s=0.0)


def test_runs_at_other_ramps_are_neither_merged_nor_selected_together(tmp_path, capsys):
    loss = {"scales": dict(cal.SCALES), "miss_penalty": cal.MISS_PENALTY}
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_law_doc("isa", loss, 10.0, ramp_s=1.0)))
    b.write_text(json.dumps(_law_doc("pi", loss, 9.0, ramp_s=4.0)))
    out = tmp_path / "twin.json"
    assert cal.main(["--merge", str(a), str(b), "--out", str(out)]) == 2
    assert "another start ramp" in capsys.readouterr().err and not out.exists()
    assert cal.main(["--laws", "isa", "--select", str(a), str(b), "--out", str(out)]) == 2
    assert "other start ramps" in capsys.readouterr().err and not out.exists()
    assert cal.main(["--laws", "isa", "--select", str(a), "--ramp-s", "4", "--out", str(out)]) == 2
    assert "other start ramps" in capsys.readouterr().err and not out.exists()
    for bad in (["--merge", str(a), "--ramp-s", "2"], ["--laws", "isa", "--ramp-s", "0"]):
        with pytest.raises(SystemExit):
            cal.main([*bad, "--out", str(out)])
    assert not out.exists()


def _fake_full_path(ramps):
    def full_path(_law, legs, **kw):
        ramps.append(("full_path", kw["ramp_s"]))
        return {"legs": dict.fromkeys(legs, 1.0), "total": float(len(legs)), "metrics": {},
                "r": {}}
    return full_path


def test_a_searchs_ramp_reaches_the_search_the_full_path_and_the_file(tmp_path, monkeypatch):
    ramps = []

    def search(_law, **kw):
        ramps.append(("search", kw["ramp_s"]))
        return {"legs": {"V01_left": {"params": dict(cal.START)}}, "total_loss_surrogate": 1.0}

    def held_out(_law, _legs, **kw):
        ramps.append(("held_out", kw["ramp_s"]))
        part = {"realisations": [0, 0], "loss": 1.0, "loss_sd": 0.0,
                "spearman": dict.fromkeys(cal.METRICS, 0.5),
                "spearman_min": dict.fromkeys(cal.METRICS, 0.4)}
        return {"fitted": part, "held_out": {**part, "realisations": [1000, 1019]}}

    monkeypatch.setattr(cal, "calibrate", search)
    monkeypatch.setattr(cal, "full_path_loss", _fake_full_path(ramps))
    monkeypatch.setattr(cal, "held_out_check", held_out)
    out = tmp_path / "run.json"
    assert cal.main(["--laws", "isa", "--ramp-s", "2.5", "--out", str(out)]) == 0
    assert ramps == [("search", 2.5), ("full_path", 2.5), ("held_out", 2.5)]
    doc = json.loads(out.read_text())
    assert doc["laws"]["isa"]["held_out_check"]["held_out"]["realisations"] == [1000, 1019]
    assert doc["ramp_s"] == 2.5 and doc["search"]["warm_ramp_s"] is None
    # a candidate twin's ramp reaches the cohort the acceptance writes
    from pipeline.simulate import acceptance, cohorts

    seen = []

    def protocol(**kw):
        seen.append(kw["ramp_s"])
        raise ValueError("stop after the protocol")

    monkeypatch.setattr(cohorts, "souza2019_protocol", protocol)
    assert acceptance.main(["--twin", str(out), "--seeds", "0"]) == 2
    assert seen == [2.5]


def test_files_without_a_ramp_or_of_another_ramp_are_named(tmp_path, capsys):
    loss = {"scales": dict(cal.SCALES), "miss_penalty": cal.MISS_PENALTY}
    old = _law_doc("isa", loss, 10.0)
    del old["ramp_s"]
    a, b = tmp_path / "old.json", tmp_path / "new.json"
    a.write_text(json.dumps(old))
    b.write_text(json.dumps(_law_doc("pi", loss, 9.0, ramp_s=1.0)))
    out = tmp_path / "twin.json"
    for argv in (["--merge", str(b), str(a)], ["--laws", "isa", "--select", str(a)],
                 ["--profile", str(a)]):
        assert cal.main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"{a}: no 'ramp_s'" in err and "Traceback" not in err, argv
    assert not out.exists()
    # --legs keeps the warm file's other legs: they must have been fitted at the run's ramp
    warm = tmp_path / "warm.json"
    warm.write_text(json.dumps(_law_doc("isa", loss, 10.0, ramp_s=4.0)))
    assert cal.main(["--laws", "isa", "--warm", str(warm), "--legs", "V01_left",
                     "--out", str(out)]) == 2
    assert "calibrated at a start ramp of 4.0 s" in capsys.readouterr().err and not out.exists()


def test_law_by_acceptance_counts_criteria_and_breaks_ties_by_the_loss():
    loss = {"ip": 3.0, "pi": 2.0, "isa": 1.0}
    assert cal.law_by_acceptance({"ip": [4, 4], "pi": [5, 3], "isa": [6, 8]}, loss) == "isa"
    assert cal.law_by_acceptance({"ip": [9, 0], "pi": [5, 3], "isa": [6, 2]}, loss) == "ip"
    assert cal.law_by_acceptance({"ip": [4, 4], "pi": [5, 3], "isa": [1, 1]}, loss) == "pi"


def test_merge_chooses_the_law_by_the_acceptance_on_its_own_seeds(tmp_path, monkeypatch, capsys):
    loss = {"scales": dict(cal.SCALES), "miss_penalty": cal.MISS_PENALTY}
    a, b = tmp_path / "isa.json", tmp_path / "pi.json"
    a.write_text(json.dumps(_law_doc("isa", loss, 10.0, ramp_s=2.0)))
    b.write_text(json.dumps(_law_doc("pi", loss, 9.0, ramp_s=2.0)))  # pi has the smaller loss
    calls = []

    def met(law, _legs, *, ramp_s, seeds):
        calls.append((law, ramp_s, tuple(seeds)))
        return {"isa": [7, 8], "pi": [4, 4]}[law]

    monkeypatch.setattr(cal, "acceptance_met", met)
    out = tmp_path / "twin.json"
    assert cal.main(["--merge", str(a), str(b), "--law-by-acceptance", "--out", str(out)]) == 0
    assert calls == [("isa", 2.0, cal.LAW_ACCEPTANCE_SEEDS), ("pi", 2.0, cal.LAW_ACCEPTANCE_SEEDS)]
    doc = json.loads(out.read_text())
    assert doc["law_by_loss"] == "pi" and doc["law_by_acceptance"] == "isa"
    assert doc["selected_law"] == "isa" and doc["acceptance_by_law"]["criteria_met"]["pi"] == [4, 4]
    assert "isa 7 + 8, pi 4 + 4" in doc["selected_law_reason"]
    assert "pi 9.0" in doc["selected_law_reason"]  # the loss's ranking is kept beside it
    assert doc["provenance"] == ["run isa", "run pi"]
    calls.clear()
    # a merged file merges again: its searches join the other runs' in one flat list
    assert cal.main(["--merge", str(out), str(b), "--law-by-acceptance", "6", "--out",
                     str(tmp_path / "again.json")]) == 0
    assert {c[2] for c in calls} == {(6,)}
    assert json.loads((tmp_path / "again.json").read_text())["provenance"] == [
        "run isa", "run pi", "run pi"]
    with pytest.raises(SystemExit):
        cal.main(["--laws", "isa", "--law-by-acceptance", "--out", str(out)])
    capsys.readouterr()


def test_acceptance_met_counts_the_twins_criteria_without_the_generation(monkeypatch):
    from pipeline.simulate import acceptance, cohorts
    from pipeline.simulate.acceptance import Criterion, TwinAcceptance

    seen = []

    def protocol(**kw):
        seen.append(("protocol", kw["law"], kw["ramp_s"]))
        return []

    monkeypatch.setattr(cohorts, "souza2019_protocol", protocol)
    monkeypatch.setattr(cohorts, "write_sessions", lambda _sessions, _root, **kw: seen.append(
        ("write", kw["seed"])))
    crit = (Criterion("missed", "", 0, 0, True), Criterion("falling", "", 3, 0, False))
    monkeypatch.setattr(acceptance, "twin_acceptance",
                        lambda _root, **kw: TwinAcceptance(crit, seed=kw["seed"]))
    assert cal.acceptance_met("pi", {}, ramp_s=2.5, seeds=(4, 5)) == [1, 1]
    assert seen == [("protocol", "pi", 2.5), ("write", 4), ("protocol", "pi", 2.5), ("write", 5)]


def test_a_trial_with_its_leg_as_its_own_scores_what_the_leg_scores():
    # the relabelling alone changes nothing: each trial's loss is its leg's share, and the
    # prior is paid once per parameter set (per trial, once per trial)
    legs = twin_legs("isa")
    trials = [t for t in cal.source_trials() if t.leg == "V08_right"]  # tests 41, 42 and a pair
    own = cal.with_own_legs(trials)
    assert [t.leg for t in own] == ["V08_right#41", "V08_right#42"]
    leg = cal.score_legs("isa", legs, cal._Problem(trials, cal.source_pairs(), "isa"))
    per = cal.score_legs("isa", {t.leg: legs["V08_right"] for t in own},
                         cal._Problem(own, cal.source_pairs(), "isa"))
    assert per["surrogate_metrics"] == leg["surrogate_metrics"]
    prior = float(cal._prior(np.log([legs["V08_right"][p] for p in TWIN_PARAMS])
                             - np.log([cal.START[p] for p in TWIN_PARAMS])))
    assert per["total_loss_surrogate"] == pytest.approx(leg["total_loss_surrogate"] + prior, rel=1e-12)
    assert cal.param_key(trials[0], {"V08_right#41": {}}) == "V08_right#41"
    assert cal.param_key(trials[1], {"V08_right#41": {}}) == "V08_right"


def test_per_trial_search_of_one_trial_legs_is_the_per_leg_search():
    # V09 and V10 right have one trial each and no correlation pair: the two searches draw the
    # same candidates and must find the same legs, under the trials' keys
    warm = twin_legs("isa")
    kw = dict(generations=2, pop=6, seed=5, legs=["V09_right", "V10_right"], warm=warm,
              explore=12)
    by_leg = cal.calibrate("isa", **kw)
    by_trial = cal.calibrate("isa", per_trial=True, **kw)
    assert set(by_trial["legs"]) == {"V09_right#43", "V10_right#44"}
    for leg, test in (("V09_right", 43), ("V10_right", 44)):
        assert by_trial["legs"][f"{leg}#{test}"]["params"] == by_leg["legs"][leg]["params"]
    assert by_trial["total_loss_surrogate"] == pytest.approx(by_leg["total_loss_surrogate"])


def test_per_trial_search_charges_a_pair_to_each_trial_against_the_others_reference():
    legs = twin_legs("isa")
    own = cal.with_own_legs([t for t in cal.source_trials() if t.leg == "V08_right"])
    prob = cal._Problem(own, cal.source_pairs(), "isa")
    assert [(a, b) for a, b, _ in prob.pairs] == [(41, 42)]
    logp = np.log([[legs["V08_right"][p] for p in TWIN_PARAMS]] * 2)[:, None, :]
    plain, detail = prob.evaluate(logp)
    pair = detail["pair_loss"][0]
    assert pair[0] > 0
    prob.ref_series = detail["series_by_realisation"]
    charged, _ = prob.evaluate(logp)
    # against references equal to their own series, both trials pay the pair once each
    assert charged[0, 0] == pytest.approx(plain[0, 0])
    assert charged[1, 0] == pytest.approx(plain[1, 0] + pair[0])
    # against other references, each trial's series against the other's reference
    stronger = logp.copy()
    stronger[:, :, TWIN_PARAMS.index("m_max_nm")] += np.log(1.5)
    prob.ref_series = None
    ref = prob.evaluate(stronger)[1]["series_by_realisation"]
    prob.ref_series = ref
    charged, _ = prob.evaluate(logp)
    y, r, m = detail["series"], prob.pairs[0][2], min(len(detail["series"][41]), len(ref[0][42]))
    to_41 = cal.pair_loss(cal._pearson_cols(y[41][:m], ref[0][42][:m]), r)
    to_42 = cal.pair_loss(cal._pearson_cols(ref[0][41][:m], y[42][:m]), r)
    assert len({float(to_41[0]), float(to_42[0]), float(pair[0])}) == 3
    assert charged[0, 0] == pytest.approx(plain[0, 0] - pair[0] + to_41[0])
    assert charged[1, 0] == pytest.approx(plain[1, 0] + to_42[0])
    fit = cal.calibrate("isa", per_trial=True, generations=1, pop=4, seed=1, legs=["V08_right"],
                        warm=legs)
    assert set(fit["legs"]) == {"V08_right#41", "V08_right#42"}
    # the result is scored as every twin is: the pair charged once, to its first trial
    again = cal.score_legs("isa", {k: v["params"] for k, v in fit["legs"].items()},
                           cal._Problem(own, cal.source_pairs(), "isa"))
    assert again["total_loss_surrogate"] == pytest.approx(fit["total_loss_surrogate"])


def test_per_trial_needs_a_warm_start_and_writes_the_session_legs(tmp_path, monkeypatch, capsys):
    for extra in ([], ["--select", str(tmp_path / "a.json")]):
        with pytest.raises(SystemExit) as exc:
            cal.main(["--laws", "isa", "--per-trial", *extra])
        assert exc.value.code == 2
    assert "--per-trial is a search from --warm" in capsys.readouterr().err
    warm = tmp_path / "warm.json"
    warm.write_text(json.dumps({"ramp_s": twin_ramp_s(), "laws": {"isa": {"legs": {
        k: {"params": v} for k, v in twin_legs("isa").items()}}}}))
    seen = {}

    def search(_law, **kw):
        seen.update(kw)
        return {"legs": {"V09_right#43": {"params": dict(cal.START)}}, "total_loss_surrogate": 1.0}

    monkeypatch.setattr(cal, "calibrate", search)
    # as if V09_right ran only its open-loop test, test 43 on its own leg
    monkeypatch.setattr(cal, "full_path_loss", lambda _law, legs, **_kw: {
        "legs": {k: 1.5 for k in legs if k != "V09_right"}, "total": 0.0, "metrics": {}, "r": {}})
    out = tmp_path / "run.json"
    assert cal.main(["--laws", "isa", "--per-trial", "--warm", str(warm), "--realisations", "3",
                     "--held-out", "0", "--out", str(out)]) == 0
    assert seen["per_trial"] is True and seen["realisations"] == 3
    assert json.loads(out.read_text())["search"]["realisations"] == 3
    legs = json.loads(out.read_text())["laws"]["isa"]["legs"]
    assert legs["V09_right#43"]["params"] == cal.START
    assert set(legs) == set(twin_legs("isa")) | {"V09_right#43"}
    assert all(legs[k]["session_leg"] and legs[k]["params"] == v
               for k, v in twin_legs("isa").items())
    assert legs["V09_right"]["loss_full_path"] is None  # no scored trial: no loss, not 0
    assert legs["V09_right#43"]["loss_full_path"] == legs["V08_right"]["loss_full_path"] == 1.5
    assert cal.main(["--laws", "pi", "--per-trial", "--warm", str(warm), "--out", str(out)]) == 2
    assert "has none under pi" in capsys.readouterr().err


def test_search_aid_charges_a_knee_bent_past_straight():
    assert cal.straight_knee_deg() == pytest.approx(90 - np.degrees(cal.rest_angle_rad(twin_leg(cal.START))))
    assert 75 < cal.straight_knee_deg() < 90
    src = {"ppm_s": np.array([np.nan]), "delta_v_vpp": np.array([np.nan]),
           "settling_held_s": np.array([np.nan])}
    sim = {"delta_v_vpp": np.array([5.0]), "stray_deg": np.array([0.0])}
    limit = cal.straight_knee_deg()
    bent = cal.reach_shaping({**sim, "peak_deg": np.array([limit - 0.1])}, src, 30.0)
    straight = cal.reach_shaping({**sim, "peak_deg": np.array([limit + 0.1])}, src, 30.0)
    assert bent[0] == 0.0 and straight[0] == cal.HYPEREXTENSION_PENALTY


def test_more_realisations_average_the_loss_and_keep_the_first():
    legs = twin_legs("isa")
    trials = [t for t in cal.source_trials() if t.leg == "V08_right"]
    logp = np.log([[legs["V08_right"][p] for p in TWIN_PARAMS]])[:, None, :]
    one, d1 = cal._Problem(trials, cal.source_pairs(), "isa").evaluate(logp)
    three, d3 = cal._Problem(trials, cal.source_pairs(), "isa", realisations=3).evaluate(logp)
    assert d3["metrics"]["emd_s"].tolist() == d1["metrics"]["emd_s"].tolist()
    assert len(d3["series_by_realisation"]) == 3
    # each further realisation is another draw: the mean is not realisation 0's loss
    assert three[0, 0] != pytest.approx(one[0, 0], rel=1e-9)

    class Only(cal._Problem):  # one problem that runs realisation ``r`` alone
        def __init__(self, r):
            super().__init__(trials, cal.source_pairs(), "isa")
            self.r = r

        def _simulate(self, p, f0, _realisation=0):
            return super()._simulate(p, f0, self.r)

    # the loss and the search aid are the means over the realisations, the prior paid once
    prior = float(cal._prior(logp[0, 0] - cal._Problem(trials, [], "isa").start))
    each = [Only(r).evaluate(logp) for r in range(3)]
    assert each[0][0][0, 0] == one[0, 0]
    assert len({float(e[0][0, 0]) for e in each}) == 3
    assert three[0, 0] == pytest.approx(np.mean([e[0][0, 0] - prior for e in each]) + prior,
                                        rel=1e-12)
    assert d3["shaping"][0, 0] == pytest.approx(np.mean([e[1]["shaping"][0, 0] for e in each]),
                                                rel=1e-12, abs=1e-12)
    for r, e in enumerate(each):
        assert np.array_equal(d3["series_by_realisation"][r][41], e[1]["series"][41])
    a = cal.surrogate_force_noise(100, 0.0125, 41)
    assert np.array_equal(a, cal.surrogate_force_noise(100, 0.0125, 41, 0))
    assert not np.allclose(a, cal.surrogate_force_noise(100, 0.0125, 41, 1))
    # realisation 0 is the draw every calibration has used (its seeds as they were), and every
    # further realisation draws the goniometer's noise afresh too
    from pipeline.simulate.instruments import force_fluctuation

    assert np.array_equal(a, force_fluctuation(
        100, 0.0125, sd=cal.TWIN_FIXED["force_cv"], tau_s=cal.TWIN_FIXED["force_tau_s"],
        rng=np.random.default_rng([cal.FORCE_NOISE_SEED, 41])))
    g = cal.surrogate_gonio_noise(50, 41)
    rng = np.random.default_rng([cal.FORCE_NOISE_SEED, 41, 1])
    assert np.array_equal(g, rng.uniform(0.0, cal.GONIO_STEP_DEG)
                          + rng.normal(0.0, cal.GONIO_NOISE_SD_DEG, 50))
    assert np.array_equal(g, cal.surrogate_gonio_noise(50, 41, 0))
    assert not np.allclose(g, cal.surrogate_gonio_noise(50, 41, 1))
    assert not np.allclose(cal.surrogate_gonio_noise(50, 41, 1), cal.surrogate_gonio_noise(50, 41, 2))
    with pytest.raises(ValueError, match="realisations"):
        cal._Problem(trials, [], "isa", realisations=0)


@pytest.mark.parametrize("explore", [0, 12])
def test_per_trial_generations_score_against_the_partners_best_so_far(monkeypatch, explore):
    # the per-trial search's elitism: every generation scores its candidates (the best so far
    # among them, column 0) against the references of the partners' best after the generation
    # before (the first: of the starts, after any restarts of --explore), and the best's loss is
    # its loss under those references, not a stale one
    calls = []

    class Recording(cal._Problem):
        def evaluate(self, logp):
            loss, detail = super().evaluate(logp)
            calls.append({"ref": self.ref_series, "logp": logp.copy(),
                          "total": loss + detail["shaping"],
                          "series": detail["series_by_realisation"]})
            return loss, detail

    monkeypatch.setattr(cal, "_Problem", Recording)
    logged = []
    cal.calibrate("isa", per_trial=True, generations=4, pop=6, seed=3, legs=["V08_right"],
                  warm=twin_legs("isa"), explore=explore, log=logged.append)
    logged = [line for line in logged if "generation" in line]
    before = calls[:-(2 * 4 + 1)]  # the starts (and with explore the restarts' evaluations)
    first, start = before[0], before[-1]
    gens, score = calls[-(2 * 4 + 1):-1], calls[-1]
    assert first["ref"] is None and score["ref"] is None
    assert (start is first) == (explore == 0)
    ref, best = start["series"], start["logp"][:, 0]
    for g in range(4):
        pop, new_best = gens[2 * g], gens[2 * g + 1]
        assert pop["ref"] is ref and new_best["ref"] is ref
        assert np.array_equal(pop["logp"][:, 0], best)  # the best so far re-evaluated
        total = float(logged[g].rpartition(" ")[2])
        # (without explore the 3rd total rises, 93.3 -> 95.9, as test 41's best moves the pair
        # test 42 pays)
        assert total == pytest.approx(new_best["total"][:, 0].sum(), abs=0.05)
        ref, best = new_best["series"], new_best["logp"][:, 0]
    assert [len(r) for r in (start["series"], ref)] == [1, 1]  # one per realisation


def test_per_trial_start_fatigue_is_a_function_of_the_trials_own_parameters():
    # V08_right: test 41 (the session's first closed-loop trial) and 42 after it. On legs of
    # their own, 42's start fatigue runs the open-loop test and test 41 on 42's parameters: it
    # does not move with 41's candidate in the same population column, and it is what the
    # per-leg bookkeeping gives a leg with 42's parameters
    trials = [t for t in cal.source_trials() if t.leg == "V08_right"]
    assert [(t.test, t.f_index) for t in trials] == [(41, 1), (42, 2)]
    own = cal._Problem(cal.with_own_legs(trials), [], "isa")
    ftau = np.array([[40.0, 40.0, 300.0], [60.0, 60.0, 60.0]])  # (trials, pop)
    fmin = np.array([[0.3, 0.9, 0.5], [0.4, 0.4, 0.4]])
    f0 = own._f0(ftau, fmin)
    assert f0[1, 0] == f0[1, 1] == f0[1, 2]
    by_leg = cal._Problem(trials, [], "isa")._f0(np.full((2, 1), 60.0), np.full((2, 1), 0.4))
    assert f0[1, 0] == by_leg[1, 0] < by_leg[0, 0] < 1.0
    rec = np.exp(-cal.REST_S / cal.TWIN_FIXED["recovery_tau_s"])
    f = 1.0
    for stim_s in (cal.OL_STIM_S, trials[0].stim_s):  # the open-loop test, then test 41
        f = 1.0 - (1.0 - (0.4 + (f - 0.4) * np.exp(-stim_s / 60.0))) * rec
    assert f0[1, 0] == pytest.approx(f, rel=1e-12)


def test_full_path_loss_runs_and_charges_a_trial_on_its_own_leg_to_its_key(monkeypatch):
    # V08_right alone (its session through the full simulator): test 42 on a stronger leg of
    # its own. Its loss goes to its key, its loop columns are its own leg's; test 41 and the
    # 41-42 pair it leads stay with the leg key
    from pipeline.simulate import cohorts

    v08 = [t for t in cal.source_trials() if t.leg == "V08_right"]
    pairs = [p for p in cal.source_pairs() if p[:2] == (41, 42)]
    protocol = cohorts.souza2019_protocol
    monkeypatch.setattr(cohorts, "souza2019_protocol",
                        lambda **kw: [s for s in protocol(**kw) if s.volunteer == "V08"])
    monkeypatch.setattr(cal, "source_trials", lambda: v08)
    monkeypatch.setattr(cal, "source_pairs", lambda: pairs)
    legs = twin_legs("isa")
    own = {**legs["V08_right"], "m_max_nm": 1.5 * legs["V08_right"]["m_max_nm"]}
    base = cal.full_path_loss("isa", legs)
    mine = cal.full_path_loss("isa", {**legs, "V08_right#42": own})
    assert set(base["legs"]) == {"V08_right"}
    assert set(mine["legs"]) == {"V08_right", "V08_right#42"}
    # both trials on legs of their own: V08_right runs only the open-loop test, so it has no
    # loss (not a loss of 0)
    both = {"V08_right#41": legs["V08_right"], "V08_right#42": own}
    assert set(cal.full_path_loss("isa", {**legs, **both})["legs"]) == set(both)
    src = {t.test: {k: np.array(v) for k, v in t.source.items()} for t in v08}

    def loss_of(run, test):
        return float(cal.trial_loss({k: np.array(v) for k, v in run["metrics"][test].items()},
                                    src[test]))

    pair = float(cal.pair_loss(mine["r"]["41-42"], pairs[0][2]))
    assert mine["legs"]["V08_right#42"] == pytest.approx(loss_of(mine, 42)) != 0.0
    assert mine["legs"]["V08_right"] == pytest.approx(loss_of(mine, 41) + pair)
    assert mine["metrics"][41] == pytest.approx(base["metrics"][41], nan_ok=True)
    assert mine["metrics"][42]["loop_decay_per_s"] != base["metrics"][42]["loop_decay_per_s"]


def test_a_search_of_some_legs_rescores_the_twin_under_its_realisations(tmp_path, monkeypatch):
    # --legs re-scores the searched legs with the warm file's others: on the problem the search
    # ran (its ramp and its --realisations), so the file's surrogate loss is the search's measure
    warm = tmp_path / "warm.json"
    warm.write_text(json.dumps({"ramp_s": twin_ramp_s(), "laws": {"isa": {"legs": {
        k: {"params": v} for k, v in twin_legs("isa").items()}}}}))
    seen = {}
    monkeypatch.setattr(cal, "calibrate", lambda _law, **kw: seen.update(search=kw) or {
        "legs": {"V09_right": {"params": dict(cal.START)}}, "total_loss_surrogate": 1.0})

    def score(_law, legs, prob=None, **_kw):
        seen.update(legs=legs, realisations=prob.realisations, ramp=prob.ramp_s)
        return {"legs": {k: {"params": v} for k, v in legs.items()}, "total_loss_surrogate": 1.0}

    monkeypatch.setattr(cal, "score_legs", score)
    monkeypatch.setattr(cal, "full_path_loss", _fake_full_path([]))
    assert cal.main(["--laws", "isa", "--warm", str(warm), "--legs", "V09_right",
                     "--realisations", "2", "--held-out", "0",
                     "--out", str(tmp_path / "run.json")]) == 0
    assert seen["search"]["realisations"] == 2 and seen["search"]["legs"] == ["V09_right"]
    assert (seen["realisations"], seen["ramp"]) == (2, twin_ramp_s())
    assert seen["legs"] == {**twin_legs("isa"), "V09_right": cal.START}


def test_per_trial_files_are_refused_where_legs_are_per_leg_and_merge_with_their_kind(tmp_path,
                                                                                      capsys):
    # --profile and --select work on a leg's trials together, so a per-trial twin (trial keys)
    # is refused naming the file and a key, before any run; --merge joins runs of one kind
    loss = {"scales": dict(cal.SCALES), "miss_penalty": cal.MISS_PENALTY}
    docs = {name: _law_doc(law, loss, 10.0) for name, law in (("leg", "isa"), ("trial", "pi"),
                                                             ("trial2", "ip"))}
    for name, k in (("trial", 3), ("trial2", 5)):
        docs[name]["search"] = {"per_trial": True, "realisations": k}
        law = docs[name]["selected_law"]
        docs[name]["laws"][law]["legs"] = {k: {"params": dict(cal.START)}
                                           for k in ("V08_right", "V08_right#41", "V08_right#42")}
    path = {}
    for name, doc in docs.items():
        path[name] = tmp_path / f"{name}.json"
        path[name].write_text(json.dumps(doc))
    out = tmp_path / "out.json"
    merge = "holds per-trial legs (calibrate --per-trial), {} none; merge runs of one kind"
    for argv, said in (
            (["--profile", str(path["trial"])],
             "holds per-trial legs (V08_right#41 and 1 more, calibrate --per-trial); "
             "--profile profiles the legs of a per-leg twin"),
            (["--laws", "pi", "--select", str(path["leg"]), str(path["trial"])],
             "(V08_right#41 and 1 more, calibrate --per-trial); --select picks among the legs"),
            (["--merge", str(path["leg"]), str(path["trial"])], merge.format(path["leg"])),
            (["--merge", str(path["trial"]), str(path["leg"])], merge.format(path["leg"]))):
        assert cal.main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert said in err and str(path["trial"]) in err, argv
        assert "Traceback" not in err and not out.exists(), argv
    assert cal.main(["--merge", str(path["trial"]), str(path["trial2"]), "--out", str(out)]) == 0
    merged = json.loads(out.read_text())
    assert set(merged["laws"]) == {"pi", "ip"}
    # each law keeps its own run's search settings, the top level the first run's
    assert [merged["laws"][law]["search"]["realisations"] for law in ("pi", "ip")] == [3, 5]
    assert merged["search"]["realisations"] == 3


def test_per_trial_search_starts_from_a_trials_own_key_in_warm_else_from_its_legs():
    # no generation: the result is the start, rounded as the search's results are
    own = twin_legs("isa", per_trial=True)["V08_right#42"]
    fit = cal.calibrate("isa", per_trial=True, generations=0, legs=["V08_right"],
                        warm={**twin_legs("isa"), "V08_right#42": own})
    assert fit["legs"]["V08_right#42"]["params"] == pytest.approx(own, rel=1e-4)
    assert fit["legs"]["V08_right#41"]["params"] == pytest.approx(twin_legs("isa")["V08_right"],
                                                                  rel=1e-4)


def test_a_problem_can_start_at_a_later_draw_of_the_noise():
    legs = twin_legs("isa")
    trials = [t for t in cal.source_trials() if t.leg == "V08_right"]
    logp = np.log([[legs["V08_right"][p] for p in TWIN_PARAMS]])[:, None, :]
    three = cal._Problem(trials, cal.source_pairs(), "isa", realisations=3).evaluate(logp)[1]
    late = cal._Problem(trials, cal.source_pairs(), "isa", realisations=2, first_realisation=1)
    _loss, detail = late.evaluate(logp)
    # its draws are the 3-draw problem's second and third, and its "first" is its own first
    for n in range(2):
        assert np.array_equal(detail["series_by_realisation"][n][41],
                              three["series_by_realisation"][n + 1][41])
    assert np.array_equal(detail["series"][41], three["series_by_realisation"][1][41])
    with pytest.raises(ValueError, match="first_realisation"):
        cal._Problem(trials, [], "isa", first_realisation=-1)


def test_held_out_check_scores_the_searchs_draws_and_others_apart():
    from scipy.stats import spearmanr

    legs = twin_legs("isa")
    check = cal.held_out_check("isa", legs, fitted=2, held_out=2)
    fit, out = check["fitted"], check["held_out"]
    assert fit["realisations"] == [0, 1]
    assert out["realisations"] == [cal.HELD_OUT_FIRST, cal.HELD_OUT_FIRST + 1]
    # the search's part is the loss the search ranked by (its two draws' mean, without the prior)
    prob = cal._Problem(cal.source_trials(), cal.source_pairs(), "isa", realisations=2)
    logp = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])[:, None, :]
    loss = prob.evaluate(logp)[0][:, 0] - cal._prior(logp[:, 0] - prob.start)
    assert fit["loss"] == pytest.approx(loss.sum(), abs=0.006)
    # other draws, another loss; every Spearman within [-1, 1] and the mean above the smallest
    assert out["loss"] != fit["loss"] and out["loss_sd"] > 0
    assert all(-1 <= out["spearman_min"][m] <= out["spearman"][m] <= 1 for m in cal.METRICS)
    # one draw: its Spearman is the one score_legs' metrics give against the source
    one = cal.held_out_check("isa", legs, fitted=1, held_out=1)["fitted"]
    sim = cal.score_legs("isa", legs)["surrogate_metrics"]
    trials = cal.source_trials()
    a = np.array([np.nan if sim[str(t.test)]["emd_s"] is None else sim[str(t.test)]["emd_s"]
                  for t in trials])
    b = np.array([t.source["emd_s"] for t in trials])
    ok = np.isfinite(a) & np.isfinite(b)
    assert one["spearman"]["emd_s"] == pytest.approx(spearmanr(a[ok], b[ok])[0], abs=6e-4)
    assert one["loss_sd"] == 0.0


@pytest.mark.parametrize("kwargs, match", [
    ({"fitted": 0}, "must be >= 1"), ({"held_out": 0}, "must be >= 1"),
    ({"fitted": cal.HELD_OUT_FIRST + 1}, "has seen the held-out draws"),
])
def test_held_out_check_refuses_draws_it_cannot_hold_out(kwargs, match):
    with pytest.raises(ValueError, match=match):
        cal.held_out_check("isa", twin_legs("isa"), **kwargs)
    legs = dict(twin_legs("isa"))
    del legs["V03_left"]
    with pytest.raises(ValueError, match="no parameters for .'V03_left'."):
        cal.held_out_check("isa", legs)


def test_check_held_out_prints_every_law_of_a_file_with_its_own_draws(tmp_path, capsys):
    path = tmp_path / "twin.json"
    path.write_text(json.dumps({"ramp_s": twin_ramp_s(), "search": {"realisations": 1},
                                "laws": {"isa": {"search": {"realisations": 2}, "legs": {
                                    k: {"params": v} for k, v in twin_legs("isa").items()}}}}))
    assert cal.main(["--check-held-out", str(path), "--held-out", "1"]) == 0
    text = capsys.readouterr().out
    assert "isa: the search's 2 draw(s) of the surrogate's noise against 1 held out (from 1000)" \
        in text
    assert "| Spearman settling_held_s |" in text and "| loss |" in text
    with pytest.raises(SystemExit):
        cal.main(["--check-held-out", str(path), "--held-out", "-1"])


def test_held_out_check_runs_a_trial_on_its_own_key():
    from dataclasses import replace

    from pipeline.simulate.twin import trial_key

    legs = dict(twin_legs("isa"))
    own = {**legs["V08_right"], "m_max_nm": 1.3 * legs["V08_right"]["m_max_nm"]}
    legs["V08_right#41"] = own  # a per-trial twin's key: test 41 runs it, test 42 its leg's
    got = cal.held_out_check("isa", legs, fitted=1, held_out=1)["fitted"]["loss"]
    trials = [replace(t, leg=trial_key(t.leg, t.test)) if t.test == 41 else t
              for t in cal.source_trials()]
    prob = cal._Problem(trials, cal.source_pairs(), "isa")
    logp = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])[:, None, :]
    want = (prob.evaluate(logp)[0][:, 0] - cal._prior(logp[:, 0] - prob.start)).sum()
    assert "V08_right#41" in prob.legs
    assert got == pytest.approx(want, abs=0.006)
    base = cal.held_out_check("isa", twin_legs("isa"), fitted=1, held_out=1)["fitted"]["loss"]
    assert abs(got - base) > 0.1  # the own key's parameters ran, not the leg's


def test_held_out_check_takes_a_search_of_as_many_draws_as_it_holds_out_from(monkeypatch):
    monkeypatch.setattr(cal, "HELD_OUT_FIRST", 2)
    check = cal.held_out_check("isa", twin_legs("isa"), fitted=2, held_out=1)
    assert check["fitted"]["realisations"] == [0, 1] and check["held_out"]["realisations"] == [2, 2]
    with pytest.raises(ValueError, match="at most 2 draws"):
        cal.held_out_check("isa", twin_legs("isa"), fitted=3, held_out=1)


def _fake_held_out(seen):
    def held_out(law, legs, **kw):
        seen.append((law, sorted(legs), kw))
        part = {"realisations": [0, kw["fitted"] - 1], "loss": 1.0, "loss_sd": 0.0,
                "spearman": dict.fromkeys(cal.METRICS, 0.5),
                "spearman_min": dict.fromkeys(cal.METRICS, 0.4)}
        return {"fitted": part, "held_out": {**part, "realisations": [1000, 1000]}}
    return held_out


def test_a_search_checks_its_legs_on_its_own_draws_count(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(cal, "calibrate", lambda _law, **_kw: {
        "legs": {"V01_left": {"params": dict(cal.START)}}, "total_loss_surrogate": 1.0})
    monkeypatch.setattr(cal, "full_path_loss", _fake_full_path([]))
    monkeypatch.setattr(cal, "held_out_check", _fake_held_out(seen))
    assert cal.main(["--laws", "isa", "--realisations", "3", "--held-out", "4",
                     "--out", str(tmp_path / "run.json")]) == 0
    assert seen == [("isa", ["V01_left"], {"fitted": 3, "held_out": 4, "ramp_s": twin_ramp_s()})]


def test_check_held_out_runs_at_the_files_ramp(tmp_path, monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(cal, "held_out_check", _fake_held_out(seen))
    path = tmp_path / "twin.json"
    path.write_text(json.dumps({"ramp_s": 1.75, "laws": {
        "isa": {"legs": {"V01_left": {"params": dict(cal.START)}}}}}))
    assert cal.main(["--check-held-out", str(path)]) == 0
    # no search record: a search of one draw (the calibrations before --realisations)
    assert seen == [("isa", ["V01_left"], {"fitted": 1, "held_out": cal.HELD_OUT_REALISATIONS,
                                          "ramp_s": 1.75})]
    assert "isa: the search's 1 draw(s)" in capsys.readouterr().out


@pytest.mark.parametrize("extra, match", [
    (["--held-out", "0"], "--check-held-out checks on --held-out N >= 1 draws"),
    (["--ramp-s", "2.0"], "--ramp-s is for a search or --select"),
    (["--realisations", "3"], "--check-held-out reads the draws"),
    (["--profile", "x.json"], "--check-held-out only prints"),
    (["--merge", "x.json"], "--check-held-out only prints"),
    (["--select", "x.json"], "--check-held-out only prints"),
])
def test_check_held_out_refuses_what_it_would_ignore(tmp_path, monkeypatch, capsys, extra, match):
    monkeypatch.setattr(cal, "held_out_check", _fake_held_out([]))
    path = tmp_path / "twin.json"
    path.write_text(json.dumps({"ramp_s": 2.5, "laws": {}}))
    with pytest.raises(SystemExit):
        cal.main(["--check-held-out", str(path), *extra])
    assert match in capsys.readouterr().err


def test_a_search_of_more_draws_than_it_can_hold_out_is_refused_before_it_runs(monkeypatch,
                                                                               capsys):
    monkeypatch.setattr(cal, "calibrate", lambda *_a, **_k: pytest.fail("the search ran"))
    with pytest.raises(SystemExit):
        cal.main(["--laws", "isa", "--realisations", str(cal.HELD_OUT_FIRST + 1)])
    assert "--held-out 0" in capsys.readouterr().err


def test_held_out_check_leaves_a_spearman_no_draw_defines_empty():
    # legs too weak to reach any target: no first passage, so no rank correlation to report;
    # the JSON a search writes holds null there, not NaN (which strict JSON readers refuse)
    legs = {k: {**v, "m_max_nm": 0.05 * v["m_max_nm"]} for k, v in twin_legs("isa").items()}
    check = cal.held_out_check("isa", legs, fitted=1, held_out=1)
    for part in check.values():
        assert part["spearman"]["ppm_s"] is None and part["spearman_min"]["ppm_s"] is None
        assert -1 <= part["spearman"]["emd_s"] <= 1  # the onset is still there to rank
    json.dumps(check, allow_nan=False)
    text = cal._held_out_text("isa", check)
    assert "| Spearman ppm_s | - | - (-) |" in text
def test_a_per_trial_search_of_some_legs_keeps_the_other_trials_legs(tmp_path, monkeypatch):
    # --per-trial --legs V08_right searches tests 41 and 42; the file still holds every other
    # trial's own leg from --warm, and the whole twin is re-scored as the search scored its part
    warm_legs = twin_legs("isa", per_trial=True)
    warm = tmp_path / "warm.json"
    earlier = {"file": "first.json", "provenance": "python -m pipeline.simulate.calibrate A"}
    warm.write_text(json.dumps({"ramp_s": 2.5, "provenance": ["merge B", "merge C"],
                                "laws": {"isa": {"warm_from": earlier, "legs": {
                                    k: {"params": v} for k, v in warm_legs.items()}}}}))
    new = {k: {"params": {**warm_legs[k], "b_nms": 5.0}} for k in ("V08_right#41", "V08_right#42")}
    seen = {}
    monkeypatch.setattr(cal, "calibrate", lambda _law, **kw: seen.update(search=kw) or {
        "legs": new, "total_loss_surrogate": 1.0})

    def score(_law, legs, prob=None, **_kw):
        seen.update(keys={t.leg for t in prob.trials}, realisations=prob.realisations)
        return {"legs": {k: {"params": legs[k], "loss_surrogate": 2.0} for k in prob.legs},
                "total_loss_surrogate": 92.0}

    monkeypatch.setattr(cal, "score_legs", score)
    monkeypatch.setattr(cal, "full_path_loss", _fake_full_path([]))
    out = tmp_path / "run.json"
    assert cal.main(["--laws", "isa", "--per-trial", "--warm", str(warm), "--legs", "V08_right",
                     "--ramp-s", "2.5", "--realisations", "2", "--held-out", "0",
                     "--out", str(out)]) == 0
    assert seen["search"]["legs"] == ["V08_right"] and seen["search"]["per_trial"] is True
    legs = json.loads(out.read_text())["laws"]["isa"]["legs"]
    assert set(legs) == set(warm_legs)
    assert legs["V08_right#41"]["params"]["b_nms"] == 5.0
    assert legs["V02_right#8"]["params"] == warm_legs["V02_right#8"]
    assert legs["V02_right"]["session_leg"] is True
    # scored on every trial, each on its own leg, under the search's draws
    assert seen["keys"] == {k for k in warm_legs if "#" in k} and seen["realisations"] == 2
    assert json.loads(out.read_text())["laws"]["isa"]["total_loss_surrogate"] == 92.0
    # the file names the commands its legs come from, back to the first search that recorded one
    assert json.loads(out.read_text())["laws"]["isa"]["warm_from"] == {
        "file": "warm.json", "provenance": ["merge B", "merge C"], "warm_from": earlier}


@pytest.mark.parametrize("content, match", [
    (None, "cannot read it"),
    ("{not json", r"not JSON \(line 1, column 2"),
    ("[1, 2]", 'no "laws" object'),
    ('{"laws": {"isa": {"legs": 3}}}', "law 'isa' has no \"legs\" object"),
    ('{"laws": {"isa": {"legs": {"V01_left": {"m_max_nm": 1}}}}}',
     "leg 'V01_left' of law 'isa' has no \"params\" object"),
])
@pytest.mark.parametrize("option", ["--warm", "--select", "--merge", "--profile",
                                    "--check-held-out"])
def test_every_file_option_names_the_file_and_what_it_lacks(tmp_path, capsys, option, content,
                                                            match):
    path = tmp_path / "twin.json"
    if content is not None:
        path.write_text(content)
    argv = {"--warm": ["--laws", "isa", "--warm", str(path)],
            "--select": ["--laws", "isa", "--select", str(path)],
            "--merge": ["--merge", str(path)],
            "--profile": ["--profile", str(path)],
            "--check-held-out": ["--check-held-out", str(path)]}[option]
    assert cal.main([*argv, "--out", str(tmp_path / "out.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {option} {path}: ")
    assert re.search(match, err[0])
    assert not (tmp_path / "out.json").exists()

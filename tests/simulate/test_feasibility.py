"""The linear feasibility analysis against python-control, closed forms and its documented finding."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
from scipy.optimize import brentq

from pipeline.simulate import feasibility
from pipeline.simulate.calibrate import source_trials
from pipeline.simulate.feasibility import (
    SETTLING_BAND,
    closed_loop_poles,
    cohort_feasibility,
    gain_gap,
    leg_feasibility,
    leg_zoh,
    main,
    overshoot_settling,
    parameter_grid,
    slowest_decay_per_s,
    step_response,
)
from pipeline.simulate.stimulator import law_gains

# (tau s, dead time s, Ts s): whole and fractional delays at both of the source's log periods
PLANTS = [(0.5, 0.0, 0.05), (2.0, 0.0325, 0.05), (8.0, 0.1675, 0.05), (1.2, 0.35, 0.1),
          (0.3, 0.1, 0.1), (4.0, 0.255, 0.1)]
# (gain deg/Vpp, tau, dead time, Ts, Kc, Tc, law): stable loops under each law
LOOPS = [(0.8, 2.0, 0.0325, 0.05, 3.99, 3.5, "isa"), (0.3, 0.5, 0.1675, 0.05, 1.65, 8.8, "pi"),
         (1.5, 4.0, 0.255, 0.1, 1.78, 2.74, "ip"), (0.2, 1.2, 0.35, 0.1, 1.78, 2.74, "pi"),
         (2.0, 8.0, 0.1, 0.1, 3.99, 3.5, "isa")]


def fopdt_zoh(tau, dead, ts):
    """:func:`leg_zoh`'s first-order leg as ``y[k+1] = phi y[k] + g0 u[k-d] + g1 u[k-d-1]``."""
    num, den, d = leg_zoh(tau, dead, ts)
    return -den[..., 1], num[..., 0], num[..., 1], d


def _delayed_plant(gain, tau, dead, ts):
    """The ZOH leg K (g0 z + g1) / (z^(d+1) (z - phi)) in python-control, from fopdt_zoh."""
    phi, g0, g1, d = (float(v) for v in fopdt_zoh(tau, dead, ts))
    return ct.tf([gain * g0, gain * g1], np.r_[1.0, -phi, np.zeros(int(d) + 1)], ts)


@pytest.mark.parametrize(("tau", "dead", "ts"), PLANTS)
def test_zoh_discretisation_matches_a_fine_python_control_c2d(tau, dead, ts):
    # independent: c2d at Ts/m, the dead time as whole fine steps, the input held for m of them
    m = 40
    h = ts / m
    fine = ct.c2d(ct.tf([1.0], [tau, 1.0]), h, "zoh")
    q = round(dead / h)
    assert abs(q * h - dead) < 1e-12
    n = 30
    u = np.zeros(n * m)
    u[q:q + m] = 1.0  # u[0] = 1 held over the first period, arriving after the dead time
    _, y_fine = ct.forced_response(fine, np.arange(n * m) * h, u)
    phi, g0, g1, d = fopdt_zoh(tau, dead, ts)
    y = np.zeros(n)
    y[d + 1] = g0
    for k in range(d + 2, n):
        y[k] = phi * y[k - 1] + (g1 if k == d + 2 else 0.0)
    np.testing.assert_allclose(y, np.asarray(y_fine)[::m], atol=1e-12)


@pytest.mark.parametrize("loop", LOOPS)
def test_closed_loop_poles_match_python_control(loop):
    gain, tau, dead, ts, kc, tc, law = loop
    ki, kp, _b = law_gains(kc, tc, law)
    z = ct.tf([1.0, 0.0], [1.0], ts)
    ctrl = ki * ts / 2 * (z + 1) / (z - 1) + kp
    ref = ct.poles(ct.feedback(ctrl * _delayed_plant(gain, tau, dead, ts), 1))
    mine = closed_loop_poles(gain, tau, dead, ki, kp, ts)
    mine = mine[np.isfinite(mine)]
    assert mine.size == ref.size
    assert max(np.min(np.abs(ref - p)) for p in mine) < 1e-9
    rate = slowest_decay_per_s(ref, ts)
    assert slowest_decay_per_s(mine, ts) == pytest.approx(rate, rel=1e-9)


@pytest.mark.parametrize("loop", LOOPS)
def test_step_response_matches_python_control(loop):
    gain, tau, dead, ts, kc, tc, law = loop
    n, r = 600, 30.0
    y_ref = _reference_step(_delayed_plant(gain, tau, dead, ts), kc, tc, law, ts, n, r)
    y = step_response(gain, tau, dead, kc, tc, law, ts, r, n)
    np.testing.assert_allclose(y[:, 0], y_ref, atol=1e-8 * r)


def _reference_step(plant, kc, tc, law, ts, n, r):
    """python-control's response of the law's loop around ``plant`` to a setpoint step ``r``."""
    ki, kp, _b = law_gains(kc, tc, law)
    z = ct.tf([1.0, 0.0], [1.0], ts)
    integ = ki * ts / 2 * (z + 1) / (z - 1)
    if law == "ip":
        # setpoint through the integrator only; the engine's first row (r[-1] = r) adds a
        # persistent ki Ts/2 r to u
        sys = ct.feedback(plant, integ + kp) * (integ + ki * ts / 2)
    else:
        sys = ct.feedback((integ + kp) * plant, 1)
    _, y_ref = ct.forced_response(sys, np.arange(n) * ts, np.full(n, r))
    return np.asarray(y_ref).ravel()


def test_step_response_broadcasts_one_column_per_leg():
    y = step_response(np.array([0.5, 1.0]), 2.0, np.array([0.05, 0.12]), 1.65, 8.8, "pi", 0.05,
                      30.0, 200)
    one = step_response(1.0, 2.0, 0.12, 1.65, 8.8, "pi", 0.05, 30.0, 200)
    assert y.shape == (200, 2)
    np.testing.assert_array_equal(y[:, 1], one[:, 0])


def test_metrics_on_closed_form_responses():
    ts, r = 1e-3, 30.0
    t = np.arange(int(40.0 / ts)) * ts
    # first order: never passes the target (overshoot 0), enters the band at T ln(1/band)
    T = 2.0
    first = r * (1.0 - np.exp(-t / T))
    # second order, zeta 0.5: first peak exp(-pi zeta / sqrt(1 - zeta^2))
    zeta, wn = 0.5, 3.0
    wd = wn * math.sqrt(1 - zeta * zeta)

    def dev(tt):
        return -np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta * zeta)
                                           * np.sin(wd * tt))

    second = r * (1.0 + dev(t))
    over, settle = overshoot_settling(np.stack([first, second], axis=1), r, ts)
    assert over[0] == 0.0
    assert settle[0] == pytest.approx(T * math.log(1 / SETTLING_BAND), abs=1e-4)
    assert over[1] == pytest.approx(r * math.exp(-math.pi * zeta / math.sqrt(1 - zeta * zeta)),
                                    rel=1e-5)
    # the last time |dev| = band: between the last extremum outside the band and the next
    ext = np.arange(1, 40) * math.pi / wd
    last = ext[np.abs(dev(ext)) > SETTLING_BAND][-1]
    exact = brentq(lambda tt: abs(dev(tt)) - SETTLING_BAND, last, last + math.pi / wd)
    assert settle[1] == pytest.approx(exact, abs=1e-4)


def test_unsettled_response_has_no_settling_time():
    ts, r = 0.05, 30.0
    t = np.arange(400) * ts
    _, settle = overshoot_settling((r * (1 + 0.2 * np.sin(2 * t)))[:, None], r, ts)
    assert np.isnan(settle[0])



def test_settling_is_the_held_entry_of_a_response_that_oscillates_late():
    # First order (T = 2 s) to the target, in the band from T ln 20 = 5.99 s, held to 20 s, then
    # an oscillation of 20 % that never settles: the source's TA is the start of that stay (the
    # held entry); a final entry there is none.
    ts, r, T = 0.05, 30.0, 2.0
    t = np.arange(int(40.0 / ts)) * ts
    y = r * (1.0 - np.exp(-t / T)) + np.where(t > 20.0, 0.2 * r * np.sin(2.0 * (t - 20.0)), 0.0)
    _, settle = overshoot_settling(y[:, None], r, ts)
    assert settle[0] == pytest.approx(T * math.log(1 / SETTLING_BAND), abs=2e-3)

def test_slowest_decay_counts_oscillating_and_unstable_modes_only():
    ts = 0.1
    ring = 0.9 * np.exp(1j * np.array([0.3, -0.3]))
    assert slowest_decay_per_s(np.r_[ring, 0.5, 0.99], ts) == pytest.approx(-math.log(0.9) / ts)
    assert slowest_decay_per_s(np.r_[ring, 1.05], ts) == pytest.approx(-math.log(1.05) / ts)
    assert slowest_decay_per_s(np.r_[0.5, -0.8, np.nan], ts) == pytest.approx(-math.log(0.8) / ts)
    assert slowest_decay_per_s(np.array([0.2, 0.99]), ts) == math.inf


@pytest.fixture(scope="module")
def coarse():
    return {(r.leg, r.law): r for r in cohort_feasibility(grid="coarse")}


def test_the_finding_on_the_coarse_grid(coarse):
    legs = sorted({leg for leg, _law in coarse})
    assert len(legs) == 15
    for law in ("isa", "pi"):
        res = coarse["V07_left", law]
        assert res.feasible and res.n_feasible > 0 and res.score <= 1.0
        lo, hi = res.gain_range
        assert 0.05 <= lo <= hi <= 20.0
    for law in ("ip", "pi", "isa"):
        res = coarse["V02_right", law]
        assert not res.feasible and res.gain_range is None and res.score > 2.0
    # V11 right: tests 45 and 46 ask for disjoint gains; under I-P test 46 alone is unmet
    assert coarse["V11_right", "pi"].binding == coarse["V11_right", "isa"].binding == (45, 46)
    assert coarse["V11_right", "ip"].binding == (46, 46)
    assert coarse["V11_right", "ip"].trial_gain_ranges[46] is None
    gap = coarse["V11_right", "isa"].binding_gap
    assert (gap.low_test, gap.high_test) == (45, 46) and gap.log_gap > 0.5
    # legs feasible per law on the coarse grid (the fine grid: docs/simulation.md)
    counts = {law: sum(coarse[leg, law].feasible for leg in legs) for law in ("ip", "pi", "isa")}
    assert counts == {"ip": 3, "pi": 7, "isa": 7}
    everywhere = {leg for leg in legs if not any(coarse[leg, law].feasible
                                                 for law in ("ip", "pi", "isa"))}
    assert {"V02_right", "V03_right", "V06_left", "V11_right"} <= everywhere


def test_feasible_iff_score_within_one(coarse):
    for res in coarse.values():
        assert res.feasible == (res.score <= 1.0) == (res.n_feasible > 0)
        assert res.binding_score <= res.score + 1e-12


def test_gain_gap_finds_the_closest_common_slice():
    axes = (np.array([1.0, 2.0, 4.0, 8.0]), np.array([1.0, 2.0]), np.array([0.1]))
    a = np.zeros((4, 2, 1), bool)
    b = np.zeros((4, 2, 1), bool)
    a[:2, 0] = True  # K 1-2 at tau 1 only
    b[3, 0] = True  # K 8 at tau 1 ...
    b[2, 1] = True  # ... and K 4 at tau 2, where a has nothing
    gap = gain_gap((5, 6), (a, b), axes)
    assert (gap.tau_s, gap.low_test, gap.high_test) == (1.0, 5, 6)
    assert (gap.low_max_deg_per_vpp, gap.high_min_deg_per_vpp) == (2.0, 8.0)
    assert gap.log_gap == pytest.approx(math.log(4.0))
    assert gain_gap((6, 5), (b, a), axes).low_test == 5
    b[:, 0] = False
    assert gain_gap((5, 6), (a, b), axes) is None


def test_batching_the_grid_changes_nothing(monkeypatch, coarse):
    trials = [t for t in source_trials() if t.leg == "V07_left"]
    monkeypatch.setattr(feasibility, "_BATCH_COLUMNS", 50)
    assert leg_feasibility(trials, "isa", "coarse") == coarse["V07_left", "isa"]


def test_parameters_are_validated():
    with pytest.raises(ValueError, match="grid must be one of"):
        parameter_grid("medium")
    trials = source_trials()
    with pytest.raises(ValueError, match="one leg's"):
        leg_feasibility(trials[:8], "isa")
    with pytest.raises(ValueError, match="law must be one of"):
        leg_feasibility([t for t in trials if t.leg == "V09_right"], "pid")


def test_cli_prints_the_table(capsys):
    assert main(["--grid", "coarse", "--laws", "isa", "--legs", "V09_right", "V11_right"]) == 0
    out = capsys.readouterr().out
    assert "isa: 1/2 legs feasible" in out
    assert "isa V11_right: infeasible" in out
    assert main(["--grid", "coarse", "--legs", "V99_left"]) == 2
    assert "unknown legs ['V99_left']" in capsys.readouterr().err


# --- the shank family: (tau s, zeta, wn rad/s, dead time s, Ts s); light and heavy damping, the
# twin's natural frequencies at 22 / 30 / 40 deg, whole and fractional delays
SHANKS = [(1.3, 0.31, 4.99, 0.1675, 0.05), (0.4, 0.14, 5.34, 0.0, 0.05),
          (4.0, 1.0, 4.51, 0.255, 0.1), (0.8, 3.3, 4.99, 0.35, 0.1)]
SHANK_LOOPS = [(0.8, 1.3, 0.1675, 0.05, 0.31, 4.99, 3.99, 3.5, "isa"),
               (0.3, 0.5, 0.0325, 0.05, 0.64, 5.34, 1.65, 8.8, "pi"),
               (1.5, 4.0, 0.255, 0.1, 2.0, 4.51, 1.78, 2.74, "ip"),
               (2.0, 2.0, 0.1, 0.1, 0.14, 4.99, 1.78, 2.74, "isa")]


def _shank_ss(tau, zeta, wn):
    return ct.ss(ct.tf([1.0], [tau, 1.0]) * ct.tf([wn * wn], [1.0, 2 * zeta * wn, wn * wn]))


def _delayed_shank(gain, tau, zeta, wn, dead, ts):
    """The ZOH shank leg K num(z) / (z^(d+1) den(z)) in python-control, from leg_zoh."""
    num, den, d = feasibility.leg_zoh(tau, dead, ts, zeta, wn)
    return ct.tf(gain * num, np.r_[den, np.zeros(int(d) + 1)], ts)


@pytest.mark.parametrize(("tau", "zeta", "wn", "dead", "ts"), SHANKS)
def test_shank_zoh_matches_a_fine_python_control_c2d(tau, zeta, wn, dead, ts):
    # independent: the third-order state space c2d'd at Ts/m, the dead time as whole fine steps
    m = 40
    h = ts / m
    fine = ct.c2d(_shank_ss(tau, zeta, wn), h, "zoh")
    q = round(dead / h)
    assert abs(q * h - dead) < 1e-12
    n = 80
    u = np.zeros(n * m)
    u[q:q + m] = 1.0  # one held pulse
    _, y_fine = ct.forced_response(fine, np.arange(n * m) * h, u)
    pulse = np.zeros(n)
    pulse[0] = 1.0
    _, y = ct.forced_response(_delayed_shank(1.0, tau, zeta, wn, dead, ts), np.arange(n) * ts,
                              pulse)
    np.testing.assert_allclose(np.asarray(y).ravel(), np.asarray(y_fine)[::m], atol=1e-12)
    num, den, _d = feasibility.leg_zoh(tau, dead, ts, zeta, wn)
    assert num.sum() == pytest.approx(den.sum(), rel=1e-9)  # unit static gain


@pytest.mark.parametrize("loop", SHANK_LOOPS)
def test_shank_closed_loop_poles_and_step_match_python_control(loop):
    gain, tau, dead, ts, zeta, wn, kc, tc, law = loop
    ki, kp, _b = law_gains(kc, tc, law)
    z = ct.tf([1.0, 0.0], [1.0], ts)
    integ = ki * ts / 2 * (z + 1) / (z - 1)
    plant = _delayed_shank(gain, tau, zeta, wn, dead, ts)
    ref = ct.poles(ct.feedback((integ + kp) * plant, 1))
    mine = closed_loop_poles(gain, tau, dead, ki, kp, ts, zeta, wn)
    mine = mine[np.isfinite(mine)]
    assert mine.size == ref.size == int(feasibility.leg_zoh(tau, dead, ts)[2]) + 5
    assert max(np.min(np.abs(ref - p)) for p in mine) < 1e-9
    assert slowest_decay_per_s(mine, ts) == pytest.approx(slowest_decay_per_s(ref, ts), rel=1e-9)
    n, r = 600, 30.0
    y = step_response(gain, tau, dead, kc, tc, law, ts, r, n, zeta, wn)
    np.testing.assert_allclose(y[:, 0], _reference_step(plant, kc, tc, law, ts, n, r),
                               atol=1e-8 * r)


def test_shank_modes_are_the_twin_linearisation():
    from pipeline.simulate.calibrate import START
    from pipeline.simulate.leg import linearise
    from pipeline.simulate.twin import twin_leg

    for target in (22.0, 30.0, 40.0):
        lin = linearise(twin_leg(START), target)
        wn, crit, _k = feasibility.shank_modes(target)
        assert wn == pytest.approx(lin.wn_rad_s, rel=1e-12)
        assert START["b_nms"] / crit == pytest.approx(lin.zeta, rel=1e-12)
    assert feasibility.shank_modes(30.0)[0] == pytest.approx(4.99, abs=0.005)
    zeta = parameter_grid("coarse", "shank")[3]
    assert zeta[0] * feasibility.shank_modes(30.0)[1] == pytest.approx(0.5)
    assert zeta[-1] * feasibility.shank_modes(30.0)[1] == pytest.approx(12.0)


def test_trial_leg_is_linearise_on_a_q_plus_i_trial(monkeypatch):
    from pipeline.simulate.calibrate import START
    from pipeline.simulate.leg import linearise, recruitment_slope
    from pipeline.simulate.twin import twin_leg

    leg = twin_leg(START)
    for trial in [t for t in source_trials() if t.ratio > 0][:3]:
        lin = linearise(leg, trial.target_deg, ham_ratio=trial.ratio)
        # the quadriceps' own gain at linearise's operating point, deg/Vpp
        quad = math.degrees(leg.m_max_nm * float(recruitment_slope(
            lin.v_eq_vpp, leg.v_th_vpp, leg.v_sat_vpp)) / feasibility.shank_modes(
            trial.target_deg)[2])
        monkeypatch.setattr(feasibility, "COCONTRACTION_VEQ_VPP", lin.v_eq_vpp)
        zeta_ref = leg.b_nms / feasibility.shank_modes(feasibility.ZETA_REF_DEG)[1]
        gain, zeta, wn = feasibility.trial_leg(trial, "shank", np.array([quad]),
                                               np.array([zeta_ref]))
        assert gain[0] == pytest.approx(lin.kp_deg_per_v, rel=1e-9)
        assert zeta[0] == pytest.approx(lin.zeta, rel=1e-9)
        assert wn[0] == pytest.approx(lin.wn_rad_s, rel=1e-12)
        # the hamstrings' part: the gain drop and the extra damping ratio
        assert 0.015 < quad - gain[0] < 0.05
        assert lin.zeta - zeta_ref * feasibility.shank_modes(feasibility.ZETA_REF_DEG)[1] / (
            feasibility.shank_modes(trial.target_deg)[1]) > 0.02


@pytest.fixture(scope="module")
def shank_coarse():
    by_leg = {}
    for t in source_trials():
        by_leg.setdefault(t.leg, []).append(t)
    return by_leg


@pytest.mark.parametrize("leg", ["V05_left", "V05_right"])
def test_pruning_keeps_every_feasible_point(shank_coarse, leg):
    full = leg_feasibility(shank_coarse[leg], "isa", "coarse", "shank", prune=False)
    pruned = leg_feasibility(shank_coarse[leg], "isa", "coarse", "shank")
    assert pruned.pruned and not full.pruned and full.feasible
    for name in ("feasible", "n_feasible", "gain_range", "tau_range", "delay_range",
                 "zeta_range", "score", "best"):
        assert getattr(pruned, name) == getattr(full, name), name


def test_pruned_score_of_an_infeasible_leg_is_a_lower_bound(shank_coarse):
    full = leg_feasibility(shank_coarse["V02_right"], "isa", "coarse", "shank", prune=False)
    pruned = leg_feasibility(shank_coarse["V02_right"], "isa", "coarse", "shank")
    assert not full.feasible and not pruned.feasible
    assert 1.0 < pruned.score <= full.score


def test_the_overdamped_shank_gives_the_first_order_verdict(monkeypatch, shank_coarse, coarse):
    # zeta large: the shank cannot overshoot by itself and the leg acts as a first-order lag
    # (time constant tau + 2 zeta / wn), so the verdict is the first-order one
    monkeypatch.setitem(feasibility.GRIDS, "shank", {"coarse": (14, 7, 4, 1)})
    monkeypatch.setattr(feasibility, "DAMPING_RANGE_NMS", (12.0, 12.0))
    for leg in ("V07_left", "V09_right", "V02_right", "V11_right"):
        res = leg_feasibility(shank_coarse[leg], "isa", "coarse", "shank")
        assert res.zeta_range in (None, (pytest.approx(3.32, abs=0.01),) * 2)
        assert res.feasible == coarse[leg, "isa"].feasible, leg


def test_a_feasible_first_order_point_stays_feasible_with_a_stiff_shank(monkeypatch, coarse):
    # the shank's second order far faster than the hold (wn 1000 rad/s, zeta 1): the shank leg
    # is the first-order one within 2 ms of lag, and the first-order best point still passes
    res = coarse["V07_left", "isa"]
    trials = [t for t in source_trials() if t.leg == "V07_left"]
    monkeypatch.setattr(feasibility, "shank_modes",
                        lambda _t: (np.float64(1000.0), np.float64(1.0), np.float64(1e9)))
    point = tuple(np.array([v]) for v in res.best) + (np.array([1.0]),)
    for t in trials:
        shank = feasibility._trial_miss(t, "isa", "shank", point)
        first = feasibility._trial_miss(t, "isa", "fopdt", point[:3])
        assert shank[0] <= 1.0
        assert shank[0] == pytest.approx(first[0], abs=0.05)


def test_the_family_changes_the_verdict_on_the_coarse_grid(shank_coarse, coarse):
    # V07 right: a first-order leg passes under ISA, the twin's 5 rad/s shank cannot; V01 right
    # under PI the other way round (docs/simulation.md, the fine-grid table)
    v07 = leg_feasibility(shank_coarse["V07_right"], "isa", "coarse", "shank")
    assert coarse["V07_right", "isa"].feasible and not v07.feasible
    v01 = leg_feasibility(shank_coarse["V01_right"], "pi", "coarse", "shank")
    assert not coarse["V01_right", "pi"].feasible and v01.feasible
    assert v01.zeta_range is not None and v01.tau_range[0] >= 1.0


def test_family_is_validated():
    with pytest.raises(ValueError, match="family must be one of"):
        parameter_grid("coarse", "fourth")
    with pytest.raises(ValueError, match="both zeta and wn_rad_s"):
        feasibility.leg_zoh(1.0, 0.1, 0.05, zeta=0.5)


def test_cli_runs_the_shank_family(capsys):
    assert main(["--grid", "coarse", "--family", "shank", "--laws", "isa", "--legs",
                 "V09_right", "V02_right"]) == 0
    out = capsys.readouterr().out
    assert "isa: 1/2 legs feasible" in out
    assert "isa V09_right: feasible at" in out and "zeta" in out
    assert "isa V02_right: infeasible, score >" in out

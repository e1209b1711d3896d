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
    fopdt_zoh,
    gain_gap,
    leg_feasibility,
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
    ki, kp, _b = law_gains(kc, tc, law)
    z = ct.tf([1.0, 0.0], [1.0], ts)
    integ = ki * ts / 2 * (z + 1) / (z - 1)
    plant = _delayed_plant(gain, tau, dead, ts)
    if law == "ip":
        # setpoint through the integrator only; the engine's first row (r[-1] = r) adds a
        # persistent ki Ts/2 r to u
        sys = ct.feedback(plant, integ + kp) * (integ + ki * ts / 2)
    else:
        sys = ct.feedback((integ + kp) * plant, 1)
    n, r = 600, 30.0
    _, y_ref = ct.forced_response(sys, np.arange(n) * ts, np.full(n, r))
    y = step_response(gain, tau, dead, kc, tc, law, ts, r, n)
    np.testing.assert_allclose(y[:, 0], np.asarray(y_ref).ravel(), atol=1e-8 * r)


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

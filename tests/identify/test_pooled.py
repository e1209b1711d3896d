"""Pooled simulation-error fits, delay-first ARX, the session's class choice and drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.identify.delay_arx import select_arx_delay_first
from pipeline.identify.plant import (
    FirstOrderPlant,
    HammersteinPlant,
    SecondOrderPlant,
    ThirdOrderPlant,
)
from pipeline.identify.pooled import (
    Experiment,
    fit_hammerstein,
    fit_pooled,
    fit_second_order,
    simulate_experiments,
)
from pipeline.identify.session_plant import fit_drift, select_session_plant
from pipeline.identify.synthetic import simulate_sessions


def _steps(plant, dts=(0.05, 0.1), levels=(80.0, 140.0)):
    """Noise-free pulse trials at two sample periods and two amplitudes (rest before each)."""
    out = []
    for i, (dt, v) in enumerate(zip(dts, levels, strict=True)):
        t = np.arange(0.0, 10.0, dt)
        u = np.where((t >= 1.0) & (t < 6.0), v, 0.0) + np.where((t >= 3.0) & (t < 4.0), 30.0, 0)
        out.append(Experiment(u, plant.simulate(u, dt), dt, label=f"t{i}"))
    return out


@pytest.mark.parametrize("plant", [FirstOrderPlant(0.3, 0.8, 0.37),
                                   SecondOrderPlant(0.4, 2.5, 0.45, 0.23),
                                   HammersteinPlant(FirstOrderPlant(0.5, 1.1, 0.28), 27.0)],
                         ids=["first", "second", "hammerstein"])
def test_noise_free_pooled_fit_recovers_the_plant(plant):
    exps = _steps(plant)
    fit = fit_pooled(exps, plant.kind)
    np.testing.assert_allclose(fit.plant.theta, plant.theta, rtol=1e-5, atol=1e-6)
    assert fit.fit_pct == pytest.approx(100.0, abs=1e-3)
    assert fit.n_experiments == 2 and fit.n_samples == sum(e.y_deg.size for e in exps)


def test_each_trial_starts_from_its_own_rest():
    """Two trials fitted together are not one long record: the second starts at rest again."""
    plant = FirstOrderPlant(0.3, 2.0, 0.2)
    e1, e2 = _steps(plant, dts=(0.05, 0.05))
    joined = np.concatenate([e1.u_vpp, e2.u_vpp])
    assert not np.allclose(plant.simulate(joined, 0.05)[e1.u_vpp.size:], e2.y_deg)
    sims = simulate_experiments(plant, [e1, e2])
    np.testing.assert_allclose(sims[1], e2.y_deg)


def test_second_order_and_hammerstein_wrappers_have_covariances():
    rng = np.random.default_rng(0)
    so = SecondOrderPlant(0.4, 2.5, 0.45, 0.23)
    noisy = [Experiment(e.u_vpp, e.y_deg + rng.normal(0, 0.15, e.y_deg.size), e.dt_s)
             for e in _steps(so)]
    fit = fit_second_order(noisy)
    assert fit.plant.cov.shape == (4, 4)
    assert all(v > 0 for v in fit.plant.se.values())
    h = fit_hammerstein(noisy, linear="second_order")
    assert h.plant.linear_kind == "second_order"
    assert h.plant.names[-1] == "threshold_vpp" and h.plant.cov.shape == (5, 5)


def test_zero_input_is_empty_with_a_reason():
    fit = fit_pooled([Experiment(np.zeros(50), np.zeros(50), 0.05)])
    assert fit.plant is None and "zero" in fit.reasons["plant"]


def test_experiment_validates():
    with pytest.raises(ValueError, match="same|one length"):
        Experiment(np.zeros(10), np.zeros(9), 0.05)
    with pytest.raises(ValueError, match="finite"):
        Experiment(np.full(10, np.nan), np.zeros(10), 0.05)
    with pytest.raises(ValueError, match="dt_s"):
        Experiment(np.zeros(10), np.zeros(10), 0.0)


def _sessions(plants, **kw):
    return simulate_sessions(plants, seed=3, closed_loop=((2.0, 1.5, 30.0), (1.5, 1.5, 30.0)),
                             **kw)


def test_delay_first_arx_lists_unstable_candidates_and_never_selects_them():
    # An integrating plant: least squares puts A's root on either side of the unit circle.
    rng = np.random.default_rng(4)
    u = np.where(rng.random(400) < 0.5, 0.0, 1.0)
    y = np.cumsum(np.concatenate([np.zeros(3), 0.02 * u[:-3]])) + rng.normal(0, 0.05, 400)
    e1, e2 = Experiment(u[:200], y[:200], 0.05, "a"), Experiment(u[200:], y[200:] - y[200], 0.05,
                                                                    "b")
    sel = select_arx_delay_first(e1, e2)
    unstable = [c for c in sel.candidates if c.get("stable") is False]
    assert unstable, "expected at least one unstable candidate on an integrating plant"
    assert all("unstable" in c["reason"] for c in unstable)
    assert sel.plant is None or sel.plant.stable


def test_arx_parsimony_rule_and_labels():
    s = _sessions([FirstOrderPlant(0.3, 1.2, 0.4)])[0]
    sel = select_arx_delay_first(s[1], s[2], first_order_delay_s=0.4)
    ok = [c for c in sel.candidates if c["reason"] is None]
    best = max(c["val_fit_pct"] for c in ok)
    near = [c for c in ok if c["val_fit_pct"] >= best - 1.0]
    smallest = min(near, key=lambda c: (c["na"] + c["nb"], c["na"]))
    assert (sel.plant.a.size - 1, sel.plant.b.size) == (smallest["na"], smallest["nb"])
    d = sel.to_dict()
    assert "fit_pred_pct_one_step" in d and "fit_pred_pct" not in d
    assert d["arx_delay_s"] == pytest.approx((d["nk"] - 1) * 0.05)
    assert abs(d["nk"] - (1 + 0.4 / 0.05)) <= 1 and d["nk_first_order"] == 9
    assert d["aic_choice"] is not None and d["fpe_choice"] is not None


def test_smoothed_angle_shortens_the_arx_delay():
    """The issue's example: the RTS-smoothed angle moves before the stimulus can act."""
    from pipeline.analysis.smoothing import smooth_angle

    s = _sessions([FirstOrderPlant(0.6, 3.0, 0.4)])[0]
    recorded = select_arx_delay_first(s[0], s[1])
    smoothed = []
    for e in s[:2]:
        t = e.dt_s * np.arange(e.y_deg.size)
        sm = smooth_angle(t, e.y_deg, quantisation_deg=270 / 1024, baseline_window=(0.0, 1.0))
        smoothed.append(Experiment(e.u_vpp, sm.angle, e.dt_s))
    on_smoothed = select_arx_delay_first(smoothed[0], smoothed[1])
    assert abs(recorded.nk - 9) <= 1
    assert on_smoothed.nk < recorded.nk


@pytest.mark.parametrize(("plant", "expected"), [
    (FirstOrderPlant(0.3, 1.2, 0.4), "first_order"),
    (SecondOrderPlant(0.3, 2.0, 0.35, 0.3), "second_order"),
    (ThirdOrderPlant(0.3, 2.5, 4.0, 0.2, 0.1), "third_order"),
    (HammersteinPlant(FirstOrderPlant(0.4, 1.2, 0.3), 30.0), "hammerstein"),
], ids=["first", "second", "third", "hammerstein"])
def test_session_class_chosen_by_held_back_trials(plant, expected):
    s = _sessions([plant])[0]
    sp = select_session_plant(s)
    assert sp.model == expected
    rows = {r["model"]: r for r in sp.table}
    assert set(rows) == {"first_order", "second_order", "third_order", "arx", "hammerstein",
                         "recruitment"}
    assert all(set(r["by_trial"]) == {"ol", "cl1", "cl2"} for r in rows.values())
    d = sp.to_dict()
    assert d["plant"]["model"] == expected and d["table"]


def test_single_trial_session_is_first_order_with_a_reason():
    s = _sessions([FirstOrderPlant(0.3, 1.2, 0.4)])[0]
    sp = select_session_plant(s[:1])
    assert sp.model == "first_order" and "single trial" in sp.reasons["model"]


def test_drift_trend_and_per_trial_gains_fall_with_fatigue():
    s = _sessions([FirstOrderPlant(0.3, 1.2, 0.4)], drift_per_min=-0.3)[0]
    plant = fit_pooled(s).plant
    dr = fit_drift(s, plant, clock="session")  # the synthetic sessions fatigue on its clock
    lo, hi = dr.gain_trend_ci95_pct_per_min
    assert lo < -30.0 < hi and dr.gain_trend_pct_per_min == pytest.approx(-30.0, abs=1.5)
    gains = [r["kp_deg_per_v"] for r in dr.per_trial]
    assert gains[0] > gains[1] > gains[2]
    assert all(r["kp_se_deg_per_v"] > 0 and r["delay_se_s"] > 0 for r in dr.per_trial)
    steady = fit_drift(_sessions([FirstOrderPlant(0.3, 1.2, 0.4)])[0], plant, clock="session")
    lo, hi = steady.gain_trend_ci95_pct_per_min
    assert lo < 0.0 < hi or abs(steady.gain_trend_pct_per_min) < 1.0


def test_replay_plant_runs_the_gain_trend_from_the_trial_start():
    from pipeline.identify.session_plant import identify_session

    s = _sessions([FirstOrderPlant(0.3, 1.2, 0.4)], drift_per_min=-0.3)[0]
    ident = identify_session(s, classes=("first_order",), drift_clock="session")
    assert ident.drift.significant
    system, name = ident.replay_plant("cl2", 0.05)
    assert name == "first_order with its gain trend"
    e = s[2]
    expected = simulate_experiments(ident.drift.plant, [e],
                                    drift_per_min=ident.drift.gain_trend_per_min)[0]
    system.reset()
    stepped = [0.0] + [system.step(u) for u in e.u_vpp[:-1]]
    np.testing.assert_allclose(stepped, expected, atol=1e-9)
    steady = identify_session(_sessions([FirstOrderPlant(0.3, 1.2, 0.4)])[0],
                              classes=("first_order",), drift_clock="session")
    if not steady.drift.significant:
        assert steady.replay_plant("cl2", 0.05)[1] == "first_order"


def test_drift_on_the_trial_clock_is_fatigue_within_each_trial():
    """Each trial fatigues from a fresh muscle (rests recover it): the trial clock's known answer."""
    plant = FirstOrderPlant(0.3, 1.2, 0.4)
    rng = np.random.default_rng(5)
    exps, before = [], 0.0
    for i, v in enumerate((90.0, 120.0, 100.0)):
        t = np.arange(0.0, 40.0, 0.05)
        u = np.where(t >= 1.0, v, 0.0) + np.where((t >= 10.0) & (t < 20.0), 20.0, 0.0)
        fresh = Experiment(u, np.zeros_like(u), 0.05)
        y = simulate_experiments(plant, [fresh], drift_per_min=-0.5)[0]
        exps.append(Experiment(u, y + rng.normal(0, 0.15, u.size), 0.05, label=f"t{i}",
                               stim_before_s=before))
        before += exps[-1].stim_s
    trial = fit_drift(exps, plant, clock="trial")
    assert trial.gain_trend_pct_per_min == pytest.approx(-50.0, abs=1.0)
    lo, hi = trial.gain_trend_ci95_pct_per_min
    assert lo < hi < 0.0 and trial.significant and trial.params["clock_name"] == "trial"
    session = fit_drift(exps, plant, clock="session")  # the wrong clock misses most of it
    assert abs(session.gain_trend_pct_per_min) < 40.0
    with pytest.raises(ValueError, match="clock"):
        fit_drift(exps, plant, clock="wall")


def test_recruitment_curve_recovered_noise_free():
    """The smooth recruitment curve (threshold to saturation) is recovered from pulse trials."""
    from pipeline.identify.plant import RecruitmentPlant

    truth = RecruitmentPlant(FirstOrderPlant(0.5, 1.1, 0.28), 25.0, saturation_vpp=180.0)
    out = []
    for i, (v, dt) in enumerate(((60.0, 0.05), (110.0, 0.05), (150.0, 0.1))):
        t = np.arange(0.0, 10.0, dt)
        u = np.where((t >= 1.0) & (t < 6.0), v, 0.0) + np.where((t >= 3.0) & (t < 4.0), 30.0, 0)
        out.append(Experiment(u, truth.simulate(u, dt), dt, label=f"t{i}"))
    fit = fit_pooled(out, "recruitment")
    assert fit.plant.kind == "recruitment" and fit.fit_pct > 99.9
    np.testing.assert_allclose(fit.plant.theta, truth.theta, rtol=1e-3)
    assert fit.plant.se["saturation_vpp"] is not None
    # its slope is zero at the threshold and largest mid-curve (a dead zone's is one throughout)
    u = np.array([25.0, 25.5, 102.0, 103.0])
    e = truth.effective_input(u)
    assert e[1] - e[0] < 0.01 and math.isclose((e[3] - e[2]), 1.5, rel_tol=1e-3)


"""Robust recommendation (issue 15 acceptance): with the true plant known (synthetic sessions at the
simulator's instrument levels), the setting recommended from the identified plant's covariance and
the spread of the per-trial fits, replayed on the true plant, meets the overshoot bound in at
least 90 % of 20 sessions."""

import numpy as np
import pytest

from pipeline.design.pi import design_pi
from pipeline.design.robust import passage_and_overshoot, plant_draws, recommend_pi_robust
from pipeline.identify.first_order import fit_first_order
from pipeline.identify.plant import FirstOrderPlant
from pipeline.identify.synthetic import simulate_sessions
from pipeline.replay import replay

DT, TARGET, DURATION, BOUND = 0.1, 30.0, 20.0, 2.0
GRID = {"pm_deg": (45, 55, 65, 75, 90), "wc_tp": (1.5, 2.5, 3.5)}


def _sessions(n=20):
    rng = np.random.default_rng(2026)
    truths = [FirstOrderPlant(rng.uniform(0.15, 0.6), rng.uniform(0.8, 4.0), rng.uniform(0.1, 0.6))
              for _ in range(n)]
    sessions = simulate_sessions(truths, dt_s=DT, seed=1, ol_s=6.0,
                                 closed_loop=((2.0, 1.5, TARGET), (1.5, 2.5, TARGET)), cl_s=15.0,
                                 drift_per_min=-0.05)
    return truths, sessions


def _fit(e):
    t = np.arange(e.u_vpp.size) * e.dt_s
    return fit_first_order(t, e.u_vpp, e.y_deg)


def test_recommended_setting_meets_the_bound_on_the_true_plant():
    truths, sessions = _sessions()
    hits = nominal_hits = 0
    for k, (truth, trials) in enumerate(zip(truths, sessions, strict=True)):
        fits = [_fit(e) for e in trials]
        est = fits[0].plant  # the open-loop test's fit, with its covariance
        design = design_pi(est.kp_deg_per_v, est.tp_s, delay_s=est.delay_s, **GRID)
        draws = plant_draws(est, np.random.default_rng(k), 200,
                            trial_fits=[(f.kp, f.delay) for f in fits])
        rec = recommend_pi_robust(draws, design, dt_s=DT, target_deg=TARGET, duration_s=DURATION,
                                  overshoot_max_deg=BOUND, recorded={"t1": (2.0, 1.5)})
        assert rec.n_draws == 200 and set(rec.recorded) == {"t1"}
        assert rec.kc is not None, rec.reason
        c = rec.chosen
        assert c.overshoot_q_deg <= BOUND and c.reached >= 0.9
        assert c.passage_s[0] <= c.passage_s[1] <= c.passage_s[2]
        res = replay(truth.to_tf(DT), {"type": "pi", "kc": rec.kc, "tc": rec.tc},
                     np.full(int(DURATION / DT), TARGET), dt_s=DT)
        _, over = passage_and_overshoot(res.t_s, res.angle_deg, TARGET, 0.05)
        hits += bool(over <= BOUND)
        # the nominal choice (fastest on the estimate alone), for comparison only
        nominal = min((x for x in rec.candidates if x.overshoot_deg[1] <= BOUND
                       and np.isfinite(x.passage_s[1])), key=lambda x: x.passage_s[1])
        nres = replay(truth.to_tf(DT), {"type": "pi", "kc": nominal.kc, "tc": nominal.tc},
                      np.full(int(DURATION / DT), TARGET), dt_s=DT)
        nominal_hits += bool(passage_and_overshoot(nres.t_s, nres.angle_deg, TARGET, 0.05)[1]
                             <= BOUND)
    print(f"robust {hits}/20, median-draw choice {nominal_hits}/20")
    assert hits >= 18


def test_passage_and_overshoot_match_the_metrics_definition():
    t = np.arange(6) * 0.5
    y = np.array([[0.0, 10.0, 28.0, 31.0, 30.5, 30.0], [0.0, 5.0, 10.0, 15.0, 20.0, 25.0]])
    passage, over = passage_and_overshoot(t, y, 30.0, 0.05)
    assert passage[0] == pytest.approx(1.0 + 0.5 * (28.5 - 28.0) / 3.0)  # interpolated
    assert over[0] == pytest.approx(1.0) and np.isnan(passage[1]) and over[1] == 0.0


def test_recorded_settings_replay_in_their_own_form():
    """A recorded ISA setting gets the bands of the ISA law, an unstated one the default's."""
    est = FirstOrderPlant(0.3, 2.0, 0.3, cov=np.diag([1e-4, 1e-2, 1e-4]))
    design = design_pi(0.3, 2.0, delay_s=0.3, **GRID)
    draws = plant_draws(est, np.random.default_rng(0), 20)
    kw = {"dt_s": DT, "target_deg": TARGET, "duration_s": DURATION, "overshoot_max_deg": BOUND}
    mixed = recommend_pi_robust(draws, design, **kw, recorded={"isa": (2.0, 1.5, "isa"),
                                                               "plain": (2.0, 1.5)})
    as_isa = recommend_pi_robust(draws, design, **kw, pi_form="isa",
                                 recorded={"isa": (2.0, 1.5)})
    as_ip = recommend_pi_robust(draws, design, **kw, recorded={"plain": (2.0, 1.5)})
    assert list(mixed.recorded) == ["isa", "plain"]
    assert mixed.recorded["isa"].to_dict() == as_isa.recorded["isa"].to_dict()
    assert mixed.recorded["plain"].to_dict() == as_ip.recorded["plain"].to_dict()
    assert mixed.recorded["isa"].to_dict() != mixed.recorded["plain"].to_dict()

"""The simulator's models against closed forms and python-control."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
from scipy.optimize import brentq

from pipeline.simulate.engine import BatchSpec, run_batch
from pipeline.simulate.leg import (
    KneeBatch,
    ShankParams,
    equilibrium_vpp,
    fatigue_after_rest,
    fatigue_factor,
    linearise,
    recruitment,
    rest_angle_rad,
    static_torque_nm,
)
from pipeline.simulate.stimulator import pi_increment, pi_ip_sequence

NOMINAL = ShankParams(b_nms=0.27)  # Ferrarin & Pedotti's Table 1 values


def test_rest_angle_matches_the_note():
    # knee-ferrarin-pedotti-lqr.md: passive rest at theta_v = 0.1495 rad (8.56 deg), Ma0 = 4.6068 N m
    assert rest_angle_rad(NOMINAL) == pytest.approx(0.1495, abs=5e-4)
    assert float(static_torque_nm(math.pi / 6, NOMINAL)) == pytest.approx(4.6068, abs=1e-3)


@pytest.mark.parametrize("torque_nm", [0.0, 2.0, 4.6068, 8.0], ids=lambda m: f"M={m}")
def test_shank_steady_state_for_a_constant_torque(torque_nm):
    leg = ShankParams(b_nms=2.0)
    plant = KneeBatch([leg])
    drive = np.array([torque_nm])
    for _ in range(25_000):
        plant.step(drive, np.zeros(1), 1e-3)
    expected = brentq(lambda th: float(static_torque_nm(th, leg)) - torque_nm, -0.5, 1.5)
    assert plant.theta[0] == pytest.approx(expected, abs=2e-4)
    assert abs(plant.omega[0]) < 1e-4


def test_activation_is_exact_first_order():
    leg = ShankParams()
    plant = KneeBatch([leg])
    for _ in range(1000):
        plant.step(np.array([3.0]), np.array([1.0]), 1e-3)
    assert plant.m_q[0] == pytest.approx(3.0 * (1 - math.exp(-1.0 / leg.tau_act_s)), rel=1e-9)
    assert plant.m_h[0] == pytest.approx(1.0 * (1 - math.exp(-1.0 / leg.tau_act_s)), rel=1e-9)


def test_recruitment_threshold_and_saturation():
    v = np.array([0.0, 30.0, 40.0, 130.0, 220.0, 242.0])
    r = recruitment(v, 40.0, 220.0)
    np.testing.assert_allclose(r, [0, 0, 0, 0.5, 1, 1])
    assert np.all(np.diff(recruitment(np.linspace(0, 250, 200), 40.0, 220.0)) >= 0)


def test_equilibrium_and_linearisation_are_consistent():
    leg = ShankParams()
    lin = linearise(leg, 30.0)
    dv = 0.5
    th_hi = equilibrium_vpp(30.0 + lin.kp_deg_per_v * dv, leg)
    assert th_hi - lin.v_eq_vpp == pytest.approx(dv, rel=0.02)
    assert lin.kp_secant_deg_per_v == pytest.approx(30.0 / lin.v_eq_vpp)


def test_fatigue_decays_during_stimulation_and_recovers_at_rest():
    leg = ShankParams(fatigue_min=0.5, fatigue_tau_s=100.0, recovery_tau_s=600.0)
    f = float(fatigue_factor(100.0, 1.0, leg))
    assert f == pytest.approx(0.5 + 0.5 * math.exp(-1.0))
    assert fatigue_after_rest(f, 600.0, leg) == pytest.approx(1 - (1 - f) * math.exp(-1.0))


@pytest.mark.parametrize("kc, tc, ts", [(2.11, 3.20, 0.05), (3.98, 0.79, 0.1), (1.11, 10.0, 0.02)],
                         ids=["t01", "t28", "t46"])
def test_pi_incremental_form_is_tustin_c2d_on_an_ip_structure(kc, tc, ts):
    # I-P: u = C_r(z) r - C_y(z) y with C_y = Tustin[Kc (Tc s + 1)/s], C_r = Tustin[Kc/s]
    rng = np.random.default_rng(3)
    n = 300
    r = np.where(np.arange(n) > 10, 30.0, 0.0)
    y = np.cumsum(rng.normal(0.0, 0.5, n))
    c_y = ct.c2d(ct.tf([kc * tc, kc], [1, 0]), ts, method="tustin")
    c_r = ct.c2d(ct.tf([kc], [1, 0]), ts, method="tustin")
    t = np.arange(n) * ts
    expected = (ct.forced_response(c_r, t, r).outputs - ct.forced_response(c_y, t, y).outputs)
    np.testing.assert_allclose(pi_ip_sequence(r, y, kc=kc, tc=tc, ts_s=ts), expected,
                               rtol=1e-9, atol=1e-8)


def test_pi_with_the_angle_held_still_ramps_at_kc_times_r():
    # Souza's bench test (goniometer fixed): the command ramps at Kc * r per second
    u = pi_ip_sequence(np.full(200, 30.0), np.zeros(200), kc=2.0, tc=3.0, ts_s=0.05)
    np.testing.assert_allclose(np.diff(u), 2.0 * 30.0 * 0.05)
    assert pi_increment(30.0, 30.0, 1.0, 1.0, kc=2.0, tc=3.0, ts_s=0.05) == pytest.approx(
        2.0 * 30.0 * 0.05 - 2.0 * 0.05 * 1.0)


def _spec(n_trials=1, **over):
    n_rows = 400
    base = dict(ts_s=np.full(n_trials, 0.05), n_rows=np.full(n_trials, n_rows, np.int64),
                k_on=np.full(n_trials, 20, np.int64), n_stim_rows=np.full(n_trials, 340, np.int64),
                closed=np.ones(n_trials, bool), kc=np.full(n_trials, 2.0),
                tc=np.full(n_trials, 2.5), target_deg=np.full(n_trials, 30.0),
                v_ol_vpp=np.zeros(n_trials), ratio=np.zeros(n_trials),
                ramp_s=np.full(n_trials, 1.0), max_vpp=np.full(n_trials, 242.0),
                delay_s=np.full(n_trials, 0.1), f0=np.ones(n_trials),
                fatigue_min=np.full(n_trials, 0.5), fatigue_tau_s=np.full(n_trials, 150.0),
                noise_deg=np.zeros((n_rows, n_trials)), slip_deg=np.zeros((n_rows, n_trials)),
                mount_deg=np.zeros(n_trials), deg_per_count=np.full(n_trials, 270 / 1024),
                force_noise=np.zeros((1, n_trials)))
    base.update(over)
    return BatchSpec(**base)


def test_engine_runs_the_pi_law_on_what_the_goniometer_read():
    leg = ShankParams(b_nms=3.0, tau_act_s=1.5, m_max_nm=18.0)
    spec = _spec()
    res = run_batch(KneeBatch([leg]), spec)
    k_on, k_off = 20, 360
    meas = res.counts[:, 0] * spec.deg_per_count[0]
    y = meas[k_on:k_off] - meas[k_on]
    u = pi_ip_sequence(np.full(k_off - k_on, 30.0), y, kc=2.0, tc=2.5, ts_s=0.05,
                       r_prev=30.0)
    np.testing.assert_allclose(res.u[k_on:k_off, 0], u, rtol=1e-12, atol=1e-9)
    ramp = np.clip(np.arange(k_off - k_on) * 0.05 / 1.0, 0, 1)
    np.testing.assert_allclose(res.out_vpp[k_on:k_off, 0], np.clip(u, 0, 242) * ramp)
    assert np.all(res.out_vpp[:k_on, 0] == 0) and np.all(res.out_vpp[k_off:, 0] == 0)
    # the leg ends near the target (integral action), and the ADC quantises the reading
    assert abs(y[-40:].mean() - 30.0) < 0.5
    np.testing.assert_allclose(meas / spec.deg_per_count[0], np.round(meas / spec.deg_per_count[0]))


def test_batch_elements_do_not_depend_on_each_other():
    legs = [ShankParams(b_nms=3.0, tau_act_s=1.5, m_max_nm=18.0),
            ShankParams(b_nms=2.0, tau_act_s=0.8, m_max_nm=12.0, v_th_vpp=60.0)]
    both = run_batch(KneeBatch(legs), _spec(2, kc=np.array([2.0, 3.5])))
    alone = run_batch(KneeBatch(legs[1:]), _spec(1, kc=np.array([3.5])))
    np.testing.assert_array_equal(both.counts[:, 1], alone.counts[:, 0])
    np.testing.assert_allclose(both.angle_true_deg[:, 1], alone.angle_true_deg[:, 0], rtol=1e-12)


@pytest.mark.parametrize("key", [(36, 2), (50, 1)], ids=["36mA-s2", "50mA-s1"])
def test_elbow_steady_state_is_the_dc_gain(key):
    from pipeline.simulate.elbow import ElbowBatch, ElbowParams

    arm = ElbowParams.from_barbosa(*key, i_th_ma=10.0)
    plant = ElbowBatch([arm])
    i_b, i_t = plant.drive(np.array([100.0]), np.array([0.0]), 1.0)  # 50 mA peak, 40 above threshold
    assert i_b[0] == pytest.approx(40.0) and i_t[0] == 0.0
    # settle for ~10 time constants of the slower mode
    t_end = 12 / (arm.zeta * arm.wn_rad_s) if arm.zeta < 1 else 12 * arm.a1 / arm.a0
    for _ in range(int(t_end / 1e-2)):
        plant.step(i_b, i_t, 1e-2)
    assert plant.angle_deg()[0] == pytest.approx(arm.dc_gain_deg_per_ma * 40.0, rel=2e-3)

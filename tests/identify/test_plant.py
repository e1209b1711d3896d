"""Plant result objects: exact ZOH with fractional delay, frequency response, sampling, replay."""

from __future__ import annotations

import control
import numpy as np
import pytest
from scipy import signal

from pipeline.identify import fit_first_order
from pipeline.identify.first_order import simulate_first_order
from pipeline.identify.plant import (
    ArxPlant,
    FirstOrderPlant,
    HammersteinPlant,
    SecondOrderPlant,
    zoh_delay_filter,
)
from pipeline.replay import replay

DT = 0.05


def _input(n=200, seed=0):
    return np.random.default_rng(seed).uniform(0.0, 100.0, n)


def _fine_lsim(num, den, delay_s, u, dt, fine=200):
    """Reference: continuous lsim on a grid ``fine`` times finer, the delay a whole number of it."""
    uf = np.repeat(u, fine)
    h = dt / fine
    shift = int(round(delay_s / h))
    assert abs(shift * h - delay_s) < 1e-12
    ud = np.concatenate([np.zeros(shift), uf[: uf.size - shift]])
    _, y, _ = signal.lsim(signal.lti(num, den), ud, h * np.arange(uf.size), interp=False)
    return y[::fine]


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.137, 0.4125])
def test_first_order_plant_equals_first_order_fit_simulation(delay):
    u = _input()
    p = FirstOrderPlant(0.6, 1.3, delay)
    np.testing.assert_allclose(p.simulate(u, DT), simulate_first_order(u, 0.6, 1.3, delay, DT),
                               atol=1e-11)


@pytest.mark.parametrize(("zeta", "delay"), [(0.3, 0.137), (1.0, 0.0), (1.2, 0.4125)])
def test_second_order_exact_zoh_against_fine_continuous_simulation(zeta, delay):
    u = _input()
    wn, k = 3.0, 0.5
    p = SecondOrderPlant(k, wn, zeta, delay)
    ref = _fine_lsim([k * wn * wn], [1.0, 2 * zeta * wn, wn * wn], delay, u, DT)
    np.testing.assert_allclose(p.simulate(u, DT), ref, atol=1e-9 * np.max(np.abs(ref)))


def test_frequency_response_includes_the_delay_exactly():
    w = np.array([0.05, 0.5, 2.0, 10.0])
    p = SecondOrderPlant(0.5, 3.0, 0.4, 0.137)
    ref = control.tf([4.5], [1.0, 2.4, 9.0])(1j * w) * np.exp(-1j * w * 0.137)
    np.testing.assert_allclose(p.frequency_response(w), ref, rtol=1e-12)
    f = FirstOrderPlant(0.6, 1.3, 0.3)
    np.testing.assert_allclose(f.frequency_response(w), 0.6 / (1.3j * w + 1) * np.exp(-0.3j * w))
    assert f.dc_gain == pytest.approx(0.6) and p.dc_gain == pytest.approx(0.5)


def test_arx_frequency_response_is_the_discrete_transfer_function():
    a = ArxPlant([1.0, -1.5, 0.7], [1.0, 0.5], 3, DT)
    w = np.array([0.1, 1.0, 10.0])
    tf = a.to_tf(DT)
    np.testing.assert_allclose(a.frequency_response(w), tf(np.exp(1j * w * DT)), rtol=1e-12)
    assert a.delay_s == pytest.approx(2 * DT) and a.stable
    assert a.dc_gain == pytest.approx(1.5 / 0.2)
    with pytest.raises(ValueError, match="own sample period"):
        a.simulate(np.ones(5), 0.1)


@pytest.mark.parametrize("plant", [FirstOrderPlant(0.6, 1.3, 0.137),
                                   SecondOrderPlant(0.5, 3.0, 0.4, 0.137),
                                   ArxPlant([1.0, -0.9], [0.05, 0.02], 4, DT)],
                         ids=["first", "second", "arx"])
def test_to_tf_stepper_and_simulate_agree(plant):
    u = _input(100)
    y = plant.simulate(u, DT)
    np.testing.assert_allclose(control.forced_response(plant.to_tf(DT), U=u).outputs, y,
                               atol=1e-10)
    st = plant.stepper(DT)
    st.reset()
    stepped = [0.0] + [st.step(v) for v in u[:-1]]
    np.testing.assert_allclose(stepped, y, atol=1e-10)


def test_replay_on_the_tf_and_on_the_stepper_is_the_same_loop():
    p = SecondOrderPlant(0.5, 2.0, 0.6, 0.137)
    ref = np.full(300, 30.0)
    by_tf = replay(p.to_tf(DT), {"type": "pi", "kc": 1.0, "tc": 1.0}, ref, dt_s=DT)
    by_step = replay(p.stepper(DT), {"type": "pi", "kc": 1.0, "tc": 1.0}, ref, dt_s=DT)
    np.testing.assert_allclose(by_step.angle_deg, by_tf.angle_deg, atol=1e-9)


def test_hammerstein_dead_zone_and_saturation():
    lin = FirstOrderPlant(0.6, 1.3, 0.137)
    h = HammersteinPlant(lin, 30.0, saturation_vpp=200.0)
    u = np.array([0.0, 20.0, 30.0, 50.0, 250.0])
    np.testing.assert_allclose(h.effective_input(u), [0.0, 0.0, 0.0, 20.0, 170.0])
    uu = _input()
    np.testing.assert_allclose(h.simulate(uu, DT), lin.simulate(h.effective_input(uu), DT))
    st = h.stepper(DT)
    stepped = [0.0] + [st.step(v) for v in uu[:-1]]
    np.testing.assert_allclose(stepped, h.simulate(uu, DT), atol=1e-10)
    assert h.names == ("kp_deg_per_v", "tp_s", "delay_s", "threshold_vpp")
    with pytest.raises(ValueError, match="saturation_vpp"):
        HammersteinPlant(lin, 30.0, saturation_vpp=20.0)


def test_standard_errors_and_json_names():
    cov = np.diag([1e-4, 4e-2, 1e-4])
    d = FirstOrderPlant(0.6, 1.3, 0.137, cov=cov).to_dict()
    assert d["kp_se_deg_per_v"] == pytest.approx(0.01)
    assert d["tp_se_s"] == pytest.approx(0.2)
    assert d["delay_se_s"] == pytest.approx(0.01)
    assert FirstOrderPlant(0.6, 1.3, 0.137).se == dict.fromkeys(("kp_deg_per_v", "tp_s",
                                                                 "delay_s"))
    with pytest.raises(ValueError, match="cov"):
        FirstOrderPlant(0.6, 1.3, 0.137, cov=np.eye(2))


def test_sample_draws_from_the_covariance_inside_the_domain():
    cov = np.array([[1e-3, 2e-4, 0.0], [2e-4, 1e-2, 0.0], [0.0, 0.0, 4e-2]])
    p = FirstOrderPlant(0.6, 1.3, 0.05, cov=cov)
    draws = p.sample(np.random.default_rng(1), 4000)
    theta = np.array([d.theta for d in draws])
    assert np.all(theta[:, 2] >= 0) and np.all(theta[:, 1] > 0)
    # kp and tp are far from their bounds: their mean and covariance are those asked for.
    np.testing.assert_allclose(theta[:, :2].mean(axis=0), [0.6, 1.3], atol=0.01)
    np.testing.assert_allclose(np.cov(theta[:, :2].T), cov[:2, :2], rtol=0.1, atol=2e-5)
    with pytest.raises(ValueError, match="no covariance"):
        FirstOrderPlant(0.6, 1.3, 0.05).sample(np.random.default_rng(0), 3)


def test_arx_samples_are_stable():
    a = ArxPlant([1.0, -0.98], [0.05], 2, DT, cov=np.diag([1e-4, 1e-6]))
    assert all(p.stable for p in a.sample(np.random.default_rng(0), 200))


def test_first_order_fit_exposes_its_plant():
    t = np.arange(0, 8, DT)
    u = np.where((t >= 1) & (t < 6), 100.0, 0.0)
    y = simulate_first_order(u, 0.3, 0.8, 0.37, DT)
    fit = fit_first_order(t, u, y + np.random.default_rng(0).normal(0, 0.05, t.size))
    p = fit.plant
    assert isinstance(p, FirstOrderPlant)
    assert p.values == pytest.approx({"kp_deg_per_v": fit.kp, "tp_s": fit.tp,
                                      "delay_s": fit.delay})
    assert p.se["kp_deg_per_v"] > 0


def test_zoh_delay_filter_validates():
    with pytest.raises(ValueError, match="delay_s"):
        zoh_delay_filter([[-1.0]], [1.0], [1.0], -0.1, DT)
    with pytest.raises(ValueError, match="dt_s"):
        zoh_delay_filter([[-1.0]], [1.0], [1.0], 0.1, 0.0)

"""RST pole placement: hand-solved textbook cases, random coprime plants, precondition errors."""

import control as ct
import numpy as np
import pytest

from pipeline.design.rst import design_rst, p_from_specs, poly_from_poles

# Landau & Zito style plant: second order, B = q^-d (b1 q^-1 + b2 q^-2) with d = 1
A1, A2, B1, B2 = -1.3, 0.42, 0.1, 0.2


def test_second_order_plant_one_sample_delay_without_integrator_hand_solution():
    p = poly_from_poles([0.6, 0.6, 0.3, 0.2])  # deg P = nA + nB + d - 1 = 4
    # hand solution of A S + B R = P, nS = nB + d - 1 = 2, nR = nA - 1 = 1; coefficients of
    # q^0, q^-1: s0 = 1, s1 = p1 - a1; of q^-2, q^-3, q^-4 (B = b1 q^-2 + b2 q^-3):
    #   s2 + a1 s1 + a2 + b1 r0 = p2,  a1 s2 + a2 s1 + b1 r1 + b2 r0 = p3,  a2 s2 + b2 r1 = p4
    # eliminating r0 and r1 leaves one linear equation in s2
    s1 = p[1] - A1
    c = p[2] - A2 - A1 * s1
    s2 = ((p[3] - A2 * s1 - B1 * p[4] / B2 - B2 * c / B1)
          / (A1 - A2 * B1 / B2 - B2 / B1))
    r0 = (c - s2) / B1
    r1 = (p[4] - A2 * s2) / B2
    d = design_rst([1, A1, A2], [0, 0, B1, B2], p, integrator=False)
    np.testing.assert_allclose(d.s, [1, s1, s2], atol=1e-13)
    np.testing.assert_allclose(d.r, [r0, r1], atol=1e-12)
    assert d.t[0] == pytest.approx(np.sum(p) / (B1 + B2), rel=1e-13)
    assert d.degrees == {"nA": 2, "nB": 2, "d": 1, "nS": 2, "nR": 1, "nP": 4}
    assert d.residual < 1e-14


def test_second_order_plant_one_sample_delay_with_integrator_hand_solution():
    b1 = 0.25  # B = q^-1 (b1 q^-1): d = 1, nB = 1
    p = poly_from_poles([0.7 + 0.2j, 0.7 - 0.2j, 0.4, 0.1])
    al = np.convolve([1, A1, A2], [1, -1])  # A (1 - q^-1)
    s1 = p[1] - al[1]  # nS' = nB + d - 1 = 1, nR = nA = 2
    r0 = (p[2] - al[2] - al[1] * s1) / b1
    r1 = (p[3] - al[3] - al[2] * s1) / b1
    r2 = (p[4] - al[3] * s1) / b1
    d = design_rst([1, A1, A2], [0, 0, b1], p)
    np.testing.assert_allclose(d.s_prime, [1, s1], atol=1e-13)
    np.testing.assert_allclose(d.s, [1, s1 - 1, -s1], atol=1e-13)
    np.testing.assert_allclose(d.r, [r0, r1, r2], atol=1e-12)
    assert d.t[0] == pytest.approx(np.sum(p) / b1, rel=1e-13)
    assert np.sum(d.s) == pytest.approx(0.0, abs=1e-14)  # S(1) = 0: the integrator


@pytest.mark.parametrize("integrator", [True, False], ids=["integrator", "plain"])
def test_random_stable_coprime_plants_residual_and_closed_loop_poles(integrator):
    rng = np.random.default_rng(20190503)
    for _ in range(40):
        na, nb, d = rng.integers(1, 4), rng.integers(1, 4), rng.integers(0, 3)
        a = poly_from_poles(rng.uniform(-0.9, 0.9, na))
        b = np.concatenate([np.zeros(1 + d), rng.normal(size=nb)])
        n_max = na + nb + d - 1 + int(integrator)
        p = poly_from_poles(rng.uniform(0.0, 0.8, n_max))
        des = design_rst(a, b, p, integrator=integrator)
        assert des.residual < 1e-10
        # the closed loop A S + B R really has the roots of P (python-control's pole())
        zpoly = np.convolve(a, des.s)
        zpoly = np.pad(zpoly, (0, max(0, len(des.r) + len(b) - 1 - len(zpoly))))
        zpoly[: len(b) + len(des.r) - 1] += np.convolve(b, des.r)
        cl = ct.tf([1.0], zpoly[: np.flatnonzero(np.abs(zpoly) > 1e-12)[-1] + 1], dt=1.0)
        np.testing.assert_allclose(np.sort_complex(cl.poles()[np.abs(cl.poles()) > 1e-6]),
                                   np.sort_complex(np.roots(p)), atol=1e-5)


def test_common_factor_is_reported():
    a = poly_from_poles([0.5, 0.8])
    b = np.concatenate([[0.0], 0.3 * poly_from_poles([0.5])])  # shares (1 - 0.5 q^-1)
    with pytest.raises(ValueError, match="share a common factor"):
        design_rst(a, b, poly_from_poles([0.2, 0.3]), integrator=False)


def test_plant_zero_at_one_rejected():
    with pytest.raises(ValueError, match=r"B\(1\) = 0"):
        design_rst([1, -0.5], [0, 1.0, -1.0], [1, -0.5, 0.06])


@pytest.mark.parametrize(("a", "b", "p", "word"), [
    ([2, -1], [0, 1], [1, -0.5], r"a\[0\] must be 1"),
    ([1, -0.5], [0, 1], [2, -0.5], r"p\[0\] must be 1"),
    ([1, -0.5], [0, 1], [1, 0.1, 0.1, 0.1], "degree of p"),
    ([1, -0.5], [1.0], [1, -0.5], "degree >= 1"),
    ([1, np.nan], [0, 1], [1, -0.5], "non-finite")], ids=["a0", "p0", "degP", "static", "nan"])
def test_preconditions(a, b, p, word):
    with pytest.raises(ValueError, match=word):
        design_rst(a, b, p)


def test_p_from_specs_is_the_exact_discretisation_of_the_second_order_spec():
    dt, ts, os_pct = 0.1, 3.0, 10.0
    p = p_from_specs(ts, os_pct, dt, aux_poles=[0.3])
    zeta = -np.log(0.1) / np.sqrt(np.pi**2 + np.log(0.1) ** 2)
    wn = -np.log(0.05) / (zeta * ts)
    h = ct.tf([wn**2], [1, 2 * zeta * wn, wn**2])
    expected = np.sort_complex(np.concatenate([ct.c2d(h, dt, method="zoh").poles(), [0.3]]))
    np.testing.assert_allclose(np.sort_complex(np.roots(p)), expected, atol=1e-12)
    info = ct.step_info(h, T=np.linspace(0, 20, 20001))
    assert info["Overshoot"] == pytest.approx(os_pct, abs=1e-3)
    # no overshoot: critically damped double pole at exp(-wn dt)
    p0 = p_from_specs(ts, 0.0, dt)
    rho = np.exp(np.log(0.05) / ts * dt)
    np.testing.assert_allclose(p0, [1, -2 * rho, rho**2], atol=1e-14)


def test_p_from_specs_errors():
    with pytest.raises(ValueError, match="overshoot_pct"):
        p_from_specs(1.0, 100.0, 0.1)
    with pytest.raises(ValueError, match="aux_poles"):
        p_from_specs(1.0, 5.0, 0.1, aux_poles=[1.2])
    with pytest.raises(ValueError, match="conjugate"):
        poly_from_poles([0.5 + 0.1j])


def test_to_dict_is_json_ready():
    import json

    d = design_rst([1, A1, A2], [0, 0, B1, B2], p_from_specs(2.0, 5.0, 0.1, aux_poles=[0.2, 0.1]))
    out = json.loads(json.dumps(d.to_dict()))
    assert set(out) >= {"r", "s", "t"} and len(out["t"]) == 1
    assert out["s"] == d.s.tolist()

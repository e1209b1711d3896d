"""LQR on the linearised shank model: the numbers of knee-ferrarin-pedotti-lqr.md."""

import control as ct
import numpy as np
import pytest

from pipeline.design.lqr import (
    ShankParams,
    design_lqr,
    operating_point,
    passive_rest_angle,
    shank_state_space,
)

# 002 eqs. 37-40 as printed (P in 100 us units)
A_PRINTED = np.array([[0.0, 1.0, 0.0], [-24.323, -0.746, 2.762], [0.0, 0.0, -1.051]])
C = np.array([[1.0, 0.0, 0.0]])


def printed_model(b3=4.469):
    return ct.ss(A_PRINTED, np.array([[0.0], [0.0], [b3]]), C, np.zeros((1, 1)))


def test_operating_point_and_linearisations():
    op = operating_point(np.pi / 6)
    assert op.ma0_nm == pytest.approx(4.6068, abs=1e-4)  # 002 eq. 28
    assert op.a21_secant == pytest.approx(-24.3051, abs=1e-4)
    assert op.a21_jacobian == pytest.approx(-28.7623, abs=1e-4)
    assert passive_rest_angle() == pytest.approx(0.1495, abs=1e-4)
    assert operating_point(np.pi / 6, params=ShankParams(g_m_s2=9.81)).a21_secant == \
        pytest.approx(-24.3325, abs=1e-4)


def test_model_entries_from_table_1():
    sys = shank_state_space(pulse_unit_s=1e-4)
    assert sys.A[1, 1] == pytest.approx(-0.7459, abs=1e-4)
    assert sys.A[1, 2] == pytest.approx(2.7624, abs=1e-4)
    assert sys.A[2, 2] == pytest.approx(-1.0515, abs=1e-4)
    assert sys.B[2, 0] == pytest.approx(4.4690, abs=1e-4)  # (G/tau) 1e-4: P in 100 us
    tf = ct.tf(printed_model())
    np.testing.assert_allclose(tf.den[0][0], [1, 1.797, 25.107, 25.563], atol=2e-3)
    assert tf.num[0][0][-1] == pytest.approx(12.343, abs=1e-3)


def test_lqr_of_the_stated_weights():
    d = design_lqr(printed_model(), [1, 0.5, 1e-5], 1e-5)
    np.testing.assert_allclose(d.k, [169.02065, 225.60568, 16.49563], rtol=1e-6)
    np.testing.assert_allclose(np.sort_complex(d.poles),
                               np.sort_complex([-1.41483, -37.05057 + 37.24584j,
                                                -37.05057 - 37.24584j]), atol=1e-4)
    assert d.n == pytest.approx(316.357, abs=1e-3)  # nbar: unit static gain
    assert design_lqr(printed_model(), [1, 0.5, 1e-5], 1e-5, reference="k1").n == d.k[0]


def test_published_gain_is_reproduced_with_pulse_in_seconds():
    # 002's K = [996.19, 707.21, 0.4329] comes from B3 = G/tau and Q33 = 1e-7, R = 1e-6
    d = design_lqr(printed_model(42500.0 / 0.951), [1, 0.5, 1e-7], 1e-6)
    np.testing.assert_allclose(d.k, [996.19, 707.21, 0.4329], rtol=2e-5)
    assert min(abs(d.poles)) == pytest.approx(np.sqrt(2.0), rel=1e-4)  # -sqrt(Q11/Q22)


def test_barros_phase_variable_gain():
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-25.56, -25.11, -1.797]])
    sys = ct.ss(a, np.array([[0.0], [0.0], [12.34]]), C, np.zeros((1, 1)))
    d = design_lqr(sys, [1, 0.005, 1e-10], 1e-10, reference="k1")
    np.testing.assert_allclose(d.k, [99997.9, 7547.67, 34.8445], rtol=2e-5)  # note section 6 E
    np.testing.assert_allclose(d.k, [99998, 7548, 35], rtol=5e-3)  # as printed (6.7)
    cl = ct.ss(a - sys.B @ d.k[None, :], sys.B * d.n, C, 0)
    np.testing.assert_allclose(ct.tf(cl).den[0][0], [1, 431.8, 93163, 1.234e6], rtol=1e-4)


def test_closed_loop_step_matches_the_note():
    d = design_lqr(printed_model(), [1, 0.5, 1e-5], 1e-5)
    t = np.linspace(0, 10, 20001)
    for ref_law, final in (("nbar", 0.5200), ("k1", 0.2778)):
        dd = design_lqr(printed_model(), [1, 0.5, 1e-5], 1e-5, reference=ref_law)
        cl = ct.ss(A_PRINTED - dd.sys.B @ dd.k[None, :], dd.sys.B * dd.n, C, 0)
        y = ct.forced_response(cl, t, np.full(t.size, 0.52)).outputs
        assert y[-1] == pytest.approx(final, abs=1e-4)
    info = ct.step_info(ct.ss(A_PRINTED - d.sys.B @ d.k[None, :], d.sys.B * d.n, C, 0), T=t,
                        SettlingTimeThreshold=0.02)
    assert info["SettlingTime"] == pytest.approx(2.792, abs=2e-3)
    assert info["Overshoot"] == pytest.approx(0.0, abs=1e-6)


def test_discrete_design_and_errors():
    d = design_lqr(shank_state_space(pulse_unit_s=1e-4), [1, 0.5, 1e-5], 1e-5, dt_s=0.01)
    assert d.sys.dt == 0.01 and np.all(np.abs(d.poles) < 1)
    ctl = d.to_controller()
    assert ctl["type"] == "lqr" and len(ctl["k"]) == 3
    with pytest.raises(ValueError, match="q must have shape"):
        design_lqr(printed_model(), [1, 0.5], 1e-5)
    with pytest.raises(ValueError, match="not controllable"):
        design_lqr(ct.ss(A_PRINTED, np.zeros((3, 1)), C, 0), [1, 1, 1], 1.0)

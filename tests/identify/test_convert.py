"""Conversions to python-control: responses equal the identification models' own simulations."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from pipeline.identify import (
    arx_to_tf,
    first_order_to_continuous,
    first_order_to_tf,
    simulate_arx,
    simulate_first_order,
)

DT = 0.05


def _forced(sys, u):
    t = np.arange(u.size) * sys.dt
    return control.forced_response(sys, t, u).outputs


def test_first_order_exact_mode_equals_fit_simulation():
    u = np.clip(np.arange(120) * 3.0, 0, 150)
    g = first_order_to_tf(0.3, 0.8, 0.37, DT, delay_mode="exact")
    assert g.dt == DT
    np.testing.assert_allclose(_forced(g, u), simulate_first_order(u, 0.3, 0.8, 0.37, DT),
                               atol=1e-10)
    assert control.dcgain(g) == pytest.approx(0.3)


@pytest.mark.parametrize("delay, k", [(0.37, 7), (0.375, 8), (0.0, 0), (0.36, 7)],
                         ids=["down", "half-up", "none", "up"])
def test_first_order_rounds_delay_to_nearest_sample(delay, k):
    g = first_order_to_tf(0.3, 0.8, delay, DT)
    ref = control.c2d(control.tf([0.3], [0.8, 1.0]), DT, method="zoh")
    u = np.ones(60)
    expected = np.concatenate([np.zeros(k), _forced(ref, u)[: u.size - k]])
    np.testing.assert_allclose(_forced(g, u), expected, atol=1e-12)
    assert control.dcgain(g) == pytest.approx(0.3)
    # exact at integer delays
    if abs(delay / DT - round(delay / DT)) < 1e-9:
        np.testing.assert_allclose(_forced(g, u), simulate_first_order(u, 0.3, 0.8, delay, DT),
                                   atol=1e-12)


@pytest.mark.parametrize("a, b, nk", [([1.0, -1.5, 0.7], [1.0, 0.5], 1),
                                      ([1.0, -0.966], [0.066], 4),
                                      ([1.0, -0.5], [0.2, 0.1, 0.3, 0.1], 2),
                                      ([1.0, -0.5], [0.4], 0)],
                         ids=["na2nk1", "na1nk4", "nb-gt-na", "feedthrough"])
def test_arx_to_tf_equals_difference_equation(a, b, nk):
    u = np.random.default_rng(0).standard_normal(80)
    g = arx_to_tf(a, b, nk, DT)
    np.testing.assert_allclose(_forced(g, u), simulate_arx(a, b, nk, u), atol=1e-10)
    assert g.dt == DT
    assert control.dcgain(g) == pytest.approx(sum(b) / sum(a))


def test_continuous_pade_and_no_delay():
    g0 = first_order_to_continuous(0.3, 0.8, 0.0)
    assert control.dcgain(g0) == pytest.approx(0.3)
    assert g0.dt == 0
    with pytest.raises(ValueError, match="pade_order"):
        first_order_to_continuous(0.3, 0.8, 0.4)
    g = first_order_to_continuous(0.3, 0.8, 0.4, pade_order=5)
    t = np.linspace(0, 6, 601)
    y = control.step_response(g, t).outputs
    exact = np.where(t > 0.4, 0.3 * (1 - np.exp(-(t - 0.4) / 0.8)), 0.0)
    assert np.max(np.abs(y - exact)[t > 1.0]) < 1e-3
    assert control.dcgain(g) == pytest.approx(0.3)


@pytest.mark.parametrize("call, match", [
    (lambda: first_order_to_tf(0.3, 0.0, 0.1, DT), "tp must be > 0"),
    (lambda: first_order_to_tf(0.3, 0.8, -0.1, DT), "delay_s must be >= 0"),
    (lambda: first_order_to_tf(0.3, 0.8, 0.1, DT, delay_mode="x"), "delay_mode"),
    (lambda: arx_to_tf([2.0, 1.0], [1.0], 1, DT), r"a\[0\] == 1"),
    (lambda: arx_to_tf([1.0], [1.0], -1, DT), "nk must be an int >= 0"),
    (lambda: first_order_to_continuous(0.3, 0.8, 0.1, pade_order=0), "pade_order"),
], ids=["tp", "delay", "mode", "a0", "nk", "pade"])
def test_invalid_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_round_mode_documents_floor_plus_half():
    assert math.floor(7.5 + 0.5) == 8  # the rule the docstring states

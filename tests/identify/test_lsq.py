"""The least-squares wrapper: scipy's optimum away from zero, a step that does not vanish at it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize

from pipeline.identify.lsq import MIN_STEP, _steps, least_squares
from pipeline.identify.plant import FirstOrderPlant

DT = 0.05
U = np.r_[np.zeros(20), np.full(100, 100.0)]
BOUNDS = ([-np.inf, 1e-3, 0.0], [np.inf, 60.0, 2.0])


def _step_response(x):
    return FirstOrderPlant(*x).simulate(U, DT)


def _resid(x):
    return _step_response(x) - _step_response([0.5, 1.2, 0.073])


def test_same_optimum_as_scipy_away_from_zero():
    kw = {"bounds": BOUNDS, "method": "trf", "x_scale": "jac"}
    ours = least_squares(_resid, [0.4, 1.0, 0.3], rel_step=1e-6, **kw)
    theirs = optimize.least_squares(_resid, [0.4, 1.0, 0.3], diff_step=1e-6, **kw)
    np.testing.assert_allclose(ours.x, theirs.x, rtol=1e-9)
    np.testing.assert_allclose(ours.x, [0.5, 1.2, 0.073], rtol=1e-9)


def test_a_delay_near_zero_keeps_its_derivative():
    # scipy's relative step at a delay of 1e-13 s (1e-19 s) leaves the simulated response
    # unchanged to the last bit: a zero Jacobian column, and the delay would never move again.
    x = np.array([0.5, 1.2, 1e-13])
    scipy_step = x.copy()
    scipy_step[2] += 1e-6 * x[2]
    assert np.array_equal(_step_response(scipy_step), _step_response(x))
    h = _steps(x, 1e-6, *(np.asarray(b) for b in BOUNDS))
    assert h[2] == MIN_STEP == pytest.approx(np.sqrt(np.finfo(float).eps))
    ours = x.copy()
    ours[2] += h[2]
    slope = (_step_response(ours) - _step_response(x)) / h[2]
    wide = x.copy()
    wide[2] = 1e-4
    reference = (_step_response(wide) - _step_response(x)) / 1e-4
    np.testing.assert_allclose(slope, reference, rtol=1e-3, atol=1e-3)
    assert np.abs(slope).max() > 1.0


def test_the_step_turns_inwards_at_an_upper_bound():
    seen = []

    def fun(x):
        seen.append(x.copy())
        return np.array([x[0] - 2.0])

    res = least_squares(fun, [1.0], bounds=([0.0], [1.0]), method="trf")
    assert res.x[0] == pytest.approx(1.0)
    assert all(0.0 <= x[0] <= 1.0 for x in seen)

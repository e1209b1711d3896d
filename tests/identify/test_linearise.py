"""A nonlinear plant linearised at its operating point, against closed forms and the whole model.

Known answers: the steady input ``v_eq`` is the root of the static map ``kp * curve(v) = target``
(here by ``scipy.optimize.brentq`` on ``effective_input``), the slope is the static map's
numerical derivative there, the whole model held at ``v_eq`` settles at the target, and a small
step about ``v_eq`` moves the whole model as the linearised plant predicts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from pipeline.identify.plant import FirstOrderPlant, HammersteinPlant, RecruitmentPlant

DT = 0.05
LIN = FirstOrderPlant(0.5, 2.0, 0.3)  # 0.5 deg per Vpp of curve output, 2 s, 0.3 s
REC = RecruitmentPlant(LIN, 40.0, saturation_vpp=160.0)  # span 120 Vpp: at most 60 deg


def _held(plant, v_vpp: float, seconds: float = 40.0) -> np.ndarray:
    """The whole model's stepper from rest under the constant input ``v_vpp``."""
    stepper = plant.stepper(DT)
    return np.array([stepper.step(v_vpp) for _ in range(int(round(seconds / DT)))])


def test_recruitment_mid_curve_closed_form():
    # 30 deg needs 60 Vpp of curve output: half the span, x = 1/2, v = 100 Vpp, slope 6/4
    lin = REC.linearise_at(30.0)
    assert math.isclose(lin.v_eq_vpp, 100.0, rel_tol=1e-12)
    assert math.isclose(lin.slope, 1.5, rel_tol=1e-12)
    assert lin.plant == FirstOrderPlant(0.75, 2.0, 0.3)


@pytest.mark.parametrize("target", [2.0, 15.0, 30.0, 47.0, 59.0])
def test_recruitment_matches_the_static_map_numerically(target):
    kp = LIN.kp_deg_per_v
    lin = REC.linearise_at(target)
    def static(v):
        return kp * float(REC.effective_input(v)) - target
    v_ref = brentq(static, REC.threshold_vpp, REC.saturation_vpp, xtol=1e-12)
    h = 1e-4
    slope_ref = (float(REC.effective_input(v_ref + h))
                 - float(REC.effective_input(v_ref - h))) / (2 * h)
    assert math.isclose(lin.v_eq_vpp, v_ref, rel_tol=1e-9)
    assert math.isclose(lin.slope, slope_ref, rel_tol=1e-6)
    assert math.isclose(lin.plant.kp_deg_per_v, kp * slope_ref, rel_tol=1e-6)
    assert (lin.plant.tp_s, lin.plant.delay_s) == (LIN.tp_s, LIN.delay_s)
    # the whole model held at v_eq settles at the target (20 time constants: e^-20 left)
    assert math.isclose(_held(REC, lin.v_eq_vpp)[-1], target, rel_tol=1e-7)


def test_a_small_step_about_v_eq_moves_the_whole_model_as_the_linearisation():
    lin = REC.linearise_at(20.0)
    dv = 0.5
    y_eq = _held(REC, lin.v_eq_vpp)[-1]
    rise = _held(REC, lin.v_eq_vpp + dv)[-1] - y_eq
    # Taylor: the curve's second derivative is s''(x) / span, |s''| <= 6, so the rise is off
    # the linear prediction by at most kp * 6 / span * dv^2 / 2
    assert math.isclose(rise, lin.plant.kp_deg_per_v * dv,
                        abs_tol=LIN.kp_deg_per_v * 6.0 / 120.0 * dv * dv / 2)
    # the slope at x = 1/2 is 3 times the slope at x = 1/6 (6 x (1 - x)): a real nonlinearity
    assert not math.isclose(lin.slope, REC.linearise_at(30.0).slope, rel_tol=0.05)


def test_dead_zone_slope_is_one_above_the_threshold():
    ham = HammersteinPlant(LIN, 40.0)
    lin = ham.linearise_at(30.0)
    assert (lin.v_eq_vpp, lin.slope) == (100.0, 1.0)
    assert lin.plant == LIN
    assert math.isclose(_held(ham, lin.v_eq_vpp)[-1], 30.0, rel_tol=1e-7)


@pytest.mark.parametrize(("plant", "target", "tops"), [
    (REC, 60.0, "60 deg"),                                       # exactly at saturation
    (REC, 75.0, "60 deg"),
    (HammersteinPlant(LIN, 40.0, saturation_vpp=80.0), 30.0, "20 deg"),
])
def test_a_target_beyond_saturation_is_unreachable(plant, target, tops):
    with pytest.raises(ValueError, match=f"not reachable below.*tops out at {tops}"):
        plant.linearise_at(target)


@pytest.mark.parametrize("target", [0.0, -5.0, math.nan])
def test_the_target_must_be_a_positive_angle(target):
    with pytest.raises(ValueError, match="target_deg must be > 0"):
        REC.linearise_at(target)


def test_a_negative_gain_holds_no_positive_angle():
    with pytest.raises(ValueError, match="not positive"):
        RecruitmentPlant(FirstOrderPlant(-0.5, 2.0, 0.3), 40.0, 160.0).linearise_at(10.0)


def test_only_the_dead_zone_has_a_frequency_response_without_an_operating_point():
    w = np.logspace(-2, 1, 7)
    dead = HammersteinPlant(LIN, 40.0, saturation_vpp=160.0)
    # slope 1 everywhere on the dead zone's line: its small-signal plant is the linear part
    np.testing.assert_allclose(dead.frequency_response(w), LIN.frequency_response(w))
    np.testing.assert_allclose(dead.linearise_at(30.0).plant.frequency_response(w),
                               LIN.frequency_response(w))
    with pytest.raises(ValueError, match="linearise_at"):
        REC.frequency_response(w)
    # the recruitment plant at mid-curve: the linear part's response times the slope 1.5
    np.testing.assert_allclose(REC.linearise_at(30.0).plant.frequency_response(w),
                               1.5 * LIN.frequency_response(w))

"""Designs on the session plant's classes: a stepping plant, a Hammerstein's linear part, an ARX.

Known answers: a stepping plant replays the table row by row exactly as the batch does on its
transfer function; a discrete (ARX) plant's margins are read below its Nyquist frequency, where
its response does not repeat; a recruitment plant is designed on exactly the hand-built
linearisation at its operating point (the linear part's gain times the curve's slope there).
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.analyze import _DesignPlant
from pipeline.design.pi import design_pi_for
from pipeline.design.recommend import recommend_pi
from pipeline.identify.plant import ArxPlant, FirstOrderPlant, HammersteinPlant, RecruitmentPlant

DT = 0.05
GRID = {"pm_deg": (50, 65, 80), "wc_tp": (1.5, 2.5)}


def test_a_stepping_plant_recommends_as_its_transfer_function():
    plant = FirstOrderPlant(0.3, 2.0, 0.3)
    design = design_pi_for(plant, **GRID)
    kw = {"dt_s": DT, "target_deg": 30.0, "duration_s": 15.0, "design": design}
    batch = recommend_pi(plant.to_tf(DT), **kw)
    stepped = recommend_pi(plant.stepper(DT), **kw)
    assert (stepped.kc, stepped.tc) == (batch.kc, batch.tc)
    for a, b in zip(stepped.candidates, batch.candidates, strict=True):
        for name in ("band_entry_s", "overshoot_deg", "settling_s"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), name
            assert x is None or math.isclose(x, y, rel_tol=1e-7, abs_tol=1e-9), name


def test_hammerstein_designed_on_its_slope_replayed_with_its_threshold():
    lin = FirstOrderPlant(0.5, 2.0, 0.3)
    ham = HammersteinPlant(lin, 40.0)
    design = design_pi_for(ham.linear, **GRID)
    kw = {"dt_s": DT, "target_deg": 30.0, "duration_s": 15.0, "design": design}
    with_threshold = recommend_pi(ham.stepper(DT), **kw)
    linear_only = recommend_pi(lin.to_tf(DT), **kw)
    # the integrator must first climb through the threshold: every row reaches the band later
    pairs = [(a.band_entry_s, b.band_entry_s) for a, b in
             zip(with_threshold.candidates, linear_only.candidates, strict=True)
             if a.band_entry_s is not None and b.band_entry_s is not None]
    assert pairs and all(a > b for a, b in pairs)


def test_arx_margins_are_read_below_nyquist():
    # the exact ZOH discretisation of 0.4/(2 s + 1) with a 0.5 s delay, as an ARX
    a1 = -math.exp(-DT / 2.0)
    arx = ArxPlant(np.array([1.0, a1]), np.array([0.4 * (1 + a1)]), nk=11, dt_s=DT)
    design = design_pi_for(arx, time_constant=2.0, **GRID)
    assert design.rows
    assert all(r.wc_check < math.pi / DT for r in design.rows)
    cont = design_pi_for(FirstOrderPlant(0.4, 2.0, 0.5 + DT / 2), **GRID)  # the hold: dt/2
    for r, c in zip(design.rows, cont.rows, strict=False):
        if (r.pm_deg, r.wc_tp) == (c.pm_deg, c.wc_tp):
            assert math.isclose(r.kc, c.kc, rel_tol=0.05) and math.isclose(r.tc, c.tc, rel_tol=0.05)


def _session(plant):
    """The part of the session identification ``_DesignPlant`` reads: ``.session.plant``."""
    return SimpleNamespace(session=SimpleNamespace(plant=plant))


def test_recruitment_is_designed_on_its_linearisation_at_the_target():
    # threshold 40, saturation 160 Vpp, 0.5 deg per Vpp of curve output: 30 deg needs 60 Vpp
    # of output, half the span, so v_eq = 100 Vpp and the smoothstep's slope is 6/4 there
    rec = RecruitmentPlant(FirstOrderPlant(0.5, 2.0, 0.3), 40.0, saturation_vpp=160.0)
    dplant = _DesignPlant(None, _session(rec), 30.0)
    by_hand = FirstOrderPlant(0.5 * 1.5, 2.0, 0.3)
    assert dplant.table == by_hand
    assert design_pi_for(dplant.table, **GRID) == design_pi_for(by_hand, **GRID)
    # the gain per Vpp of curve output alone (v0.1.0's table) is another design
    assert design_pi_for(rec.linear, **GRID) != design_pi_for(by_hand, **GRID)
    d = dplant.describe()
    assert (d["model"], d["table_model"]) == ("recruitment", "first_order")
    assert (d["operating_point_deg"], d["v_eq_vpp"], d["slope"]) == (30.0, 100.0, 1.5)
    assert d["reasons"] == {}
    assert "linearised at 30 deg" in d["source"]
    assert dplant.system(DT) is not None  # the replays run the whole model


def test_dead_zone_design_stands_on_its_linear_part():
    ham = HammersteinPlant(FirstOrderPlant(0.5, 2.0, 0.3), 40.0)
    dplant = _DesignPlant(None, _session(ham), 30.0)
    assert dplant.table == ham.linear
    d = dplant.describe()
    assert (d["operating_point_deg"], d["v_eq_vpp"], d["slope"]) == (30.0, 100.0, 1.0)


@pytest.mark.parametrize(("target", "why"), [
    (75.0, "not reachable below the static curve's saturation"),
    (None, "no closed-loop trial with a target"),
])
def test_no_operating_point_no_table_and_the_reason(target, why):
    rec = RecruitmentPlant(FirstOrderPlant(0.5, 2.0, 0.3), 40.0, saturation_vpp=160.0)
    dplant = _DesignPlant(None, _session(rec), target)
    assert dplant.table is None and why in dplant.why_no_table
    d = dplant.describe()
    assert d["v_eq_vpp"] is None and d["slope"] is None
    assert why in d["reasons"]["slope"] and why in d["reasons"]["table_model"]
    assert dplant.system(DT) is not None  # the recorded controller's replays do not need one


def test_a_linear_session_plant_has_no_operating_point():
    d = _DesignPlant(None, _session(FirstOrderPlant(0.5, 2.0, 0.3)), 30.0).describe()
    assert d["operating_point_deg"] is None
    assert "linear design plant" in d["reasons"]["operating_point_deg"]

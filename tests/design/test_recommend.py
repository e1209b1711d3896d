"""recommend_pi: every table row replayed; fastest first passage under an overshoot bound."""

import numpy as np
import pytest

from pipeline.design.pi import design_pi
from pipeline.design.recommend import recommend_pi
from pipeline.identify.convert import first_order_to_tf
from pipeline.replay import replay

DT = 0.1
KP, TP, DELAY = 0.6, 0.9, 0.3


def first_passage(t, angle, level):
    k = int(np.argmax(angle >= level))
    assert angle[k] >= level
    frac = (level - angle[k - 1]) / (angle[k] - angle[k - 1])
    return t[k - 1] + frac * (t[k] - t[k - 1])


@pytest.fixture(scope="module")
def plant():
    return first_order_to_tf(KP, TP, DELAY, DT)


@pytest.fixture(scope="module")
def design():
    return design_pi(KP, TP, delay_s=DELAY, pm_deg=(45, 60, 75, 90), wc_tp=(1.5, 2.5, 4.0))


def test_choice_follows_the_stated_criterion(plant, design):
    rec = recommend_pi(plant, dt_s=DT, target_deg=30.0, duration_s=30.0, design=design,
                       overshoot_max_deg=2.0)
    assert len(rec.candidates) == len(design.rows)
    pool = [c for c in rec.candidates if c.eligible]
    assert pool and all((c.overshoot_deg or 0.0) <= 2.0 for c in pool)
    assert all(not c.eligible for c in rec.candidates if (c.overshoot_deg or 0.0) > 2.0)
    assert rec.kc is not None
    assert rec.predicted["band_entry_s"] == min(c.band_entry_s for c in pool)
    assert "95 % of the target" in rec.criterion and "overshoot_deg <= 2" in rec.criterion
    # independent check of the predicted metrics on a fresh replay of the chosen setting
    res = replay(plant, {"type": "pi", "kc": rec.kc, "tc": rec.tc}, np.full(300, 30.0), dt_s=DT)
    entry = first_passage(res.t_s, res.angle_deg, 0.95 * 30.0)
    assert rec.predicted["band_entry_s"] == pytest.approx(entry, abs=1e-9)
    if res.angle_deg.max() >= 30.0:
        over = res.angle_deg.max() - 30.0
        assert rec.predicted["overshoot_deg"] == pytest.approx(over, abs=1e-6)
    else:
        assert rec.predicted["ppm_s"] is None
    d = rec.to_dict()
    assert set(d) >= {"kc", "tc", "criterion", "predicted"}
    assert set(d["predicted"]) >= {"ppm_s", "overshoot_deg", "settling_s"}


def test_bound_changes_the_pool(plant, design):
    loose = recommend_pi(plant, dt_s=DT, target_deg=30.0, duration_s=30.0, design=design,
                         overshoot_max_deg=100.0)
    strict = recommend_pi(plant, dt_s=DT, target_deg=30.0, duration_s=30.0, design=design,
                          overshoot_max_deg=0.0)
    fastest = min(c.band_entry_s for c in loose.candidates if c.band_entry_s is not None)
    assert loose.predicted["band_entry_s"] == fastest
    assert loose.predicted["overshoot_deg"] > 2.0  # the fastest row overshoots
    assert strict.kc is not None and not strict.predicted["overshoot_deg"]
    assert strict.predicted["band_entry_s"] > loose.predicted["band_entry_s"]


def test_unreachable_target_gives_no_choice_and_a_reason(plant, design):
    # 0.6 deg/Vpp x 242 Vpp = 145 deg at most: 200 deg is out of reach
    rec = recommend_pi(plant, dt_s=DT, target_deg=200.0, duration_s=10.0, design=design)
    assert rec.kc is None and rec.tc is None and "no row reaches" in rec.reason
    assert all(c.band_entry_s is None and c.ppm_s is None for c in rec.candidates)
    assert all("ppm_s" in c.reasons for c in rec.candidates)
    assert any(c.saturated_fraction > 0.5 for c in rec.candidates)


def test_public_api_and_default_table(plant):
    import pipeline

    assert pipeline.design_pi is design_pi
    # pipeline.replay is an ordinary module; the package attribute is the function (DESIGN.md 7)
    from pipeline import replay as api_replay

    res = api_replay(plant, {"type": "pi", "kc": 2.0, "tc": 0.9}, np.full(50, 30.0), dt_s=DT)
    np.testing.assert_array_equal(res.angle_deg, replay(plant, {"type": "pi", "kc": 2.0,
                                                                "tc": 0.9}, np.full(50, 30.0),
                                                         dt_s=DT).angle_deg)
    rec = recommend_pi(plant, kp=KP, tp=TP, dt_s=DT, target_deg=30.0, duration_s=20.0)
    design = design_pi(KP, TP)
    assert len(rec.candidates) == len(design.rows) and rec.params["design"]["kc_max"] == 4.0
    assert len(design.rows) + len(design.excluded) == 60  # every grid point, or why not
    assert all(c.kc <= 4.0 for c in rec.candidates)
    with pytest.raises(ValueError, match="design= or both kp= and tp="):
        recommend_pi(plant, kp=KP, dt_s=DT, target_deg=30.0, duration_s=20.0)


def test_an_empty_table_is_named_as_the_reason_not_the_replays():
    # delay 0.48 s against Tp 0.34 s: every grid point needs more than 90 deg of phase lead
    from pipeline.design.pi import design_pi_for
    from pipeline.design.robust import recommend_pi_robust
    from pipeline.identify.plant import FirstOrderPlant

    lin = FirstOrderPlant(0.46, 0.336, 0.478)
    empty = design_pi_for(lin)
    assert not empty.rows and len(empty.excluded) == 60
    kw = {"dt_s": DT, "target_deg": 30.0, "duration_s": 10.0, "design": empty}
    rec = recommend_pi(lin.to_tf(DT), **kw)
    assert rec.kc is None and rec.reason == empty.empty_reason
    assert "no row: all 60 grid points are excluded (MF=45, wc*Tp=1.5: the zero" in rec.reason
    robust = recommend_pi_robust([lin], **kw)
    assert robust.kc is None and robust.reason == empty.empty_reason
    assert design_pi_for(FirstOrderPlant(0.46, 2.0, 0.478)).empty_reason is None

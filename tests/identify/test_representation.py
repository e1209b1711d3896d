"""Does the session plant represent each trial? The verdict from the held-back fits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.identify.plant import FirstOrderPlant
from pipeline.identify.session_plant import (
    REPRESENT_MIN_FIT_PCT,
    identify_session,
    select_session_plant,
)
from pipeline.identify.synthetic import simulate_sessions
from pipeline.params import ParamsError, resolve_params

LEG = FirstOrderPlant(0.3, 1.2, 0.15)
#: 4x the gain and 3x the delay of LEG: a trial on another leg than the session's.
ODD = FirstOrderPlant(1.2, 1.2, 0.45)


def _odd_session(seed: int = 3):
    """Two closed-loop trials of LEG and one of ODD, each under a PI that holds it at 30 deg."""
    s = simulate_sessions([LEG, ODD], seed=seed,
                          closed_loop=((np.array([2.0, 0.5]), 1.5, 30.0),
                                       (np.array([1.5, 0.4]), 1.5, 30.0)))
    return [s[0][1], s[0][2], replace(s[1][1], label="odd")]


# With every class the recruitment model is chosen and holds the two LEG trials at held-back
# fits of 75-81 % (seeds 0-3), the default threshold passes them. With the first order alone a
# LEG trial's fold is fitted on the other LEG trial and the ODD one, which pulls its gain up:
# 42-46 %, so the default flags all three and only a lower threshold (30 %) separates them.
@pytest.mark.parametrize(("classes", "threshold"), [(("first_order",), 30.0),
                                                    (None, REPRESENT_MIN_FIT_PCT)],
                         ids=["first_order at 30 %", "every class at the default"])
def test_the_odd_trial_is_flagged_and_the_two_others_are_not(classes, threshold):
    kw = {} if classes is None else {"classes": classes}
    sp = select_session_plant(_odd_session(), represent_min_fit_pct=threshold, **kw)
    rows = {r["trial"]: r for r in sp.representation}
    assert list(rows) == ["cl1", "cl2", "odd"]
    assert sp.not_represented == ("odd",)
    assert sp.represents("cl1") is True and sp.represents("cl2") is True
    assert sp.represents("odd") is False
    chosen = next(r for r in sp.table if r["model"] == sp.model)
    for label, row in rows.items():  # the verdict is the chosen class's held-back fit
        assert row["heldout_fit_pct"] == pytest.approx(chosen["by_trial"][label])
        assert row["represents"] == (row["heldout_fit_pct"] >= threshold) and not row["reasons"]
    assert rows["odd"]["heldout_fit_pct"] < 0.0 < rows["cl1"]["heldout_fit_pct"]
    d = sp.to_dict()["representation"]
    assert d["min_fit_pct"] == threshold and d["not_represented"] == ["odd"]
    assert [r["represents"] for r in d["by_trial"]] == [True, True, False]
    with pytest.raises(KeyError, match="no trial 'nope'"):
        sp.represents("nope")


def test_the_default_flags_every_trial_of_the_first_order_session():
    """The limit above: leave one out cannot tell the odd trial from its victims here."""
    sp = select_session_plant(_odd_session(), classes=("first_order",))
    assert sp.not_represented == ("cl1", "cl2", "odd")


def test_the_threshold_moves_the_verdict_and_nothing_else():
    exps = _odd_session()
    strict = select_session_plant(exps, classes=("first_order",), represent_min_fit_pct=99.0)
    lax = select_session_plant(exps, classes=("first_order",), represent_min_fit_pct=-1000.0)
    assert strict.not_represented == ("cl1", "cl2", "odd") and lax.not_represented == ()
    assert strict.table == lax.table and strict.model == lax.model
    np.testing.assert_array_equal(strict.plant.theta, lax.plant.theta)
    default = select_session_plant(exps, classes=("first_order",))
    assert default.params["represent_min_fit_pct"] == REPRESENT_MIN_FIT_PCT


def test_identify_session_carries_the_verdict():
    ident = identify_session(_odd_session(), classes=("first_order",),
                             represent_min_fit_pct=30.0)
    assert ident.represents("odd") is False and ident.represents("cl1") is True
    rep = ident.to_dict()["session_plant"]["representation"]
    assert rep["not_represented"] == ["odd"]


def test_only_the_trials_judged_get_a_verdict():
    """``fes run`` passes its closed-loop trials: the others keep the fit, not the verdict."""
    exps = _odd_session()
    every = select_session_plant(exps, classes=("first_order",), represent_min_fit_pct=30.0)
    some = select_session_plant(exps, classes=("first_order",), represent_min_fit_pct=30.0,
                                judged=["cl1", "cl2"])
    assert some.not_represented == () and some.represents("odd") is None
    odd = next(r for r in some.representation if r["trial"] == "odd")
    assert odd["heldout_fit_pct"] == pytest.approx(
        next(r for r in every.representation if r["trial"] == "odd")["heldout_fit_pct"])
    assert odd["reasons"]["represents"].startswith("not judged")
    assert some.represents("cl1") is every.represents("cl1") is True
    with pytest.raises(ValueError, match="judged names trials the session does not hold: t9"):
        select_session_plant(exps, classes=("first_order",), judged=["cl1", "t9"])


def test_a_single_trial_has_no_verdict_with_its_reason():
    sp = select_session_plant(_odd_session()[:1])
    (row,) = sp.representation
    assert row["heldout_fit_pct"] is None and row["represents"] is None
    assert "single trial" in row["reasons"]["represents"]
    assert "nothing held back" in row["reasons"]["heldout_fit_pct"]
    assert sp.not_represented == () and sp.represents("cl1") is None


@pytest.mark.parametrize("bad", [100.0, 150.0, float("nan"), float("inf"), True, "50"])
def test_the_threshold_is_validated(bad):
    with pytest.raises(ValueError, match="represent_min_fit_pct must be a finite number below"):
        select_session_plant(_odd_session()[:2], classes=("first_order",),
                             represent_min_fit_pct=bad)


@pytest.mark.parametrize("bad", [100.0, 120, "high", True])
def test_the_parameter_is_validated(bad):
    with pytest.raises(ParamsError, match="identify.represent_min_fit_pct: expected"):
        resolve_params({"identify": {"represent_min_fit_pct": bad}})


def test_the_parameter_default_is_the_function_default():
    assert resolve_params()["identify"]["represent_min_fit_pct"] == REPRESENT_MIN_FIT_PCT
    assert resolve_params({"identify": {"represent_min_fit_pct": -20}})[
        "identify"]["represent_min_fit_pct"] == -20.0

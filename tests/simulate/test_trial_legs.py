"""Per-trial twin legs: a source test that runs a leg of its own, through the full simulator."""

from __future__ import annotations

import dataclasses
import filecmp
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.simulate import calibrate as cal
from pipeline.simulate.cohorts import (
    REST_S,
    SessionDef,
    _plan,
    example_protocol,
    souza2019_protocol,
    write_sessions,
)
from pipeline.simulate.leg import (
    fatigue_after_rest,
    fatigue_factor,
    linearise,
    physical_truth,
    rest_angle_rad,
)
from pipeline.simulate.twin import (
    TWIN_PARAMS,
    trial_key,
    twin_default_law,
    twin_leg,
    twin_legs,
    twin_ramp_s,
)

LAW = twin_default_law()
LEG = "V02_right"
TEST = 10  # reaches its target on the session's leg and on its own: every metric is defined
KEY = trial_key(LEG, TEST)


def _own(**change) -> dict:
    """V02_right's fitted parameters with ``change`` applied to them."""
    return {**twin_legs(LAW)[LEG], **change}


#: Test 10's own leg: a stronger, slower-to-respond muscle than V02_right's, same fatigue.
OWN = _own(m_max_nm=1.5 * twin_legs(LAW)[LEG]["m_max_nm"], emd_s=0.3)


def _v02(legs: dict) -> list[SessionDef]:
    return [s for s in souza2019_protocol(law=LAW, legs=legs) if s.volunteer == "V02"]


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> tuple[Path, Path]:
    """V02's session with the package's legs, and with test 10 on its own leg (seed 0)."""
    base, own = tmp_path_factory.mktemp("base"), tmp_path_factory.mktemp("own")
    write_sessions(_v02(twin_legs(LAW)), base, seed=0, cohort="souza2019")
    write_sessions(_v02({**twin_legs(LAW), KEY: OWN}), own, seed=0, cohort="souza2019")
    return base / "V02/2019-05-23_right", own / "V02/2019-05-23_right"


def _truth(folder: Path) -> dict:
    return json.loads((folder / "truth.json").read_text())


def test_trial_key_names_the_leg_and_the_source_test():
    assert trial_key("V02_right", 8) == "V02_right#8"
    assert trial_key(LEG, np.int64(TEST)) == KEY == "V02_right#10"


def test_only_the_named_closed_loop_trial_takes_its_own_leg():
    sessions = souza2019_protocol(law=LAW, legs={**twin_legs(LAW), KEY: OWN})
    own = [(s.volunteer, s.side, t.source_test) for s in sessions for t in s.trials
           if t.leg is not None]
    assert own == [("V02", "right", TEST)]
    (s,) = [s for s in sessions if s.volunteer == "V02"]
    assert s.nominal == twin_legs(LAW)[LEG] and s.trials[0].kind == "open_loop"
    # the package's legs hold no trial key: no trial has a leg of its own by default
    assert all(t.leg is None for s in souza2019_protocol(law=LAW) for t in s.trials)


def test_the_trial_runs_its_own_leg_and_truth_is_that_legs(roots):
    _, own = roots
    doc = _truth(own)
    by_id = {t["id"]: t for t in doc["trials"]}
    t = by_id[f"t{TEST:02d}"]
    leg = twin_leg(OWN)
    (tr,) = [t for t in _v02(twin_legs(LAW))[0].trials if t.source_test == TEST]
    ratio, target = tr.ratio, tr.target_deg
    assert t["own_leg"] is True
    # truth.json holds 6 significant digits
    assert t["leg"] == pytest.approx({**leg.to_dict(), "rest_angle_deg": math.degrees(
        rest_angle_rad(leg))}, rel=1e-5)
    assert t["plant_at_target"] == pytest.approx(linearise(
        leg, target, fatigue=t["fatigue_start"], ham_ratio=ratio).to_dict(), rel=1e-5)
    assert t["physical"] == pytest.approx(physical_truth(
        leg, target, latency_s=t["latency_s"], fatigue=t["fatigue_start"], ham_ratio=ratio),
        rel=1e-5)
    assert t["total_delay_s"] == pytest.approx(t["latency_s"] + 0.3)
    # the session's leg stays the session's, and the other trials record no leg of their own
    assert doc["leg"]["m_max_nm"] == twin_legs(LAW)[LEG]["m_max_nm"]
    assert [k for k, v in by_id.items() if "own_leg" in v or "leg" in v] == [f"t{TEST:02d}"]


def test_every_other_trial_is_the_run_without_the_override(roots):
    base, own = roots
    names = sorted(p.name for p in base.iterdir())
    assert names == sorted(p.name for p in own.iterdir())
    mine = [n for n in names if n.startswith(f"t{TEST:02d}_")]
    rest = [n for n in names if n not in mine and n != "truth.json"]
    assert len(mine) == 2 and len(rest) == 2 * 10 - 2 + 1  # logs, scopes, session.toml
    _, mismatch, errors = filecmp.cmpfiles(base, own, rest, shallow=False)
    assert mismatch == [] and errors == []
    _, mismatch, _ = filecmp.cmpfiles(base, own, mine, shallow=False)
    assert mismatch == mine  # the override did change the trial's own files
    tb, to = _truth(base), _truth(own)
    assert {k: v for k, v in tb.items() if k != "trials"} == {
        k: v for k, v in to.items() if k != "trials"}
    others = [(a, b) for a, b in zip(tb["trials"], to["trials"], strict=True)
              if a["source_test"] != TEST]
    assert len(others) == 9 and all(a == b for a, b in others)


def test_the_trial_fatigues_and_the_rest_after_it_recovers_with_its_own_leg():
    own = _own(fatigue_tau_s=5.0, fatigue_min=0.5)
    base, mine = (_plan(_v02(legs), 0)[0] for legs in (twin_legs(LAW), {**twin_legs(LAW), KEY: own}))
    i = next(i for i, p in enumerate(mine) if p.trial.source_test == TEST)
    leg = twin_leg(own)
    assert mine[i].leg == leg and base[i].leg == twin_leg(twin_legs(LAW)[LEG])
    assert mine[i].f0 == base[i].f0  # what came before it ran the session's leg
    f_end = float(fatigue_factor(mine[i].trial.stim_s, mine[i].f0, leg))
    assert mine[i].f_end == f_end != base[i].f_end
    assert mine[i + 1].f0 == fatigue_after_rest(f_end, REST_S, leg) != base[i + 1].f0
    assert mine[i + 1].leg == base[i + 1].leg


@pytest.mark.parametrize(("key", "match"), [
    ("V02_right#3", r"trial keys \['V02_right#3'\] name no source test"),  # test 3 is V01's
    ("V02_right#99", r"\['V02_right#99'\] name no source test"),
    ("V99_right#10", r"\['V99_right#10'\] name no source test"),
])
def test_trial_keys_that_name_no_source_test_are_refused(key, match):
    with pytest.raises(ValueError, match=match):
        souza2019_protocol(law=LAW, legs={**twin_legs(LAW), key: OWN})


def test_a_trial_key_without_its_leg_key_is_refused():
    legs = {k: v for k, v in twin_legs(LAW).items() if k != LEG}
    with pytest.raises(ValueError, match=r"\['V02_right#10'\] have no leg key \['V02_right'\]"):
        souza2019_protocol(law=LAW, legs={**legs, KEY: OWN})


def test_a_trial_leg_missing_parameters_is_named():
    own = {k: v for k, v in OWN.items() if k != "b_nms"}
    with pytest.raises(ValueError, match=r"V02/2019-05-23_right, trial t10's own leg: .*'b_nms'"):
        _plan(_v02({**twin_legs(LAW), KEY: own}), 0)


def test_only_a_twin_session_runs_a_trial_leg():
    s = example_protocol()[0]
    trials = (*s.trials[:1], dataclasses.replace(s.trials[1], leg=OWN), *s.trials[2:])
    with pytest.raises(ValueError, match=r"trials \['.+'\] have a leg of their own.*twin=True"):
        dataclasses.replace(s, trials=trials)


def test_surrogate_follows_the_full_simulator_on_a_trials_own_leg(roots):
    # The calibration's surrogate (calibrate.surrogate_run, parameters per column) on test 10's
    # own leg follows the full simulator's truth of that trial; on the session's leg it does not,
    # so the simulator ran the trial's own leg.
    _, own = roots
    truth = {t["source_test"]: t for t in _truth(own)["trials"] if t["kind"] == "closed_loop"}
    ref = {**truth[TEST]["metrics"], "delta_v_vpp": truth[TEST]["measured"]["delta_v_vpp"]}
    trials = [dataclasses.replace(t, leg=KEY) if t.test == TEST else t
              for t in cal.source_trials() if t.test in truth]
    prob = cal._Problem(trials, [], LAW)
    i = [t.test for t in trials].index(TEST)

    def surrogate(params: dict) -> dict:
        legs = {LEG: twin_legs(LAW)[LEG], KEY: params}
        logp = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])[:, None, :]
        return {m: float(v[i, 0]) for m, v in prob.evaluate(logp)[1]["metrics"].items()}

    got, other = surrogate(OWN), surrogate(twin_legs(LAW)[LEG])
    assert got["emd_s"] == pytest.approx(ref["emd_s"], abs=0.1)
    assert got["ppm_s"] == pytest.approx(ref["ppm_s"], rel=0.15)
    assert got["overshoot_first_peak_deg"] == pytest.approx(ref["overshoot_first_peak_deg"],
                                                            abs=1.0)
    assert got["delta_v_vpp"] == pytest.approx(ref["delta_v_vpp"], abs=5.0)
    assert abs(other["ppm_s"] / ref["ppm_s"] - 1) > 0.5
    assert abs(other["emd_s"] - ref["emd_s"]) > 0.1


def test_a_candidate_twin_with_trial_keys_reaches_the_protocol(tmp_path, capsys):
    # acceptance --twin passes the file's legs, trial keys and all, to the protocol
    from pipeline.simulate.acceptance import _candidate_legs, main

    def candidate(legs: dict) -> Path:
        path = tmp_path / "candidate.json"
        path.write_text(json.dumps({"selected_law": LAW, "ramp_s": twin_ramp_s(), "laws": {
            LAW: {"legs": {k: {"params": v} for k, v in legs.items()}}}}))
        return path

    law, legs, ramp = _candidate_legs(candidate({**twin_legs(LAW), KEY: OWN}), None)
    own = [(s.volunteer, t.source_test, t.leg) for s in souza2019_protocol(law, legs, ramp)
           for t in s.trials if t.leg is not None]
    assert own == [("V02", TEST, OWN)]
    bad = candidate({**twin_legs(LAW), "V02_right#99": OWN})
    assert main(["--twin", str(bad), "--seeds", "0"]) == 2
    assert "['V02_right#99'] name no source test" in capsys.readouterr().err


def test_acceptance_command_writes_the_per_trial_twin_it_is_asked_for(monkeypatch, tmp_path,
                                                                      capsys):
    # acceptance --cohort souza2019-trials writes that cohort under its own default law; with
    # --twin or --root, which give the legs or the cohort themselves, --cohort is refused
    import pipeline.simulate
    from pipeline.simulate import acceptance

    seen = []
    monkeypatch.setattr(pipeline.simulate, "simulate_cohort",
                        lambda cohort, _root, *, seed, law: seen.append((cohort, seed, law)))
    monkeypatch.setattr(acceptance, "_measure", lambda _root, title, *_a: seen.append(title) or {})
    assert acceptance.main(["--cohort", "souza2019-trials", "--seeds", "3"]) == 0
    law = twin_default_law(per_trial=True)
    assert seen == [("souza2019-trials", 3, law),
                    f"souza2019 twin, a leg per trial, law {law}, seed 3"]
    seen.clear()
    assert acceptance.main(["--seeds", "3", "--law", "pi"]) == 0
    assert seen[0] == ("souza2019", 3, "pi")
    for other in (["--twin", str(tmp_path / "t.json")], ["--root", str(tmp_path)]):
        with pytest.raises(SystemExit) as exc:
            acceptance.main(["--cohort", "souza2019-trials", *other])
        assert exc.value.code == 2
        assert "--cohort souza2019-trials chooses the package twin" in capsys.readouterr().err


def test_fes_simulate_writes_the_per_trial_cohort_under_a_chosen_law(monkeypatch, tmp_path):
    import pipeline.simulate
    from pipeline.cli import main

    seen = []
    monkeypatch.setattr(pipeline.simulate, "simulate_cohort",
                        lambda cohort, _out, *, seed, **kw: seen.append((cohort, seed, kw)))
    assert main(["simulate", "--cohort", "souza2019-trials", "--law", "pi", "--seed", "4",
                 "--out", str(tmp_path / "c"), "-q"]) == 0
    assert seen == [("souza2019-trials", 4, {"law": "pi"})]
    with pytest.raises(ValueError, match=r"law 'sine' in data/souza2019_twin_trials\.json"):
        twin_legs("sine", per_trial=True)
    with pytest.raises(ValueError, match=r"law 'sine' in data/souza2019_twin\.json"):
        twin_legs("sine")

"""The elbow end to end: a simulated biceps/triceps cohort through ingest, analysis, tables,
reports and Rerun, checked against the simulator's ground truth (DESIGN.md section 1: the same
code as the knee, nothing knee-specific but defaults)."""

from __future__ import annotations

import json
import re

import jsonschema
import numpy as np
import pandas as pd
import pytest
import rerun.chunk as rc

from pipeline._resources import load_schema
from pipeline.analyze import analyze_session, default_params
from pipeline.report import build_reports
from pipeline.run import run
from pipeline.simulate import simulate_cohort
from pipeline.simulate.arm import ArmParams, arm_equilibrium_vpp, arm_linear_plant
from pipeline.simulate.cohorts import elbow_protocol, example_protocol, write_sessions
from pipeline.simulate.elbow import ElbowBatch, ElbowParams
from pipeline.store import Trial, read_session

# The elbow's apparent FOPDT delay (recruitment threshold + a slow second-order plant, about 3 s)
# exceeds the knee-tuned default bound of 2 s; the bound is a documented analysis parameter.
DELAY_BOUNDS_S = [0.0, 6.0]
# Pipeline (noisy log, smoothed) vs truth (noise-free angle, same definitions): per metric.
TOLERANCE = {"emd_s": 0.25, "ppm_s": 0.5, "overshoot_deg": 0.5, "settling_s": 1.5,
             "delta_v_vpp": 3.0, "rise_time_s": 0.5, "steady_error_deg": 0.5,
             "overshoot_first_peak_deg": 0.5, "settling_first_entry_s": 1.5,
             "settling_held_s": 1.5}
KNEE_WORDS = re.compile(r"knee|quadri|hamstring|\bleg\b|\bq\+i\b", re.IGNORECASE)


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    root = tmp_path_factory.mktemp("elbow")
    folders = simulate_cohort("elbow", root / "data", seed=0)
    report = run(root / "data", root / "out", jobs=1,
                 params={"identify": {"delay_bounds_s": DELAY_BOUNDS_S}})
    docs, truths = {}, {}
    for folder in folders:
        key = f"{folder.parent.name}/{folder.name}"
        truths[key] = json.loads((folder / "truth.json").read_text(encoding="utf-8"))
        docs[key] = json.loads((root / "out" / "analysis" / f"{key}.json").read_text(encoding="utf-8"))
    return {"root": root, "out": root / "out", "report": report, "docs": docs, "truths": truths}


def _plain(html: str) -> str:
    """Visible text of a page (embedded images dropped, tags stripped)."""
    return re.sub(r"<[^>]+>", " ", re.sub(r"data:image/[^\"']+", "", html))


def test_the_simulated_sessions_are_elbow_sessions(cohort):
    assert sorted(cohort["docs"]) == ["E01/2014-02-10_right", "E02/2014-02-12_right"]
    manifest = (cohort["root"] / "data/E01/2014-02-10_right/session.toml").read_text(encoding="utf-8")
    assert 'joint = "elbow"' in manifest and 'C1 = "biceps", C2 = "triceps"' in manifest
    assert 'muscles = "biceps+triceps"' in manifest and not KNEE_WORDS.search(manifest)


def test_every_session_runs(cohort):
    report = cohort["report"]
    assert [(s.volunteer, s.status, s.error) for s in report.sessions] == [
        ("E01", "ok", None), ("E02", "ok", None)]
    assert all(v["error"] is None for v in report.cohort.values())


def test_analysis_documents_are_valid(cohort):
    schema = load_schema("analysis.schema")
    for doc in cohort["docs"].values():
        jsonschema.validate(doc, schema)
        assert doc["joint"] == "elbow"
        assert [t["muscles"] for t in doc["trials"]][:3] == ["biceps", "biceps", "biceps+triceps"]


def test_metrics_match_the_simulated_truth(cohort):
    compared = 0
    for key, doc in cohort["docs"].items():
        truth = {t["id"]: t for t in cohort["truths"][key]["trials"]}
        for trial in doc["trials"]:
            expected = truth[trial["trial"]]["metrics"]
            for name, value in expected.items():
                got = trial["metrics"][name]
                assert (got is None) == (value is None), (key, trial["trial"], name, got, value)
                if value is not None:
                    assert got == pytest.approx(value, abs=TOLERANCE[name]), (key, trial["trial"], name)
                    compared += 1
    assert compared >= 20  # 4 closed-loop trials x up to 7 metrics, plus the open-loop EMDs


def test_identified_plant_matches_the_truth_fit(cohort):
    for key, doc in cohort["docs"].items():
        plant = doc["plant"]
        truth = next(t for t in cohort["truths"][key]["trials"] if t["kind"] == "open_loop")
        fo = truth["first_order"]
        assert plant["source_trial"] == "ol" and fo["valid"]
        assert plant["kp_deg_per_v"] == pytest.approx(fo["kp_deg_per_v"], rel=0.10), key
        assert plant["tp_s"] == pytest.approx(fo["tp_s"], rel=0.15), key
        assert plant["delay_s"] == pytest.approx(fo["delay_s"], abs=0.3), key
        assert plant["fit_pct"] > 90.0
        for trial in doc["trials"][1:]:
            # the recorded PI replayed on the identified plant follows the recorded response
            assert trial["replay"]["r"] > 0.95, (key, trial["trial"])
        assert doc["recommended"]["kc"] > 0 and doc["recommended"]["tc"] > 0


def test_default_delay_bound_is_flagged_not_silent(cohort):
    """With the knee-tuned default bound the fit sits at the bound and says so."""
    session = read_session(cohort["out"] / "mcap/E01/2014-02-10_right.mcap")
    assert default_params()["identify"]["delay_bounds_s"][1] < 3.0
    doc = analyze_session(session, params=default_params())
    fo = doc["trials"][0]["first_order"]
    assert fo["delay_s"] == pytest.approx(default_params()["identify"]["delay_bounds_s"][1])
    assert any("upper bound" in w for w in fo["warnings"])
    page = _plain(build_reports([doc])["E01.html"])
    assert "delay at its upper bound 2 s: widen delay_bounds_s" in page
    tuned = _plain((cohort["out"] / "reports/E01.html").read_text(encoding="utf-8"))
    assert "upper bound" not in tuned


def test_reports_speak_of_the_elbow(cohort):
    pages = {p.name: _plain(p.read_text(encoding="utf-8"))
             for p in (cohort["out"] / "reports").glob("*.html")}
    assert set(pages) == {"index.html", "cohort.html", "E01.html", "E02.html"}
    for name, text in pages.items():
        assert not KNEE_WORDS.search(text), (name, KNEE_WORDS.search(text).group(0))
    for name in ("E01.html", "E02.html"):
        assert "elbow" in pages[name] and "biceps+triceps" in pages[name]
        assert "v/arm/muscles" in pages[name] and "Within-arm correlation" in pages[name]
    assert "Biceps vs biceps + triceps" in pages["cohort.html"]
    trials = pd.read_csv(cohort["out"] / "tables/trials.csv")
    assert set(trials["joint"]) == {"elbow"} and set(trials["muscles"]) == {"biceps", "biceps+triceps"}
    for path in list((cohort["out"] / "tables").glob("*.csv")) + list(
            (cohort["out"] / "analysis").rglob("*.json")):
        assert not KNEE_WORDS.search(path.read_text(encoding="utf-8")), path


def test_rerun_recordings_name_the_arm_muscles(cohort):
    for key in cohort["docs"]:
        path = cohort["out"] / "rerun" / f"{key}.rrd"
        reader = rc.RrdReader(path)
        assert [r.recording_id for r in reader.recordings()] == [key]
        chunks = list(reader.store().stream())
        entities = {chunk.entity_path for chunk in chunks}
        assert {"/joint/angle/raw", "/stim/measured/biceps", "/stim/measured/triceps"} <= entities
        assert not any(KNEE_WORDS.search(e) for e in entities), entities
        text = " ".join(str(c.to_record_batch().to_pylist()) for c in chunks if c.is_static)
        assert "elbow" in text and not KNEE_WORDS.search(text)


def _trial(muscles: str, channels: dict) -> Trial:
    empty = pd.DataFrame()
    return Trial(id="t", kind="closed_loop", params={"muscles": muscles, "channels": channels},
                 angle=empty, command=empty, setpoint=empty, envelope=empty)


@pytest.mark.parametrize(("muscles", "channels", "expected"), [
    ("biceps+triceps", {"C1": "triceps", "C2": "biceps"}, "biceps"),
    ("biceps", {"C1": "biceps", "C2": "triceps"}, "biceps"),
    ("q+i", {"C1": "hamstrings", "C2": "quadriceps"}, "quadriceps"),
    ("q", {"CH1": "Vastus"}, None),  # no channel records the agonist: none (no silent fallback)
])
def test_agonist_channel_follows_the_muscles_code_not_the_channel_order(muscles, channels, expected):
    assert _trial(muscles, channels).agonist == expected


@pytest.mark.parametrize("key", [(36, 1), (50, 2)])
def test_arm_equilibrium_and_gain_are_the_simulated_steady_state(key):
    """Closed forms of ``pipeline.simulate.arm`` against the integrated Barbosa plant."""
    arm = ArmParams(plant=ElbowParams.from_barbosa(*key, i_th_ma=10.0, load_kohm=1.1))
    v_eq = arm_equilibrium_vpp(45.0, arm, fatigue=0.8)
    batch = ElbowBatch([arm.plant])

    def settle(vpp):
        batch.y[:], batch.v[:] = 0.0, 0.0
        drive = batch.drive(np.array([vpp]), np.array([0.4 * vpp]), 0.8)
        for _ in range(20_000):  # 200 s at 10 ms: many dominant time constants (fixed point exact)
            batch.step(*drive, 1e-2)
        return float(batch.y[0])

    lin = arm_linear_plant(45.0, arm, fatigue=0.8, triceps_ratio=0.4)
    assert lin["triceps_above_threshold"]
    y0 = settle(lin["v_eq_vpp"])
    assert y0 == pytest.approx(45.0, abs=1e-3)
    assert (settle(lin["v_eq_vpp"] + 1.0) - y0) == pytest.approx(lin["kp_deg_per_v"], rel=1e-3)
    no_triceps = arm_linear_plant(45.0, arm, fatigue=0.8)
    assert no_triceps["v_eq_vpp"] == pytest.approx(v_eq) and v_eq < lin["v_eq_vpp"]


def test_one_batch_simulates_one_joint(tmp_path):
    sessions = example_protocol()[:1] + elbow_protocol()[:1]
    with pytest.raises(ValueError, match="mix joints"):
        write_sessions(sessions, tmp_path, seed=0, cohort="mixed")

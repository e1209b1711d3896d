"""Reports and recordings from a real pipeline.analyze document (interface check across stages)."""

from __future__ import annotations

import json

import jsonschema
import pytest
import rerun.chunk as rc

from pipeline._resources import load_schema
from pipeline.analyze import analyze_session
from pipeline.report import build_reports
from pipeline.viz.rerun import write_session_recording

REL = "/analysis/angle_from_baseline"


@pytest.fixture
def analysed(session):
    from pipeline._io import dump_json

    doc = json.loads(dump_json(analyze_session(session)))
    jsonschema.validate(doc, load_schema("analysis.schema"))
    return doc


def test_recording_from_analyze_document(session, analysed, tmp_path):
    path = write_session_recording(session, analysed, tmp_path / "s.rrd")
    rows = {}
    for chunk in rc.RrdReader(path).store().stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    n_traj = sum(len(t["trajectory"]["t_s"]) for t in analysed["trials"])
    assert rows[f"{REL}/smoothed"] == n_traj
    # analyze gives baseline_deg, so the smoothed angle is also on the logged (absolute) scale
    assert rows["/joint/angle/smoothed"] == n_traj
    for name, key in (("movement_onset", "emd_s"), ("first_passage", "ppm_s"),
                      ("settling_held", "settling_held_s"), ("settling", "settling_s")):
        expected = sum(t["metrics"].get(key) is not None for t in analysed["trials"])
        assert rows.get(f"{REL}/markers/{name}", 0) == expected, name


def test_reports_from_analyze_document(analysed):
    pages = build_reports([analysed])
    page = pages["V01.html"]
    assert "http://" not in page and "https://" not in page
    for trial in analysed["trials"]:
        assert f">{trial['trial']}<" in page
    # analyze's own reasons reach the footnotes
    shown = ("emd_s", "ppm_s", "overshoot_deg", "overshoot_pct", "settling_s", "settling_held_s",
             "delta_v_vpp",
             "delta_v_measured_vpp", "rise_time_s", "steady_error_deg")
    for reason in {r for t in analysed["trials"] for k, r in t["metrics"]["reasons"].items()
                   if k in shown}:
        assert reason.replace("<", "&lt;").replace(">", "&gt;") in page
    assert "PI design table: not available" not in page

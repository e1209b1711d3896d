"""The typed analysis document (pipeline.document) and the COLUMNS spec (pipeline.columns)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from pipeline.columns import COLUMNS, REPORT_ORDER, column, report_columns
from pipeline.document import SessionAnalysis, Trajectory, Values, validate
from pipeline.errors import FormatError

GOLDEN = Path(__file__).resolve().parent / "data" / "golden"


@pytest.fixture(scope="module")
def golden_docs():
    return [json.loads(p.read_text(encoding="utf-8")) for p in sorted(GOLDEN.glob("*.json"))]


def test_golden_documents_round_trip_exactly(golden_docs):
    for doc in golden_docs:
        typed = SessionAnalysis.from_json(doc)
        assert typed.to_json() == doc
        assert SessionAnalysis.from_json(typed.to_json()) == typed


def test_typed_access_reads_the_values_and_their_reasons(golden_docs):
    typed = SessionAnalysis.from_json(golden_docs[0])
    ol = typed.trial("ol")
    assert ol.kind == "open_loop" and ol.controller is None
    assert ol.metrics.get("ppm_s") is None and ol.metrics.reason("ppm_s") == "open-loop trial"
    assert ol.metrics.get("emd_s") == pytest.approx(1.0940652737474421)
    assert ol.window.onset_source == "log" and ol.stim_on_s == 1.0
    assert ol.reason("controller") == "open loop: no controller"
    assert len(ol.trajectory.t_s) == len(ol.trajectory.smoothed_deg) > 100
    with pytest.raises(KeyError, match="no trial 't09'"):
        typed.trial("t09")
    with pytest.raises(KeyError, match="no trajectory series"):
        ol.trajectory.series("angle")


def test_document_is_read_only(golden_docs):
    typed = SessionAnalysis.from_json(golden_docs[0])
    with pytest.raises(AttributeError):
        typed.volunteer = "V99"
    with pytest.raises(TypeError):
        typed.trials[0].metrics.data["emd_s"] = 0.0  # a read-only mapping


def test_schema_violations_name_the_member(golden_docs):
    doc = copy.deepcopy(golden_docs[0])
    doc["trials"][1]["kind"] = "half_loop"
    with pytest.raises(FormatError, match=r"V01\.json: trials/1/kind: 'half_loop' is not one of"):
        SessionAnalysis.from_json(doc, source="V01.json")
    doc = copy.deepcopy(golden_docs[0])
    doc["trials"][0]["trajectory"]["angle_deg"][7] = "12.5"
    with pytest.raises(FormatError, match="trials/0/trajectory/angle_deg/7: expected a number"):
        validate(doc)
    doc = copy.deepcopy(golden_docs[0])
    doc["trials"][0]["metrics"]["emd_s"] = "1.2"  # a metric is a number or null
    with pytest.raises(FormatError, match="trials/0/metrics/emd_s"):
        validate(doc)
    doc["trials"][0]["metrics"]["emd_s"] = 1.2
    doc["trials"][0]["metrics"]["new_metric_s"] = "soon"  # and so is one the schema lists not
    with pytest.raises(FormatError, match="trials/0/metrics/new_metric_s"):
        validate(doc)


def test_unchecked_reading_names_a_missing_member(golden_docs):
    doc = copy.deepcopy(golden_docs[0])
    del doc["trials"][2]["log_period_s"]
    with pytest.raises(FormatError, match="trial 't02': no 'log_period_s' member"):
        SessionAnalysis.from_json(doc, check=False)
    del doc["side"]
    with pytest.raises(FormatError, match="V01.json: no 'side' member"):
        SessionAnalysis.from_json(doc, check=False, source="V01.json")


def test_to_json_checks_what_it_writes(golden_docs):
    typed = SessionAnalysis.from_json(golden_docs[0])
    import dataclasses
    bad = dataclasses.replace(typed, joint="hip")
    with pytest.raises(FormatError, match="joint: 'hip' is not one of"):
        bad.to_json()


def test_unknown_members_are_kept_not_dropped(golden_docs):
    doc = copy.deepcopy(golden_docs[1])
    doc["trials"][0]["second_order"] = {"kp": 1.0}
    doc["written_by"] = "a newer version"
    assert SessionAnalysis.from_json(doc).to_json() == doc


def test_values_and_trajectory_sections():
    v = Values({"kp": 1.0, "tp": None, "reasons": {"tp": "no rise"}})
    assert v.get("kp") == 1.0 and v.reason("tp") == "no rise" and v.reason("kp") is None
    assert v == Values(v.to_json()) and "kp" in v
    traj = Trajectory(t_s=[0.0, 0.1], angle_deg=[1.0, None], smoothed_deg=[1.0, 1.1],
                      command_vpp=[0.0, 5.0])
    assert traj.to_json() == {"t_s": [0.0, 0.1], "angle_deg": [1.0, None],
                              "smoothed_deg": [1.0, 1.1], "command_vpp": [0.0, 5.0]}
    with pytest.raises(FormatError, match="unknown series"):
        Trajectory.from_json({"t_s": [], "angle": []})


def test_columns_are_unique_with_units_and_digits():
    keys = [c.key for c in COLUMNS]
    assert len(keys) == len(set(keys))
    assert all(c.description and c.value is not None for c in COLUMNS)
    assert all(c.digits is None for c in COLUMNS if c.kind != "float")
    assert all(c.key in keys and column(c.key).shown is not None for c in map(column, REPORT_ORDER))
    assert [c.key for c in report_columns()] == list(REPORT_ORDER)
    # Labels are the owners' to change; the header is always label (unit), or the label alone.
    pct = column("overshoot_pct")
    assert pct.unit == "% of target" and pct.header == f"{pct.label} (% of target)"
    assert type(pct)("x", "Kc", None, 2, "x").header == "Kc"
    with pytest.raises(KeyError, match="no column 'emd'"):
        column("emd")
    with pytest.raises(ValueError, match="digits are for float columns"):
        type(COLUMNS[0])("x", "x", None, 2, "x", kind="text")


def test_markdown_reference_lists_every_column_once():
    from pipeline.columns import CORRELATION_COLUMNS, markdown_table

    text = markdown_table()
    assert [line.split("|")[1].strip(" `") for line in text.splitlines()[2:]] == \
        [c.key for c in COLUMNS]
    assert "| `emd_s` | EMD | s | 3 | yes |" in text
    assert "`reason`" in markdown_table(CORRELATION_COLUMNS)

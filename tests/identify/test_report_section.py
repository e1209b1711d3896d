"""The identification report section's tables, from the committed example goldens."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.identify.report import identification_tables

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"


def _doc(name):
    return json.loads((GOLDEN / name).read_text(encoding="utf-8"))


def test_tables_show_the_choice_the_plant_with_ses_the_drift_and_the_arx():
    doc = _doc("V02_2019-05-23_right.analysis.json")
    t = identification_tables(doc)
    assert t["available"]
    chosen = [r for r in t["classes"]["rows"] if r[1]["text"] == "chosen"]
    assert len(chosen) == 1 and len(t["classes"]["rows"]) == len(doc["session_plant"]["table"])
    assert all("±" in r[1]["text"] for r in t["plant"]["rows"] if "orders" not in r[0]["text"])
    assert "per minute of stimulation" in t["drift"]["caption"]
    assert len(t["drift"]["rows"]) == len(doc["drift"]["per_trial"])
    headers = t["arx"]["headers"]
    assert "one-step prediction fit (%)" in headers and "fit (%)" not in headers
    nk = headers.index("nk")
    assert [r[nk]["text"] for r in t["arx"]["rows"]] == [str(x["arx"]["nk"]) for x in doc["trials"]]


def test_a_session_without_a_plant_says_why():
    doc = _doc("V01_2019-05-03_right.analysis.json")
    doc["session_plant"] = {"model": None, "plant": None, "reasons": {"model": "no trial"}}
    t = identification_tables(doc)
    assert not t["available"] and t["reason"] == "no trial" and t["classes"] is None

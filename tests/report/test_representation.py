"""The session plant's verdict per trial: trials.csv columns and the replay section's line."""

from __future__ import annotations

import html
import re

import pytest

from pipeline.report import build_reports
from pipeline.report.session_view import representation_line
from pipeline.report.tables import csv_text, trials_table

from .conftest import make_docs
from .test_sections import _stub_figures

SINGLE = "a single trial: nothing held back to judge the session plant by"


def _with_verdict(doc, fits: dict, min_fit_pct: float = 50.0) -> dict:
    """Give the fabricated session a session plant whose held-back fits are ``fits``."""
    rows = [{"trial": t, "heldout_fit_pct": f,
             "represents": None if f is None else f >= min_fit_pct,
             "reasons": {} if f is not None else {"heldout_fit_pct": SINGLE, "represents": SINGLE}}
            for t, f in fits.items()]
    doc["session_plant"] = {
        "model": "first_order", "plant": None, "reasons": {},
        "table": [{"model": "first_order", "cv_fit_pct": 50.0, "by_trial": dict(fits),
                   "reason": None}],
        "representation": {"min_fit_pct": min_fit_pct, "criterion": "held-back fit >= min",
                           "by_trial": rows,
                           "not_represented": [r["trial"] for r in rows
                                               if r["represents"] is False]}}
    return doc


def _replay_section(page: str) -> str:
    start = page.index('id="session-0-replay"')
    return page[start:page.index("</section>", start)]


@pytest.fixture
def odd_doc():
    return _with_verdict(make_docs()[0], {"ol": 80.0, "t01": 92.5, "t02": -37.25, "t03": 49.9})


def test_the_columns_hold_the_fit_and_the_verdict(odd_doc):
    df = trials_table([odd_doc]).set_index("trial")
    assert df.loc["t02", "session_plant_heldout_fit_pct"] == pytest.approx(-37.25)
    assert df["session_plant_represents"].tolist() == [1, 1, 0, 0]
    assert str(df["session_plant_represents"].dtype) == "Int64"
    header = csv_text(df.reset_index()).splitlines()[0].split(",")
    assert header.index("session_plant_represents") == header.index(
        "session_plant_heldout_fit_pct") + 1 == header.index("session_cv_fit_pct") + 2


def test_empty_columns_carry_their_reasons():
    from pipeline.columns import column
    from pipeline.document import SessionAnalysis

    single = _with_verdict(make_docs()[0], {"ol": None})
    typed = SessionAnalysis.from_json(single, check=False)
    col, fit = column("session_plant_represents"), column("session_plant_heldout_fit_pct")
    ol, t01 = typed.trials[0], typed.trials[1]
    assert col.value(typed, ol) is None and col.reason(typed, ol) == SINGLE
    assert fit.value(typed, ol) is None and fit.reason(typed, ol) == SINGLE
    assert col.value(typed, t01) is None and "not among the session plant's trials" in \
        col.reason(typed, t01)
    bare = SessionAnalysis.from_json(make_docs()[0], check=False)  # no session plant at all
    assert col.value(bare, bare.trials[0]) is None and col.reason(bare, bare.trials[0])


def test_the_replay_section_names_the_trials_it_does_not_represent(odd_doc):
    page = build_reports([odd_doc], figures=_stub_figures([odd_doc]))["V01.html"]
    part = _replay_section(page)
    (line,) = re.findall(r'<ul class="warnings representation"><li>(.*?)</li></ul>', part)
    line = html.unescape(line)
    assert line.startswith("The session plant is not shown to represent t02 (-37.2 %), "
                           "t03 (49.9 %):")
    assert "identify.represent_min_fit_pct = 50" in line
    assert "so their replays on it and the PI design on it may not hold for them" in line
    assert "a reason to look, not a finding that the replay is wrong" in line
    assert "No verdict" not in line
    assert "t01 (" not in line and "ol (" not in line
    assert "held-back fit of the session plant&#39;s class (%)" in part  # the table's column
    assert re.search(r'<td class="num">-37\.2</td>', part)


def test_every_trial_represented_and_a_single_trial_are_plain_lines():
    fine = _with_verdict(make_docs()[0], {"ol": 80.0, "t01": 92.5, "t02": 60.0, "t03": 70.0},
                         min_fit_pct=55.5)
    line = representation_line(fine)
    assert not line["warning"] and "represents each of the 4 trials judged" in line["text"]
    assert "identify.represent_min_fit_pct = 55.5" in line["text"]
    single = representation_line(_with_verdict(make_docs()[0], {"ol": None}))
    assert not single["warning"] and single["text"].endswith(f"no verdict ({SINGLE}).")
    assert representation_line(make_docs()[0]) is None  # a document without a verdict
    page = build_reports([fine], figures=_stub_figures([fine]))["V01.html"]
    assert '<p class="representation">The session plant represents each of the 4' in \
        _replay_section(page)
    assert "warnings representation" not in page


def test_an_open_loop_test_below_the_threshold_is_named_without_a_replay():
    doc = _with_verdict(make_docs()[0], {"ol": 61.05, "t01": 92.5, "t02": 80.0, "t03": 70.0},
                        min_fit_pct=67.9)
    line = representation_line(doc)
    assert line["warning"] and line["text"].startswith(
        "The session plant is not shown to represent ol (61.0 %):")
    assert "replays on it" not in line["text"] and "so the PI design on it may not hold" in \
        line["text"]


def test_trials_without_a_verdict_are_named_with_their_reason():
    """``fes run`` judges closed-loop trials only: the open-loop test is named, not judged."""
    why = "not judged: an open-loop test"
    doc = _with_verdict(make_docs()[0], {"ol": 61.05, "t01": 92.5, "t02": 80.0, "t03": 70.0},
                        min_fit_pct=67.9)
    ol = doc["session_plant"]["representation"]["by_trial"][0]
    ol.update(represents=None, reasons={"represents": why})
    line = representation_line(doc)
    assert not line["warning"] and "represents each of the 3 trials judged" in line["text"]
    assert line["text"].endswith(f"No verdict for ol ({why}).")

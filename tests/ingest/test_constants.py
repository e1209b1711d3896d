"""pipeline.constants: shared facts written once, and the one definition of the agonist."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest

from pipeline.constants import (
    DEFAULT_MAX_VPP,
    MUSCLE_CODES,
    STIMULATED,
    agonist_channel,
    envelope_muscle,
    envelope_topic,
    scope_channel_name,
    scope_topic,
)
from pipeline.errors import FormatError
from pipeline.store import Session, Trial

PIPELINE = Path(__file__).resolve().parents[2] / "pipeline"


def _trial(muscles, channels):
    empty = pd.DataFrame()
    return Trial(id="t", kind="closed_loop", params={"muscles": muscles, "channels": channels},
                 angle=empty, command=empty, setpoint=empty, envelope=empty)


@pytest.mark.parametrize(("code", "channels", "expected"), [
    ("q", {"CH1": "quadriceps"}, "CH1"),
    ("q+i", {"C2": "hamstrings", "C1": "quadriceps"}, "C1"),   # the code's first muscle, not the first channel
    ("biceps+triceps", {"C1": "triceps", "C2": "Biceps "}, "C2"),  # blanks and case ignored
    ("triceps", {"C1": "biceps", "C2": "triceps"}, "C2"),
])
def test_agonist_is_the_first_muscle_of_the_code(code, channels, expected):
    assert agonist_channel(code, channels) == (expected, None)


def test_no_agonist_channel_is_empty_with_a_reason():
    channel, reason = agonist_channel("q", {"C1": "hamstrings"})
    assert channel is None and "'quadriceps'" in reason and "C1 = 'hamstrings'" in reason
    channel, reason = agonist_channel("x", {"C1": "quadriceps"})
    assert channel is None and "unknown muscles code 'x'" in reason


def test_trial_agonist_property_names_the_envelope_muscle():
    assert _trial("q+i", {"C1": "quadriceps", "C2": "hamstrings"}).agonist == "quadriceps"
    assert _trial("biceps+triceps", {"C1": "triceps", "C2": "biceps"}).agonist == "biceps"
    # The envelope topic makes a name one topic level: the property names it the same way.
    assert _trial("q", {"C1": "Quadriceps "}).agonist == envelope_muscle(envelope_topic("Quadriceps "))
    orphan = _trial("q", {"C1": "vastus lateralis"})
    assert orphan.agonist is None and "vastus lateralis" in orphan.agonist_reason
    assert _trial("q+i", {}).muscle_label == "quadriceps + hamstrings"


def test_session_stimulator_setting_missing_is_an_error_not_a_default():
    session = Session(path=Path("S.mcap"), metadata={"stimulator": {"max_vpp": 200.0}}, trials={})
    assert session.stimulator("max_vpp") == 200.0
    with pytest.raises(FormatError, match=r"^S.mcap: session metadata: stimulator.burst_hz is None"):
        session.stimulator("burst_hz")


def test_topics_round_trip():
    assert envelope_muscle(envelope_topic("rectus femoris")) == "rectus_femoris"
    assert scope_channel_name(scope_topic("CH1")) == "CH1"
    assert envelope_muscle("/stim/command") is None and scope_channel_name("/joint/angle") is None


def test_codes_agonist_first():
    assert {c: m.agonist for c, m in MUSCLE_CODES.items()} == {
        "q": "quadriceps", "q+i": "quadriceps", "biceps": "biceps", "triceps": "triceps",
        "biceps+triceps": "biceps"}
    assert STIMULATED["q+i"] == ("quadriceps", "hamstrings")


@pytest.mark.parametrize(("pattern", "what"), [
    (r"\b242(\.0)?\b(?!\.\d)", "the stimulator's default limit"),
    (r"[\"']q\+i[\"']\s*:\s*[\"(]", "a muscle code's meaning"),
    (r"[\"']/joint/angle[\"']|[\"']/stim/command[\"']|[\"']/controller/setpoint[\"']", "an MCAP topic"),
    (r"or 50\.0|get\(\"type\", \"pi\"\)", "a silent fallback"),
])
def test_shared_facts_have_one_home(pattern, what):
    """Each fact is written in pipeline/constants.py only (docstrings may quote it)."""
    assert DEFAULT_MAX_VPP == 242.0
    found = []
    for path in PIPELINE.rglob("*.py"):
        if path.name == "constants.py":
            continue
        code = re.sub(r'"""[\s\S]*?"""', "", path.read_text(encoding="utf-8"))
        code = "\n".join(line.split("#")[0] for line in code.splitlines())
        if re.search(pattern, code):
            found.append(path.relative_to(PIPELINE).as_posix())
    assert not found, f"{what} written outside pipeline/constants.py: {found}"

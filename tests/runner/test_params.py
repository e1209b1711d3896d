"""Typed analysis parameters (issue 11 deliverable 5): checked once, by type and range."""

from __future__ import annotations

import dataclasses
import json

import pytest

from pipeline import params as P
from pipeline.run.stages import analyze_config


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"metrics": {"settling_band": "5%"}}, "metrics.settling_band: expected a finite number, "
                                            "got '5%'"),
     ({"metrics": {"settling_band": 1.5}}, "metrics.settling_band: expected a number < 1"),
     ({"metrics": {"baseline_s": float("nan")}}, "metrics.baseline_s: expected a finite number"),
     ({"metrics": {"rise_limits": [0.9, 0.1]}}, "metrics.rise_limits: expected an increasing"),
     ({"metrics": {"rise_limits": [0.1]}}, "metrics.rise_limits: expected 2 values"),
     ({"identify": {"arx_na": [1.5]}}, "identify.arx_na: expected a list of integers"),
     ({"identify": {"arx_na": 2}}, "identify.arx_na: expected a list of integers"),
     ({"slips": {"window_rows": True}}, "slips.window_rows: expected a finite integer"),
     ({"slips": {"window_rows": 2}}, "slips.window_rows: expected a integer >= 3"),
     ({"replay": {"anti_windup": "yes"}}, "replay.anti_windup: expected true or false"),
     ({"replay": {"pi_form": "pid"}}, "replay.pi_form: expected one of 'ip', 'error', 'isa'"),
     ({"design": {"pi_form": "C(s) = Kc"}}, "design.pi_form: is a convention"),
     ({"metrics": {"settling_bnd": 0.02}}, "metrics.settling_bnd: unknown parameter; expected "
                                           "one of baseline_s"),
     ({"metric": {}}, "metric: unknown section; expected one of [metrics], [smoothing]"),
     ({"metrics": 3}, "metrics: expected a table")],
    ids=["text", "range", "nan", "order", "length", "list-item", "not-a-list", "bool-as-int",
         "below-detector-minimum",
         "bool", "choice", "convention", "unknown-key", "unknown-section", "not-a-table"],
)
def test_a_bad_value_names_the_source_the_key_and_what_was_expected(overrides, message):
    with pytest.raises(P.ParamsError) as exc:
        P.Params.from_overrides(overrides, source="lab.toml")
    assert str(exc.value).startswith("lab.toml: ")
    assert message in str(exc.value)


def test_good_values_are_normalised():
    params = P.Params.from_overrides({"metrics": {"baseline_s": 1, "rise_limits": (0.2, 0.8)},
                                      "identify": {"arx_nk": [2, 3]}})
    assert params.metrics.baseline_s == 1.0 and isinstance(params.metrics.baseline_s, float)
    assert params.metrics.rise_limits == [0.2, 0.8]
    assert params.identify.arx_nk == [2, 3]
    assert params.metrics.settling_band == 0.05  # untouched defaults stay


def test_the_echoed_document_is_the_parameters_plus_the_conventions():
    doc = P.default_params()
    assert doc["metrics"]["settling_band"] == 0.05
    assert doc["design"]["pi_form"] == P.CONVENTIONS["design"]["pi_form"]
    assert doc["replay"]["pi_form"] == "ip"  # the option of the same name is a parameter
    # the echo can be fed back (a document's params) without tripping over the conventions
    assert P.resolve_params(doc) == doc


def test_conventions_are_not_in_the_cache_key():
    key = json.dumps(analyze_config(P.Params()), sort_keys=True)
    for section, texts in P.CONVENTIONS.items():
        for name, text in texts.items():
            assert text not in key, f"{section}.{name}"
    changed = analyze_config(P.Params.from_overrides({"metrics": {"settling_band": 0.02}}))
    assert changed != analyze_config(P.Params())


def test_every_field_has_a_docstring_and_a_checkable_default():
    rows = P.describe()
    assert {r[0] for r in rows} == set(P.Params.SECTIONS)
    for section, key, default, doc in rows:
        assert doc and doc[0].isupper(), f"{section}.{key} has no docstring"
        # the default passes its own checks
        P.Params.from_overrides({section: {key: default}})
    assert P.SLIP_DEFAULTS == dataclasses.asdict(P.SlipsParams())


def test_adding_a_field_is_one_line_plus_its_docstring():
    @dataclasses.dataclass(frozen=True)
    class Extra:
        """``[extra]``: a section as another engineer would add it."""

        gain_db: float = P.param(6.0, ge=0, le=40)
        """Gain, dB."""

    assert P.field_docs(Extra) == {"gain_db": "Gain, dB."}
    fields = {f.name: f for f in dataclasses.fields(Extra)}
    assert P._checked(10, float, fields["gain_db"].metadata, "x.toml", "extra.gain_db") == 10.0
    with pytest.raises(P.ParamsError, match=r"x.toml: extra.gain_db: expected a number <= 40"):
        P._checked(50, float, fields["gain_db"].metadata, "x.toml", "extra.gain_db")


def test_params_help_lists_every_section():
    text = P.section_summary()
    for section in P.Params.SECTIONS:
        assert f"[{section}]" in text
    assert "[slips]" in text

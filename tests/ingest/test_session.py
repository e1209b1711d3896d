"""Session discovery and manifest validation (DESIGN.md section 3, STYLE.md section 4)."""

from __future__ import annotations

import datetime as dt
import os
from pathlib import Path

import pytest

from pipeline.errors import ManifestError
from pipeline.session import DEFAULT_COLUMNS, discover_sessions, read_manifest, session_schema

MANIFEST = """\
schema = "fes-session/1"
volunteer = "V01"
date = 2019-05-03
side = "right"
joint = "knee"
condition = "tetraplegic"

[goniometer]
deg_per_count = 0.2637
zero_count = 512

[stimulator]
max_vpp = 242.0
burst_hz = 50
pulse_us = 300

[log_format]
sep = ";"
decimal = ","
angle_unit = "deg"
columns = { time = "t_s", angle = "angle_deg", command = "u_V", setpoint = "setpoint_deg", antagonist = "ham_V", stim = "stim" }

[[trials]]
id = "ol"
kind = "open_loop"
muscles = "q"
log = "ol_log.csv"
scope = { file = "scope/ol_CH1.CSV", format = "tektronix", channels = { CH1 = "quadriceps" } }

[[trials]]
id = "t01"
kind = "closed_loop"
muscles = "q+i"
target_deg = 30.0
antagonist_ratio = 0.065
controller = { type = "pi", kc = 2.11, tc = 3.20 }
start = 2019-05-03T09:32:00
log = "t01_log.csv"
scope = { file = "t01_scope.csv", format = "rohde_schwarz", channels = { C1 = "quadriceps", C2 = "hamstrings" } }
"""

FILES = ("ol_log.csv", "scope/ol_CH1.CSV", "t01_log.csv", "t01_scope.csv")


def make_session(folder: Path, text: str = MANIFEST, files=FILES) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in files:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text("x\n")
    (folder / "session.toml").write_text(text)
    return folder


def edit(old: str, new: str, text: str = MANIFEST) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def problem(tmp_path, text, files=FILES) -> ManifestError:
    folder = make_session(tmp_path / "V01" / "s1", text, files)
    with pytest.raises(ManifestError) as exc_info:
        read_manifest(folder)
    err = exc_info.value
    assert err.path == str(folder / "session.toml")
    assert str(err).startswith(f"{folder / 'session.toml'}: ")
    return err


def test_full_manifest(tmp_path):
    folder = make_session(tmp_path / "V01" / "2019-05-03_right")
    m = read_manifest(folder / "session.toml")
    assert m.path == folder.resolve() / "session.toml" and m.folder == folder.resolve()
    assert (m.name, m.volunteer, m.side, m.joint, m.condition) == (
        "2019-05-03_right", "V01", "right", "knee", "tetraplegic")
    assert m.date == dt.date(2019, 5, 3)
    assert m.goniometer == {"deg_per_count": 0.2637, "zero_count": 512.0}
    assert m.stimulator == {"max_vpp": 242.0, "burst_hz": 50.0, "pulse_us": 300.0}
    assert m.log_format["sep"] == ";" and m.log_format["columns"]["command"] == "u_V"
    ol, t01 = m.trials
    assert ol.kind == "open_loop" and ol.target_deg is None and ol.controller is None
    assert ol.scope.file == folder.resolve() / "scope" / "ol_CH1.CSV"
    assert ol.scope.channels == {"CH1": "quadriceps"} and ol.antagonist_ratio == 0.0
    assert t01.log == folder.resolve() / "t01_log.csv"
    assert t01.controller == {"type": "pi", "kc": 2.11, "tc": 3.2}
    assert (t01.target_deg, t01.antagonist_ratio) == (30.0, 0.065)
    assert t01.start == dt.datetime(2019, 5, 3, 9, 32)
    assert m.trial("t01") is t01 and m.volunteer_info == {}


def test_defaults_filled(tmp_path):
    text = MANIFEST.split("[goniometer]")[0] + "[[trials]]" + MANIFEST.split("[[trials]]")[1]
    m = read_manifest(make_session(tmp_path / "s", text))
    assert m.goniometer is None
    assert m.stimulator == {"max_vpp": 242.0, "burst_hz": 50.0, "pulse_us": 300.0}
    assert m.log_format == {"sep": None, "decimal": None, "angle_unit": "deg", "encoding": "auto",
                            "columns": DEFAULT_COLUMNS}


def test_schema_defaults_match_the_code():
    schema = session_schema()
    props = schema["properties"]
    assert {k: v["default"] for k, v in props["log_format"]["properties"]["columns"]["properties"].items()} \
        == DEFAULT_COLUMNS
    assert {k: v["default"] for k, v in props["stimulator"]["properties"].items()} == \
        {"max_vpp": 242.0, "burst_hz": 50.0, "pulse_us": 300.0}


def test_rst_controller_and_offset_start(tmp_path):
    text = edit('controller = { type = "pi", kc = 2.11, tc = 3.20 }',
                'controller = { type = "rst", r = [1.0, -0.5], s = [1, -1], t = [0.5] }')
    text = edit("start = 2019-05-03T09:32:00", "start = 2019-05-03T11:32:00+02:00", text)
    t01 = read_manifest(make_session(tmp_path / "s", text)).trials[1]
    assert t01.controller == {"type": "rst", "r": [1.0, -0.5], "s": [1.0, -1.0], "t": [0.5]}
    assert t01.start == dt.datetime(2019, 5, 3, 9, 32)  # converted to UTC, naive


def test_condition_falls_back_to_volunteer_toml(tmp_path):
    folder = make_session(tmp_path / "V01" / "s1", edit('condition = "tetraplegic"\n', ""))
    (tmp_path / "V01" / "volunteer.toml").write_text('id = "V01"\ncondition = "paraplegic"\nnotes = "T4"\n')
    m = read_manifest(folder)
    assert m.condition == "paraplegic"
    assert m.volunteer_info == {"id": "V01", "condition": "paraplegic", "notes": "T4"}
    assert read_manifest(make_session(tmp_path / "V01" / "s2")).condition == "tetraplegic"


def test_volunteer_toml_unknown_key(tmp_path):
    folder = make_session(tmp_path / "V01" / "s1")
    vol = tmp_path / "V01" / "volunteer.toml"
    vol.write_text('id = "V01"\nage = 30\n')
    with pytest.raises(ManifestError) as exc_info:
        read_manifest(folder)
    assert exc_info.value.path == str(vol) and exc_info.value.key == "age"
    assert "unknown key; allowed keys: condition, id, notes" in str(exc_info.value)


def test_discover_sessions(tmp_path):
    a = make_session(tmp_path / "V02" / "2019-06-01_left")
    b = make_session(tmp_path / "V01" / "2019-05-03_right")
    c = make_session(tmp_path / "V01" / "deeper" / "x" / "s")
    (tmp_path / "loose.csv").write_text("1,2\n")
    (tmp_path / "V03" / "no_manifest").mkdir(parents=True)
    make_session(tmp_path / ".cache" / "s")
    (tmp_path / "V04" / "s").mkdir(parents=True)
    (tmp_path / "V04" / "s" / "session.toml").mkdir()  # a folder of that name is no manifest
    assert discover_sessions(tmp_path) == sorted([a.resolve(), b.resolve(), c.resolve()])
    assert discover_sessions(b) == [b.resolve()]
    with pytest.raises(ManifestError, match="not a folder"):
        discover_sessions(tmp_path / "nope")


# ----------------------------------------------------------------------------- errors
def test_unknown_top_level_key(tmp_path):
    err = problem(tmp_path, edit('joint = "knee"', 'joint = "knee"\nleg = "right"'))
    assert err.key == "leg"
    assert "unknown key; allowed keys: condition, date, goniometer" in err.message


def test_unknown_nested_key(tmp_path):
    err = problem(tmp_path, edit('format = "tektronix",', 'format = "tektronix", gain = 2,'))
    assert err.key == "trials[0].scope.gain" and "allowed keys: channels, file, format" in err.message


@pytest.mark.parametrize("key", ["schema", "volunteer", "date", "side", "joint"])
def test_missing_required_key(tmp_path, key):
    text = "\n".join(ln for ln in MANIFEST.splitlines() if not ln.startswith(f"{key} ="))
    err = problem(tmp_path, text)
    assert err.key == key and err.message.startswith("missing required key")


def _enum_cases():
    """An invalid value for every enum of the schema (scikit-learn's generate_invalid_param_val)."""
    return [("side", 'side = "right"', "side = {}", ["right", "left"]),
             ("joint", 'joint = "knee"', "joint = {}", ["knee", "elbow"]),
             ("log_format.sep", 'sep = ";"', "sep = {}", [",", ";", "\t"]),
             ("log_format.decimal", 'decimal = ","', "decimal = {}", [".", ","]),
             ("log_format.angle_unit", 'angle_unit = "deg"', "angle_unit = {}", ["deg", "counts"]),
             ("trials[0].kind", 'kind = "open_loop"', "kind = {}", ["open_loop", "closed_loop"]),
             ("trials[0].muscles", 'muscles = "q"', "muscles = {}",
              ["q", "q+i", "biceps", "triceps", "biceps+triceps"]),
             ("trials[0].scope.format", 'format = "tektronix"', "format = {}", ["tektronix", "rohde_schwarz"]),
             ("trials[1].controller.type", 'type = "pi"', "type = {}", ["pi", "rst"])]


@pytest.mark.parametrize("key,old,new,allowed", _enum_cases(), ids=[c[0] for c in _enum_cases()])
def test_invalid_enum_value_names_key_and_allowed_values(tmp_path, key, old, new, allowed):
    err = problem(tmp_path, edit(old, new.format('"bogus"')))
    assert err.key == key
    assert err.message == f"'bogus' is not allowed; allowed values: {', '.join(map(repr, allowed))}"


def test_wrong_type(tmp_path):
    err = problem(tmp_path, edit("target_deg = 30.0", 'target_deg = "thirty"'))
    assert err.key == "trials[1].target_deg" and err.message == "expected a number, got 'thirty'"


def test_date_must_be_a_date(tmp_path):
    err = problem(tmp_path, edit("date = 2019-05-03", "date = 2019-05-03T10:00:00"))
    assert err.key == "date" and "expected a TOML date like 2019-05-03" in err.message
    err = problem(tmp_path, edit("start = 2019-05-03T09:32:00", "start = 2019-05-03"))
    assert err.key == "trials[1].start" and "date-time" in err.message


@pytest.mark.parametrize("value,why", [
    ('"../other/t01_log.csv"', "leaves the session folder"),
    ('"sub/../../t01_log.csv"', "leaves the session folder"),
    ('"/etc/passwd"', "absolute path"),
    ('"C:/data/t01_log.csv"', "absolute path"),
    ('"missing.csv"', "not found in the session folder"),
], ids=["dotdot", "nested-dotdot", "absolute", "windows-drive", "missing"])
def test_log_path_must_stay_inside_and_exist(tmp_path, value, why):
    err = problem(tmp_path, edit('log = "t01_log.csv"', f"log = {value}"))
    assert err.key == "trials[1].log" and why in err.message


def test_symlink_escape(tmp_path):
    outside = tmp_path / "outside.csv"
    outside.write_text("x\n")
    folder = make_session(tmp_path / "V01" / "s1", edit('file = "t01_scope.csv"', 'file = "link.csv"'))
    os.symlink(outside, folder / "link.csv")
    with pytest.raises(ManifestError) as exc_info:
        read_manifest(folder)
    assert exc_info.value.key == "trials[1].scope.file" and "symlink escape" in str(exc_info.value)


def test_duplicate_trial_ids(tmp_path):
    err = problem(tmp_path, edit('id = "t01"', 'id = "ol"'))
    assert err.key == "trials[1].id" and "duplicate trial id 'ol' (also trials[0])" in err.message


def test_counts_need_goniometer(tmp_path):
    text = edit('angle_unit = "deg"', 'angle_unit = "counts"')
    text = text.replace("[goniometer]\ndeg_per_count = 0.2637\nzero_count = 512\n", "")
    err = problem(tmp_path, text)
    assert err.key == "goniometer" and "required when log_format.angle_unit" in err.message


@pytest.mark.parametrize("drop", ["target_deg = 30.0\n", 'controller = { type = "pi", kc = 2.11, tc = 3.20 }\n'])
def test_closed_loop_needs_target_and_controller(tmp_path, drop):
    err = problem(tmp_path, edit(drop, ""))
    assert err.key == f"trials[1].{drop.split(' ')[0]}"
    assert "closed_loop trials need target_deg and controller" in err.message


def test_pi_form_is_optional_and_kept(tmp_path):
    folder = make_session(tmp_path / "V01" / "s1", edit("tc = 3.20 }", 'tc = 3.20, form = "isa" }'))
    t01 = read_manifest(folder).trials[1]
    assert t01.controller == {"type": "pi", "kc": 2.11, "tc": 3.2, "form": "isa"}


def test_bad_pi_form_names_its_key(tmp_path):
    err = problem(tmp_path, edit("tc = 3.20 }", 'tc = 3.20, form = "pid" }'))
    assert err.key == "trials[1].controller.form"
    assert err.message == "'pid' is not allowed; allowed values: 'ip', 'error', 'isa'"


def test_pi_needs_tc(tmp_path):
    err = problem(tmp_path, edit("kc = 2.11, tc = 3.20", "kc = 2.11"))
    assert err.key == "trials[1].controller.tc" and "needs kc and tc" in err.message


def test_comma_separator_with_decimal_comma(tmp_path):
    err = problem(tmp_path, edit('sep = ";"', 'sep = ","'))
    assert err.key == "log_format.decimal" and "cannot be the decimal mark" in err.message


def test_all_problems_in_one_error(tmp_path):
    text = edit('side = "right"', 'side = "up"', edit('log = "ol_log.csv"', 'log = "../x.csv"'))
    text = edit('joint = "knee"', 'joint = "knee"\ncolour = 1', text)
    err = problem(tmp_path, text)
    assert err.key is None and err.message.startswith("3 problems: ")
    for part in ("colour: unknown key", "side: 'up' is not allowed", "trials[0].log: '../x.csv'"):
        assert part in err.message


def test_invalid_toml_and_missing_file(tmp_path):
    err = problem(tmp_path, MANIFEST + "\nthis is = = not toml\n")
    assert err.key is None and "invalid TOML" in err.message and "line" in err.message
    with pytest.raises(ManifestError, match="file not found"):
        read_manifest(tmp_path / "none" / "session.toml")



def test_scope_must_record_the_agonist(tmp_path):
    """The capture is aligned on the agonist's channel (pipeline.constants.agonist_channel)."""
    text = edit("channels = { C1 = \"quadriceps\", C2 = \"hamstrings\" }",
                "channels = { C1 = \"vastus\", C2 = \"hamstrings\" }")
    err = problem(tmp_path, text)
    assert err.key == "trials[1].scope.channels"
    assert "agonist 'quadriceps' of muscles 'q+i'" in err.message and "C1 = 'vastus'" in err.message


# ----------------------------------------------------------------------------- issue 13
# Every minimal input of issue 13 that reached a Python exception (or "ok") is one ManifestError
# naming the file and the key. Bounds live in the schema (every number finite and at most 1e15,
# field ranges), dates in the format checkers, names and paths in pipeline.session.
BIG = "1" + "0" * 400


@pytest.mark.parametrize(("old", "new", "key", "needle"), [
    ("zero_count = 512", f"zero_count = {BIG}", "goniometer.zero_count", "an integer of 401 digits"),
    ("burst_hz = 50", f"burst_hz = {BIG}", "stimulator.burst_hz", "at most 1e+15 in magnitude"),
    ("target_deg = 30.0", f"target_deg = {BIG}", "trials[1].target_deg", "at most 1e+15"),
    ("kc = 2.11", f"kc = {BIG}", "trials[1].controller.kc", "at most 1e+15"),
    ("burst_hz = 50", "burst_hz = nan", "stimulator.burst_hz", "got nan"),
    ("burst_hz = 50", "burst_hz = 1e300", "stimulator.burst_hz", "got 1e+300"),
    ("kc = 2.11", "kc = nan", "trials[1].controller.kc", "got nan"),
    ("tc = 3.20", "tc = inf", "trials[1].controller.tc", "got inf"),
    ("max_vpp = 242.0", "max_vpp = inf", "stimulator.max_vpp", "got inf"),
    ("deg_per_count = 0.2637", "deg_per_count = inf", "goniometer.deg_per_count", "got inf"),
    ("burst_hz = 50", "burst_hz = 1e6", "stimulator.burst_hz", "must be <= 10000"),
    ("target_deg = 30.0", "target_deg = 1000.0", "trials[1].target_deg", "must be <= 360"),
], ids=["zero_count-400-digits", "burst_hz-400-digits", "target_deg-400-digits", "kc-400-digits",
        "burst_hz-nan", "burst_hz-1e300", "kc-nan", "tc-inf", "max_vpp-inf", "deg_per_count-inf",
        "burst_hz-1MHz", "target_deg-1000"])
def test_numbers_are_finite_and_bounded(tmp_path, old, new, key, needle):
    err = problem(tmp_path, edit(old, new))
    assert err.key == key and needle in err.message, str(err)
    assert len(str(err)) < 400


@pytest.mark.parametrize(("old", "new", "key"), [
    ("date = 2019-05-03", "date = 1019-05-03", "date"),
    ("date = 2019-05-03", "date = 2300-05-03", "date"),
    ("start = 2019-05-03T09:32:00", "start = 9999-12-31T23:59:59", "trials[1].start"),
    ("start = 2019-05-03T09:32:00", "start = 1970-01-01T00:00:00+14:00", "trials[1].start"),
    ("start = 2019-05-03T09:32:00", "start = 9999-12-31T23:59:59-05:00", "trials[1].start"),
], ids=["year-1019", "year-2300", "start-9999", "start-before-1980-in-utc", "start-overflows-utc"])
def test_dates_out_of_range(tmp_path, old, new, key):
    err = problem(tmp_path, edit(old, new))
    assert err.key == key and "from 1980-01-01 to 2199-12-31" in err.message, str(err)


@pytest.mark.parametrize(("old", "new", "key"), [
    ('log = "t01_log.csv"', "log = 2019-05-03T09:00:00", "trials[1].log"),
    ('muscles = "q"', "muscles = 2019-05-03", "trials[0].muscles"),
    ('volunteer = "V01"', "volunteer = 09:00:00", "volunteer"),
    ('id = "ol"', "id = 2019-05-03", "trials[0].id"),
    ('condition = "tetraplegic"', "condition = 2019-05-03T09:00:00Z", "condition"),
    ('file = "scope/ol_CH1.CSV"', "file = 1969-12-31T23:59:59", "trials[0].scope.file"),
], ids=["log", "muscles", "volunteer", "id", "condition", "scope-file"])
def test_unquoted_toml_dates_in_string_fields(tmp_path, old, new, key):
    err = problem(tmp_path, edit(old, new))
    assert err.key == key and "unquoted; quote it" in err.message, str(err)


@pytest.mark.parametrize(("value", "needle"), [
    ('"\\u0000"', "not allowed"),
    ('"' + "a" * 300 + '.csv"', "longer than 255 bytes"),
    ('"' + "/".join(["a" * 200] * 6) + '"', "too long"),
], ids=["nul", "300-characters", "1200-characters"])
def test_unusable_log_paths(tmp_path, value, needle):
    err = problem(tmp_path, edit('log = "ol_log.csv"', f"log = {value}"))
    assert err.key == "trials[0].log" and needle in err.message, str(err)
    assert len(str(err)) < 400


@pytest.mark.parametrize(("value", "needle"), [
    ('"' + "V" * 300 + '"', "it is 300 bytes long (at most 64)"),
    ('"V\\u0000"', "cannot be used as a folder name"),
    ('"../V01"', "cannot be used as a folder name"),
    ('"V01/x"', "cannot be used as a folder name"),
    ('".hidden"', "cannot be used as a folder name"),
    ('"' + "é" * 40 + '"', "it is 80 bytes long (at most 64)"),
], ids=["300-characters", "nul", "dotdot", "slash", "leading-dot", "80-bytes"])
def test_volunteer_id_is_a_usable_folder_name(tmp_path, value, needle):
    err = problem(tmp_path, edit('volunteer = "V01"', f"volunteer = {value}"))
    assert err.key == "volunteer" and needle in err.message, str(err)


def test_session_folder_name_and_trial_id_are_usable_names(tmp_path):
    folder = make_session(tmp_path / "V01" / ("s" * 70))
    with pytest.raises(ManifestError, match="session folder name: 's+.* is 70 bytes long"):
        read_manifest(folder)
    err = problem(tmp_path, edit('id = "ol"', 'id = "ol\\n"'))
    assert err.key == "trials[0].id" and "cannot be used as a folder name" in err.message


def test_unicode_names_are_allowed(tmp_path):
    text = edit('volunteer = "V01"', 'volunteer = "João Silva"')
    m = read_manifest(make_session(tmp_path / "João" / "sessão 1", text))
    assert m.volunteer == "João Silva" and m.name == "sessão 1"


def test_two_trials_cannot_share_a_log(tmp_path):
    err = problem(tmp_path, edit('log = "t01_log.csv"', 'log = "./ol_log.csv"'))
    assert err.key == "trials[1].log"
    assert err.message == "'./ol_log.csv' is also the log of trials[0]; every trial needs its own log"


def test_missing_key_does_not_repeat_the_root_description(tmp_path):
    """Finding 11: six missing keys gave the root schema's description six times."""
    err = problem(tmp_path, 'schema = "fes-session/1"\n')
    assert err.message.count("missing required key") == 5
    assert "DESIGN.md" not in err.message and len(str(err)) < 400, str(err)


def test_unknown_encoding_and_duplicate_columns(tmp_path):
    err = problem(tmp_path, edit('angle_unit = "deg"', 'angle_unit = "deg"\nencoding = "klingon"'))
    assert err.key == "log_format.encoding" and "unknown encoding 'klingon'" in err.message
    m = read_manifest(make_session(tmp_path / "ok", edit('angle_unit = "deg"',
                                                          'angle_unit = "deg"\nencoding = "cp1252"')))
    assert m.log_format["encoding"] == "cp1252"
    err = problem(tmp_path, edit('command = "u_V"', 'command = "angle_deg"'))
    assert err.key == "log_format.columns" and "'angle_deg' names two columns" in err.message


@pytest.mark.parametrize("text", [
    "a = 1" + "0" * 5000,              # beyond Python's int-from-text limit
    "a = " + "[" * 5000 + "]" * 5000,  # nested deeper than the parser's recursion
], ids=["5000-digits", "deep-nesting"])
def test_toml_the_parser_refuses_is_a_manifest_error(tmp_path, text):
    err = problem(tmp_path, text)
    assert err.key is None and "invalid TOML" in err.message


def test_utf16_manifest_is_read(tmp_path):
    folder = make_session(tmp_path / "V01" / "s1")
    (folder / "session.toml").write_text(MANIFEST, encoding="utf-16")
    assert read_manifest(folder).volunteer == "V01"


@pytest.mark.parametrize("value", ['"' + "V" * 300 + '"', '"V\\u0000"'], ids=["300-bytes", "nul"])
def test_fes_validate_reports_an_unusable_volunteer_id(tmp_path, value):
    """Finding 1: such an id crashed the cache of `fes run` while `fes validate` said ok."""
    from pipeline.run import validate

    folder = make_session(tmp_path / "V01" / "s1", edit('volunteer = "V01"', f"volunteer = {value}"))
    (result,) = validate(folder, jobs=1)
    assert result.status == "failed"
    assert result.error.startswith(f"{folder / 'session.toml'}: volunteer: "), result.error


def test_toml_error_at_the_end_names_a_line(tmp_path):
    """Found by the fuzz test: tomllib says 'at end of document' without a line."""
    err = problem(tmp_path, MANIFEST + "-")
    assert err.key is None and "at end of document" in err.message
    assert f"(line {MANIFEST.count(chr(10)) + 1}, the last)" in err.message

"""The ``fes`` command line (DESIGN.md section 6): parsing, exit statuses, ``fes design`` output."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from pipeline import cli
from pipeline.design.pi import design_pi
from pipeline.design.rst import design_rst, poly_from_poles


@pytest.mark.parametrize(
    ("text", "expected"),
    [("45:90:5", [45.0 + 5 * i for i in range(10)]),
     ("1.5:4:0.5", [1.5, 2.0, 2.5, 3.0, 3.5, 4.0]),
     ("60", [60.0]),
     ("45,60", [45.0, 60.0]),
     ("0.1:0.3:0.1", [0.1, 0.2, 0.3])],
    ids=["degrees", "wc-tp", "single", "list", "float-steps"],
)
def test_parse_range(text, expected):
    assert cli.parse_range(text) == expected


@pytest.mark.parametrize("text", ["45:90", "90:45:5", "45:90:0", "a:b:c", "", "1:2:3:4"])
def test_parse_range_rejects(text):
    with pytest.raises(argparse.ArgumentTypeError):
        cli.parse_range(text)


def test_design_pi_json_is_one_object_matching_the_library(capsys):
    code = cli.main(["design", "pi", "--kp", "0.6", "--tp", "0.9", "--pm", "45:90:15",
                     "--wc-tp", "1.5:4:0.5", "--kc-max", "4", "--json"])
    assert code == 0
    out = capsys.readouterr().out
    doc = json.loads(out)  # exactly one JSON document, nothing else on stdout
    expected = design_pi(0.6, 0.9, pm_deg=[45, 60, 75, 90], wc_tp=[1.5, 2, 2.5, 3, 3.5, 4],
                         kc_max=4.0)
    assert len(doc["rows"]) == len(expected.rows) > 0
    for row, ref in zip(doc["rows"], expected.rows, strict=True):
        assert {"pm_deg", "wc", "kc", "tc"} <= set(row)
        assert row["pm_deg"] == ref.pm_deg and row["kc"] == pytest.approx(ref.kc)
        assert row["tc"] == pytest.approx(ref.tc) and row["wc"] == pytest.approx(ref.wc)


def test_design_pi_text(capsys):
    assert cli.main(["design", "pi", "--kp", "0.6", "--tp", "0.9"]) == 0
    assert capsys.readouterr().out.splitlines()[0].split()[:2] == ["pm_deg", "wc_tp"]


def test_design_rst_json_poles_and_p(capsys):
    a, b = [1, -1.46, 0.50], [0, -0.16, -0.17]
    poles = [0.8, 0.7 + 0.2j, 0.7 - 0.2j]
    assert cli.main(["design", "rst", "--a", "1 -1.46 0.50", "--b", "0 -0.16 -0.17",
                     "--poles", "0.8 0.7+0.2j 0.7-0.2j", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ref = design_rst(a, b, poly_from_poles(poles))
    for key in ("r", "s", "t"):
        np.testing.assert_allclose(doc[key], getattr(ref, key))
    # A S + B R = P, checked on what was printed
    ps = np.convolve(a, doc["s"])
    br = np.convolve(b, doc["r"])
    n = max(len(ps), len(br))
    closed = np.pad(ps, (0, n - len(ps))) + np.pad(br, (0, n - len(br)))
    p = poly_from_poles(poles)
    np.testing.assert_allclose(closed[: len(p)], p, atol=1e-12)

    assert cli.main(["design", "rst", "--a", "1 -1.46 0.50", "--b", "0 -0.16 -0.17",
                     "--p", "1 -1.88 0.97 -0.08", "--no-integrator", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ref = design_rst(a, b, [1, -1.88, 0.97, -0.08], integrator=False)
    np.testing.assert_allclose(doc["r"], ref.r)
    assert doc["integrator"] is False


@pytest.mark.parametrize(
    "argv",
    [["run", "ROOT"],  # --out is required
     ["frobnicate"],
     ["design", "pi", "--kp", "x", "--tp", "1"],
     ["design", "rst", "--a", "1 -0.5", "--b", "0 1"],  # neither --poles nor --p
     ["design", "rst", "--a", "1", "--b", "1", "--p", "1", "--poles", "0.5"],
     ["run", "ROOT", "--out", "OUT", "--jobs", "0"],
     ["run", "ROOT", "--out", "OUT", "--executor", "spark"]],
    ids=["missing-out", "unknown-command", "bad-number", "no-poles", "poles-and-p", "jobs-0",
         "bad-executor"],
)
def test_argparse_usage_errors_exit_2(argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2


def test_value_errors_exit_2(tmp_path, capsys):
    assert cli.main(["design", "pi", "--kp", "0.6", "--tp", "0.9", "--pm", "30"]) == 2
    assert "pm_deg" in capsys.readouterr().err
    assert cli.main(["run", str(tmp_path / "missing"), "--out", str(tmp_path / "out")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert cli.main(["validate", str(tmp_path / "missing")]) == 2
    (tmp_path / "empty").mkdir()
    assert cli.main(["ingest", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert cli.main(["analyze", str(tmp_path / "empty")]) == 2
    assert cli.main(["run", str(tmp_path / "empty"), "--out", str(tmp_path / "o"),
                     "--scheduler", "tcp://127.0.0.1:1"]) == 2


def test_console_script_exit_status(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(tmp_path / "nope"),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "no such folder" in proc.stderr


def test_simulate_writes_the_example_cohort_layout(tmp_path, example_dir):
    out = tmp_path / "example"
    # no --seed: the default is the seed datasets/example was made with, so it is reproduced
    assert cli.main(["simulate", "--cohort", "example", "--out", str(out), "-q"]) == 0

    def session_files(root):  # what lives in the volunteer folders (not READMEs beside them)
        return sorted(p.relative_to(root).as_posix() for p in root.glob("*/**/*") if p.is_file())

    assert session_files(out) == session_files(example_dir) != []
    for name in session_files(out):
        assert (out / name).read_bytes() == (example_dir / name).read_bytes(), name


def test_params_file_reaches_the_analysis_and_a_bad_key_is_a_usage_error(
        tmp_path, small_example, capsys):
    good = tmp_path / "params.toml"
    good.write_text("[identify]\ndelay_bounds_s = [0.0, 6.0]\n[metrics]\nsettling_band = 0.02\n")
    out = tmp_path / "out"
    assert cli.main(["analyze", str(out), "--params", str(good), "-q"]) == 2  # no MCAP yet
    assert cli.main(["ingest", str(small_example), "--out", str(out), "-q"]) == 0
    assert cli.main(["analyze", str(out), "--params", str(good), "-q"]) == 0
    docs = sorted((out / "analysis").rglob("*.json"))
    assert docs
    params = json.loads(docs[0].read_text())["params"]
    assert params["identify"]["delay_bounds_s"] == [0.0, 6.0]
    assert params["metrics"]["settling_band"] == 0.02
    assert params["metrics"]["emd_hold_s"] == 0.2  # untouched defaults stay

    bad = tmp_path / "bad.toml"
    bad.write_text("[metrics]\nsettling_bnd = 0.02\n")
    capsys.readouterr()
    assert cli.main(["analyze", str(out), "--params", str(bad), "-q"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "settling_bnd" in err and "settling_band" in err
    broken = tmp_path / "broken.toml"
    broken.write_text("[metrics\n")
    assert cli.main(["analyze", str(out), "--params", str(broken), "-q"]) == 2
    assert str(broken) in capsys.readouterr().err


def _corrupt_truncated_row(folder):
    log = folder / "t01_log.csv"
    lines = log.read_text(encoding="utf-8").splitlines(keepends=True)
    lines[9] = lines[9].rsplit(";", 2)[0] + "\n"  # drop the last two fields of line 10
    log.write_text("".join(lines), encoding="utf-8")
    return "t01_log.csv:10:"


def _corrupt_non_numeric(folder):
    log = folder / "t01_log.csv"
    lines = log.read_text(encoding="utf-8").splitlines(keepends=True)
    fields = lines[11].split(";")
    fields[1] = "12,3a"
    lines[11] = ";".join(fields)
    log.write_text("".join(lines), encoding="utf-8")
    return "t01_log.csv:12:"


def _corrupt_unknown_key(folder):
    toml = folder / "session.toml"
    toml.write_text(toml.read_text(encoding="utf-8").replace(
        'side = "right"', 'side = "right"\nsidee = "left"'), encoding="utf-8")
    return "sidee"


def _corrupt_escaping_path(folder):
    toml = folder / "session.toml"
    toml.write_text(toml.read_text(encoding="utf-8").replace(
        'log = "t01_log.csv"', 'log = "../../V02/2019-05-23_right/t01_log.csv"'), encoding="utf-8")
    return "trials[1].log"


@pytest.mark.parametrize("corrupt", [_corrupt_truncated_row, _corrupt_non_numeric,
                                     _corrupt_unknown_key, _corrupt_escaping_path],
                         ids=["truncated-row", "non-numeric-cell", "unknown-key", "escaping-path"])
def test_bad_session_is_named_without_traceback_and_writes_no_mcap(tmp_path, example_dir, corrupt):
    """Issue 2: a clear error naming file and line or key, no traceback, no output file, and the
    other session of the batch still ingested."""
    import shutil

    root = tmp_path / "root"
    shutil.copytree(example_dir, root)
    bad = root / "V01" / "2019-05-03_right"
    where = corrupt(bad)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", str(root), "--out",
                           str(out), "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert where in proc.stderr, proc.stderr
    record = json.loads((out / "ingest.json").read_text())
    failed = [s for s in record["sessions"] if s["status"] == "failed"]
    assert [s["session"] for s in failed] == ["2019-05-03_right"]
    assert where in failed[0]["error"]
    assert not (out / "mcap" / "V01").exists() or not any((out / "mcap" / "V01").iterdir())
    assert (out / "mcap" / "V02" / "2019-05-23_right.mcap").is_file()
    assert not list(out.rglob("*.tmp*"))


# --------------------------------------------------------------------------------------------
# Issue 12: one-line errors with a next step, through the real console script.


def _fes(*args, env=None, timeout=120):
    import os

    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=full_env)


def _one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_view_without_a_display_says_so_at_once_and_suggests_save(tmp_path, example_analyzed):
    mcap = next((example_analyzed[0] / "mcap").rglob("*.mcap"))
    proc = _fes("view", mcap, env={"DISPLAY": "", "WAYLAND_DISPLAY": ""}, timeout=30)
    _one_line_error(proc, "no display", "--save")
    rrd = tmp_path / "s.rrd"
    proc = _fes("view", mcap, "--save", rrd, env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {rrd}" in proc.stderr and rrd.stat().st_size > 0


def test_simulate_into_a_file_is_a_usage_error(tmp_path):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    _one_line_error(_fes("simulate", "--cohort", "example", "--out", target), str(target),
                    "is a file")
    assert target.read_text() == "keep me"


def test_report_before_analyze_says_to_run_analyze(tmp_path, example_dir):
    out = tmp_path / "out"
    assert cli.main(["ingest", str(example_dir), "--out", str(out), "-q"]) == 0
    _one_line_error(_fes("report", out), "no analysis found", f"fes analyze {out}")


def test_report_on_a_missing_folder_says_no_such_folder(tmp_path):
    _one_line_error(_fes("report", tmp_path / "nonexistent"), "no such folder")
    (tmp_path / "plain").mkdir()
    _one_line_error(_fes("report", tmp_path / "plain"), "not a fes output folder")


def test_validate_accepts_a_session_toml(example_dir):
    toml = example_dir / "V01" / "2019-05-03_right" / "session.toml"
    proc = _fes("validate", toml)
    assert proc.returncode == 0, proc.stderr
    assert "1 session(s) checked, 0 failed" in proc.stderr


def test_a_mistyped_parameter_is_a_usage_error_and_deletes_nothing(tmp_path, example_analyzed):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(example_analyzed[0], out)
    before = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    bad = tmp_path / "bad.toml"
    bad.write_text('[metrics]\nsettling_band = "5%"\n')
    proc = _fes("analyze", out, "--params", bad)
    _one_line_error(proc, str(bad), "metrics.settling_band", "expected a finite number", "'5%'")
    assert sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file()) == before


def test_help_texts_explain_root_out_and_params():
    text = _fes("run", "--help").stdout
    assert "ROOT" in text and "session.toml" in text and "mirrors ROOT" in text
    for section in ("metrics", "smoothing", "identify", "design", "slips", "replay"):
        assert f"[{section}]" in text
    simulate = _fes("simulate", "--help").stdout
    assert "datasets/example" in simulate and "default 1" in simulate
    assert "--out" in simulate and "folder to write" in simulate
    for command in (["simulate"], ["design", "pi"], ["view"], ["validate"]):
        assert "--verbose" not in _fes(*command, "--help").stdout, command
    assert "--verbose" in _fes("report", "--help").stdout


def test_version():
    from pipeline import __version__

    proc = _fes("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"fes {__version__}"


def test_a_failed_trial_is_counted_and_warned_about_but_the_run_succeeds(tmp_path, example_dir):
    import re
    import shutil

    root = tmp_path / "root"
    session = root / "V01" / "2019-05-03_right"
    shutil.copytree(example_dir / "V01" / "2019-05-03_right", session)
    toml = session / "session.toml"
    # t02 without its capture, and a log in which the stimulator is never switched on
    toml.write_text(re.sub(r'(?m)^scope = \{ file = "t02_scope.csv".*\n', "",
                           toml.read_text(encoding="utf-8")), encoding="utf-8")
    log = session / "t02_log.csv"
    lines = log.read_text(encoding="utf-8").splitlines(keepends=True)
    body = [";".join([*row.split(";")[:2], "0,00", row.split(";")[3], "0,00", "0\n"])
            for row in lines[3:]]
    log.write_text("".join(lines[:3] + body), encoding="utf-8")
    out = tmp_path / "out"
    proc = _fes("run", root, "--out", out, "--jobs", "1", timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "ok, 1 trial failed: t02: stimulation never starts" in proc.stderr
    assert "warning: 1 trial(s) could not be analysed" in proc.stderr
    record = json.loads((out / "run.json").read_text())
    assert record["failed_trials"] == 1
    assert list(record["sessions"][0]["failed_trials"]) == ["t02"]

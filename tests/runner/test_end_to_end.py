"""The real stages on real session folders: failure isolation, warm runs, Dask, kill safety.

Data: the committed example cohort (``datasets/example``), copied to a temporary folder; a
"corrupt" session is a copy of one of its sessions under a new volunteer name with its
oscilloscope capture truncated mid-line.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest

from pipeline import cli
from pipeline import run as runner
from pipeline._io import is_temp_name
from pipeline._resources import load_schema
from pipeline.session import discover_sessions, read_manifest
from pipeline.store import read_session

SESSION_OUTPUTS = (("mcap", ".mcap"), ("analysis", ".json"), ("rerun", ".rrd"))


def copy_session(folder: Path, root: Path, volunteer: str) -> Path:
    """Copy a session folder under ``root/<volunteer>/`` with the manifest's volunteer renamed."""
    target = root / volunteer / folder.name
    shutil.copytree(folder, target)
    toml = target / "session.toml"
    text, n = re.subn(r'(?m)^volunteer\s*=\s*".*"$', f'volunteer = "{volunteer}"',
                      toml.read_text(encoding="utf-8"))
    assert n == 1
    toml.write_text(text, encoding="utf-8")
    return target


def truncate_capture(folder: Path) -> Path:
    """Cut the first trial's oscilloscope capture in the middle of a data line."""
    manifest = read_manifest(folder)
    scope = next(t.scope.file for t in manifest.trials if t.scope is not None)
    data = scope.read_bytes()
    cut = int(len(data) * 0.6)
    while data[cut - 1:cut] in (b"\n", b"\r"):  # make sure the last line is really cut short
        cut -= 1
    scope.write_bytes(data[:cut - 2])
    return scope


def tables(out: Path) -> dict[str, bytes]:
    return {name: (out / "tables" / name).read_bytes()
            for name in ("trials.csv", "correlations.csv", "trials.parquet")}


def analysis_files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted((out / "analysis").glob("*/*.json"))}


def assert_complete(out: Path) -> None:
    """Every file under a final name is whole (a killed run may leave temporaries only)."""
    from mcap.reader import make_reader

    for path in out.rglob("*"):
        if not path.is_file() or is_temp_name(path.name) or path.name == ".lock":
            continue
        if path.suffix == ".json":
            json.loads(path.read_text(encoding="utf-8"))
        elif path.suffix == ".csv":
            pd.read_csv(path)
        elif path.suffix == ".parquet":
            pd.read_parquet(path)
        elif path.suffix == ".mcap":
            with open(path, "rb") as fh:
                assert make_reader(fh).get_summary() is not None, path
        elif path.suffix == ".html":
            assert path.read_text(encoding="utf-8").rstrip().endswith("</html>"), path
        elif path.suffix == ".rrd":
            assert path.stat().st_size > 0, path


@pytest.fixture(scope="module")
def cohort(tmp_path_factory, example_dir) -> Path:
    if not any(example_dir.rglob("session.toml")):
        pytest.fail(f"the example cohort {example_dir} holds no session")
    root = tmp_path_factory.mktemp("cohort") / "root"
    shutil.copytree(example_dir, root)
    return root


@pytest.fixture(scope="module")
def corrupt_cohort(cohort, tmp_path_factory) -> tuple[Path, Path]:
    """The example cohort plus one session whose capture is truncated; returns (root, capture)."""
    root = tmp_path_factory.mktemp("corrupt") / "root"
    shutil.copytree(cohort, root)
    bad = copy_session(discover_sessions(root)[0], root, "VBAD")
    return root, truncate_capture(bad)


@pytest.fixture(scope="module")
def reference(cohort, tmp_path_factory):
    """One cold run of the clean cohort with the local process pool: (out, report, seconds)."""
    out = tmp_path_factory.mktemp("reference") / "out"
    t0 = time.perf_counter()
    report = runner.run(cohort, out, jobs=2)
    return out, report, time.perf_counter() - t0


def test_reference_run_outputs_are_valid(reference, cohort):
    out, report, _ = reference
    assert report.exit_code == 0, [s.error for s in report.failed]
    sessions = [read_manifest(f) for f in discover_sessions(cohort)]
    assert len(report.sessions) == len(sessions) >= 1
    schema = load_schema("analysis.schema")
    n_trials = 0
    for m in sessions:
        for kind, suffix in SESSION_OUTPUTS:
            assert (out / kind / m.volunteer / f"{m.name}{suffix}").is_file()
        session = read_session(out / "mcap" / m.volunteer / f"{m.name}.mcap")
        assert list(session.trials) == [t.id for t in m.trials]
        doc = json.loads((out / "analysis" / m.volunteer / f"{m.name}.json").read_text())
        jsonschema.validate(doc, schema)
        n_trials += len(m.trials)
    trials = pd.read_csv(out / "tables" / "trials.csv")
    assert len(trials) == n_trials
    assert list(trials.columns[:4]) == ["volunteer", "session", "trial", "kind"]
    assert (out / "reports" / "index.html").is_file()
    assert (out / "reports" / "cohort.html").is_file()
    record = json.loads((out / "run.json").read_text())
    assert {s["status"] for s in record["sessions"]} == {"ok"}
    assert all(set(s["stages"]) == {"ingest", "analyze", "rerun", "figures"} for s in record["sessions"])
    assert_complete(out)


def test_unchanged_rerun_does_no_work(reference, cohort):
    out, _, _ = reference
    before = tables(out)
    report = runner.run(cohort, out, jobs=2)
    log = report.stage_log()
    assert log and {row["action"] for row in log} == {"skipped"}, log
    assert {s.status for s in report.sessions} == {"skipped"}
    assert tables(out) == before


def test_corrupt_capture_fails_only_that_session(corrupt_cohort, reference, tmp_path, capsys):
    root, capture = corrupt_cohort
    out = tmp_path / "out"
    # Start from the clean run's outputs: the cache is keyed by file contents, not by where ROOT
    # is, so only the new session and the cohort stages have work to do.
    shutil.copytree(reference[0], out)
    code = cli.main(["run", str(root), "--out", str(out), "--jobs", "2", "--quiet"])
    assert code == 1
    record = json.loads((out / "run.json").read_text())
    assert {s["status"] for s in record["sessions"] if s["volunteer"] != "VBAD"} == {"skipped"}
    # same analysed sessions as the clean run: same tables; the index now lists the failure
    assert {k: v["action"] for k, v in record["cohort"].items()} == {"tables": "skipped",
                                                                      "report": "ran"}
    assert str(capture) in (out / "reports" / "index.html").read_text(encoding="utf-8")
    failed = [s for s in record["sessions"] if s["status"] == "failed"]
    assert [s["volunteer"] for s in failed] == ["VBAD"]
    assert re.match(rf"^{re.escape(str(capture))}:\d+: .+", failed[0]["error"]), failed[0]["error"]
    assert failed[0]["input_hash"] and failed[0]["stages"].keys() == {"ingest"}
    assert not (out / "mcap" / "VBAD").exists() or not any((out / "mcap" / "VBAD").iterdir())
    # the other sessions' outputs are exactly those of a clean run
    ref_out = reference[0]
    assert tables(out) == tables(ref_out)
    assert analysis_files(out) == analysis_files(ref_out)
    assert_complete(out)
    err = capsys.readouterr().err
    assert str(capture) in err


def test_dask_executor_matches_local(reference, cohort, tmp_path):
    out = tmp_path / "dask"
    report = runner.run(cohort, out, jobs=2, executor="dask")
    assert report.exit_code == 0, [s.error for s in report.failed]
    ref_out = reference[0]
    trials_csv = "tables/trials.csv"
    assert (out / trials_csv).read_bytes() == (ref_out / trials_csv).read_bytes()
    assert tables(out) == tables(ref_out)
    assert analysis_files(out) == analysis_files(ref_out)


def test_killed_runs_resume_to_identical_outputs(reference, cohort, tmp_path):
    ref_out, _, ref_seconds = reference
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(cohort), "--out", str(out),
           "--jobs", "2", "--quiet"]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    # SIGKILL the run (and its workers) at random points of a cold run's duration; each killed
    # run resumes from what the previous ones completed. A run that finishes before its kill
    # point is not a test of anything: start that cycle again from an empty OUT.
    rng = np.random.default_rng(20261213)
    kills = attempts = 0
    while kills < 3 and attempts < 8:
        attempts += 1
        delay = rng.uniform(0.3, 0.7 * (ref_seconds + 2.0))
        proc = subprocess.Popen(cmd, env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=delay)
            shutil.rmtree(out)
            continue
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes
            proc.wait()
            kills += 1
        assert_complete(out)
    assert kills >= 2, f"only {kills} of {attempts} runs were still running at their kill point"
    final = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    assert not [p for p in out.rglob("*") if is_temp_name(p.name)]
    assert tables(out) == tables(ref_out)
    assert analysis_files(out) == analysis_files(ref_out)


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob("*")}


def test_validate_writes_nothing(corrupt_cohort, tmp_path, monkeypatch, capsys):
    root, capture = corrupt_cohort
    monkeypatch.chdir(tmp_path)
    before_root, before_cwd = snapshot(root), snapshot(tmp_path)
    assert cli.main(["validate", str(root), "--jobs", "2"]) == 1
    err = capsys.readouterr().err
    assert str(capture) in err and "1 failed" in err
    assert snapshot(root) == before_root and snapshot(tmp_path) == before_cwd


def test_ingest_then_analyze_then_report(corrupt_cohort, reference, tmp_path, capsys):
    root, capture = corrupt_cohort
    ref_out = reference[0]
    out = tmp_path / "out"
    shutil.copytree(ref_out, out)
    assert cli.main(["ingest", str(root), "--out", str(out), "--jobs", "2"]) == 1
    assert str(capture) in capsys.readouterr().err
    record = json.loads((out / "ingest.json").read_text())
    assert {s["volunteer"]: s["status"] for s in record["sessions"]}["VBAD"] == "failed"
    assert {s["status"] for s in record["sessions"] if s["volunteer"] != "VBAD"} == {"skipped"}
    assert (out / "run.json").read_bytes() == (ref_out / "run.json").read_bytes()  # untouched

    first = sorted((out / "analysis").glob("*/*.json"))[0]
    first.unlink()
    shutil.rmtree(out / "tables")
    assert cli.main(["analyze", str(out), "-q"]) == 0
    record = json.loads((out / "analyze.json").read_text())
    assert sorted(s["status"] for s in record["sessions"]) == ["ok"] + ["skipped"] * (
        len(record["sessions"]) - 1)
    assert cli.main(["report", str(out), "-q"]) == 0
    record = json.loads((out / "report.json").read_text())
    assert record["cohort"]["tables"]["action"] == "ran"
    assert analysis_files(out) == analysis_files(ref_out)
    assert tables(out) == tables(ref_out)


def test_view_saves_a_recording(reference, tmp_path):
    mcap = next((reference[0] / "mcap").glob("*/*.mcap"))
    target = tmp_path / "session.rrd"
    assert cli.main(["view", str(mcap), "--save", str(target)]) == 0
    assert target.stat().st_size > 0
    assert cli.main(["view", str(tmp_path / "missing.mcap")]) == 2


def test_dask_scheduler_address_and_a_failing_task(corrupt_cohort, reference, tmp_path):
    from distributed import LocalCluster

    root, capture = corrupt_cohort
    out = tmp_path / "out"
    shutil.copytree(reference[0], out)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        code = cli.main(["run", str(root), "--out", str(out), "--executor", "dask",
                         "--scheduler", cluster.scheduler_address, "-q"])
    assert code == 1
    record = json.loads((out / "run.json").read_text())
    assert record["executor"] == "dask"
    failed = [s for s in record["sessions"] if s["status"] == "failed"]
    assert [s["volunteer"] for s in failed] == ["VBAD"]
    assert failed[0]["error"].startswith(f"{capture}:")
    assert tables(out) == tables(reference[0])

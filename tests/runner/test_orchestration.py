"""Runner orchestration against small stand-in workers: caching, invalidation, failure isolation.

The stand-ins (``runner_fakes.py``) keep the real stages' declared inputs and outputs and replace
only the workers; the real stages are exercised end to end in ``test_end_to_end.py``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from pipeline import run as runner

sys.path.insert(0, str(Path(__file__).parent))  # spawned workers inherit sys.path
from runner_fakes import FAKES, make_cohort


def run(root, out, **kwargs):
    return runner.run(root, out, jobs=1, registry=FAKES, **kwargs)


def actions(report) -> dict[tuple[str, str], str]:
    return {(row["unit"], row["stage"]): row["action"] for row in report.stage_log()}


@pytest.fixture()
def cohort(tmp_path):
    root = tmp_path / "root"
    return root, make_cohort(root, 3), tmp_path / "out"


def test_first_run_writes_every_output_and_run_json(cohort):
    root, folders, out = cohort
    report = run(root, out)
    assert report.exit_code == 0
    assert set(actions(report).values()) == {"ran"}
    for v in ("V00", "V01", "V02"):
        for path in (f"mcap/{v}/2019-05-03_right.mcap", f"analysis/{v}/2019-05-03_right.json",
                     f"rerun/{v}/2019-05-03_right.rrd", f"reports/{v}.html"):
            assert (out / path).is_file(), path
    record = json.loads((out / "run.json").read_text())
    assert {"version", "started", "finished", "sessions"} <= set(record)
    assert record["versions"]["numpy"] and record["versions"]["python"]
    entry = record["sessions"][0]
    assert {"volunteer", "session", "path", "status", "error", "stages", "input_hash"} <= set(entry)
    assert entry["status"] == "ok" and entry["error"] is None
    assert set(entry["stages"]) == {"ingest", "analyze", "rerun", "figures"}
    assert entry["path"] == str(folders[0])
    assert len(entry["input_hash"]) == 64
    assert (out / "tables" / "trials.csv").read_text().count("\n") == 4


def test_unchanged_rerun_does_no_work(cohort):
    root, _, out = cohort
    run(root, out)
    report = run(root, out)
    assert set(actions(report).values()) == {"skipped"}
    assert {s.status for s in report.sessions} == {"skipped"}
    assert all("cache hit" in row["reason"] for row in report.stage_log())
    assert report.exit_code == 0


def test_changing_one_file_reruns_only_that_session_and_the_cohort(cohort):
    root, folders, out = cohort
    run(root, out)
    with open(folders[1] / "t01_log.csv", "a") as fh:
        fh.write("0.1,2,3\n")
    report = run(root, out)
    got = actions(report)
    assert got[("V01/2019-05-03_right", "ingest")] == "ran"
    assert got[("V01/2019-05-03_right", "analyze")] == "ran"
    assert got[("V00/2019-05-03_right", "ingest")] == "skipped"
    assert got[("V02/2019-05-03_right", "rerun")] == "skipped"
    assert got[("cohort", "tables")] == "ran" and got[("cohort", "report")] == "ran"
    reason = next(r["reason"] for r in report.stage_log()
                  if r["unit"].startswith("V01") and r["stage"] == "ingest")
    assert reason == "inputs changed (t01_log.csv)"


def test_config_slice_and_force_invalidate(cohort):
    root, _, out = cohort
    run(root, out)
    report = run(root, out, params={"metrics": {"settling_band": 0.075}})
    got = actions(report)
    assert got[("V00/2019-05-03_right", "ingest")] == "skipped"
    assert got[("V00/2019-05-03_right", "analyze")] == "ran"
    reason = next(r["reason"] for r in report.stage_log() if r["stage"] == "analyze")
    assert reason == "config changed (params)"
    report = run(root, out, params={"metrics": {"settling_band": 0.075}}, force=True)
    assert set(actions(report).values()) == {"ran"}
    assert all(r["reason"] == "forced (--force)" for r in report.stage_log())


def test_an_unknown_or_mistyped_parameter_is_refused_before_anything_is_touched(cohort):
    root, _, out = cohort
    run(root, out)
    before = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    with pytest.raises(runner.UsageError, match="unknown section"):
        run(root, out, params={"jobs": 4})
    with pytest.raises(runner.UsageError,
                       match=r"metrics.settling_band: expected a finite number, got '5%'"):
        run(root, out, params={"metrics": {"settling_band": "5%"}})
    after = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    assert after == before


def test_missing_or_tampered_output_is_recomputed(cohort):
    root, _, out = cohort
    run(root, out)
    (out / "reports" / "V02.html").unlink()  # an output named by the data (dynamic)
    report = run(root, out)
    log = {(r["unit"], r["stage"]): r for r in report.stage_log()}
    assert log[("cohort", "report")]["reason"].startswith("output V02.html missing")
    assert (out / "reports" / "V02.html").is_file()
    (out / "analysis" / "V00" / "2019-05-03_right.json").unlink()
    (out / "tables" / "correlations.csv").write_text("edited by hand\n")
    report = run(root, out)
    log = {(r["unit"], r["stage"]): r for r in report.stage_log()}
    assert log[("V00/2019-05-03_right", "analyze")]["action"] == "ran"
    assert log[("V00/2019-05-03_right", "analyze")]["reason"].startswith("output analysis missing")
    assert log[("V00/2019-05-03_right", "ingest")]["action"] == "skipped"
    assert log[("cohort", "tables")]["reason"].startswith("output correlations_csv changed")
    assert (out / "tables" / "correlations.csv").read_text() != "edited by hand\n"


def test_format_error_fails_one_session_verbatim_others_complete(cohort):
    root, folders, out = cohort
    run(root, out)
    bad = folders[1] / "t01_log.csv"
    bad.write_text("t_s,angle_deg,command_vpp\n0,1,1\nCORRUPT\n")
    report = run(root, out)
    assert report.exit_code == 1
    by_vol = {s.volunteer: s for s in report.sessions}
    assert by_vol["V01"].status == "failed"
    assert by_vol["V01"].error == f"{bad}:3: expected 3 numeric cells, found 1 (truncated row?)"
    assert by_vol["V00"].status == "skipped" and by_vol["V02"].status == "skipped"
    # the failed session's stale outputs are gone; the cohort tables hold the two others only
    assert not (out / "mcap" / "V01" / "2019-05-03_right.mcap").exists()
    assert not (out / "analysis" / "V01" / "2019-05-03_right.json").exists()
    table = (out / "tables" / "trials.csv").read_text()
    assert "V00" in table and "V02" in table and "V01" not in table
    record = json.loads((out / "run.json").read_text())
    assert [s["status"] for s in record["sessions"]] == ["skipped", "failed", "skipped"]
    assert record["sessions"][1]["input_hash"] != record["sessions"][0]["input_hash"]

    # unchanged again: the data error is remembered, nothing is parsed, the text is identical
    again = run(root, out)
    assert set(actions(again).values()) == {"skipped"}
    assert again.failed[0].error == by_vol["V01"].error and again.exit_code == 1
    # --force retries it; fixing the file clears it
    forced = run(root, out, force=True)
    assert actions(forced)[("V01/2019-05-03_right", "ingest")] == "failed"
    bad.write_text("t_s,angle_deg,command_vpp\n0,1,1\n")
    fixed = run(root, out)
    assert fixed.exit_code == 0
    assert actions(fixed)[("V01/2019-05-03_right", "ingest")] == "ran"


def test_unexpected_exception_names_type_and_project_frame(cohort):
    root, folders, out = cohort
    (folders[0] / "ol_log.csv").write_text("BUG\n")
    report = run(root, out)
    failed = report.failed[0]
    assert failed.volunteer == "V00"
    assert failed.error.startswith("KeyError: 'missing'")
    assert failed.log[-1]["stage"] == "analyze" and failed.log[-1]["action"] == "failed"
    assert failed.traceback and any("pipeline/run/engine.py" in line for line in failed.traceback)
    assert report.exit_code == 1
    # not a data error: retried on the next run (the code may have been fixed)
    again = run(root, out)
    assert actions(again)[("V00/2019-05-03_right", "analyze")] == "failed"
    assert actions(again)[("V00/2019-05-03_right", "ingest")] == "skipped"


def test_bad_manifest_fails_that_session_with_the_key(cohort):
    root, folders, out = cohort
    toml = folders[2] / "session.toml"
    toml.write_text(toml.read_text().replace('side = "right"', 'side = "up"'))
    report = run(root, out)
    failed = report.failed
    assert len(failed) == 1 and failed[0].path == str(folders[2])
    assert failed[0].error.startswith(f"{toml}: side:")
    assert report.exit_code == 1
    assert len([s for s in report.sessions if s.status == "ok"]) == 2


def test_duplicate_output_names_are_refused(cohort):
    root, folders, out = cohort
    twin = root / "elsewhere" / "2019-05-03_right"
    twin.mkdir(parents=True)
    for f in folders[0].iterdir():
        (twin / f.name).write_bytes(f.read_bytes())
    report = run(root, out)
    assert len(report.failed) == 1
    assert "also defined by" in report.failed[0].error


def test_usage_errors(tmp_path):
    with pytest.raises(runner.UsageError, match="no such folder"):
        run(tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(runner.UsageError, match="no session folder"):
        run(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(runner.UsageError, match="jobs"):
        runner.run(tmp_path / "empty", tmp_path / "out", jobs=0)
    make_cohort(tmp_path / "root", 1)
    (tmp_path / "file").write_text("")
    with pytest.raises(runner.UsageError, match="not a folder"):
        run(tmp_path / "root", tmp_path / "file")
    with pytest.raises(runner.UsageError, match="differ"):
        run(tmp_path / "root", tmp_path / "root")
    with pytest.raises(runner.UsageError, match="dask"):
        run(tmp_path / "root", tmp_path / "out", scheduler="tcp://127.0.0.1:1")


def test_stale_temporary_files_are_removed_and_never_final(cohort):
    root, _, out = cohort
    run(root, out)
    stale = out / "analysis" / "V00" / ".2019-05-03_right.tmp999.json"
    stale.write_text("{partial")
    run(root, out)
    assert not stale.exists()


def test_starting_from_out_analyze_only(cohort):
    root, _, out = cohort
    run(root, out, stages=("ingest",))
    assert not (out / "analysis").exists()
    report = run(None, out, stages=("analyze",), record_name="analyze.json")
    assert [s.status for s in report.sessions] == ["ok"] * 3
    assert (out / "analyze.json").is_file()
    with pytest.raises(runner.UsageError, match="needs ROOT"):
        run(None, out, stages=("ingest",))


def test_summary_names_failures(cohort):
    root, folders, out = cohort
    (folders[1] / "ol_log.csv").write_text("CORRUPT\n")
    report = run(root, out)
    text = runner.format_summary(report)
    assert "failed" in text and "ol_log.csv:3" in text
    assert "1 failed" in text.splitlines()[-1]
    quiet = runner.format_summary(report, failures_only=True)
    assert "V00" not in quiet and "V01" in quiet


def test_dump_json_is_deterministic_and_strict():
    import numpy as np

    doc = {"b": np.float64(0.1) * 3, "a": [np.int64(2), float("nan"), np.array([1.5, np.inf])]}
    text = runner.dump_json(doc)
    assert text == runner.dump_json(dict(reversed(doc.items())))
    assert json.loads(text) == {"a": [2, None, [1.5, None]], "b": 0.30000000000000004}


def test_process_pool_matches_serial_and_isolates_a_dying_worker(tmp_path):
    root = tmp_path / "root"
    folders = make_cohort(root, 4)
    serial = runner.run(root, tmp_path / "serial", jobs=1, registry=FAKES)
    pooled = runner.run(root, tmp_path / "pool", jobs=2, registry=FAKES)
    assert serial.exit_code == pooled.exit_code == 0
    for rel in ("tables/trials.csv", "analysis/V03/2019-05-03_right.json"):
        assert (tmp_path / "serial" / rel).read_bytes() == (tmp_path / "pool" / rel).read_bytes()

    (folders[2] / "ol_log.csv").write_text("CRASH\n")
    (folders[1] / "ol_log.csv").write_text("t_s,angle_deg,command_vpp\n0,9,9\n")
    report = runner.run(root, tmp_path / "pool", jobs=2, registry=FAKES)
    status = {s.volunteer: s.status for s in report.sessions}
    assert status == {"V00": "skipped", "V01": "ok", "V02": "failed", "V03": "skipped"}
    assert report.failed[0].error.startswith("BrokenProcessPool: worker lost")
    assert "V01" in (tmp_path / "pool" / "tables" / "trials.csv").read_text()


def test_a_second_concurrent_run_on_the_same_out_is_refused(cohort):
    fcntl = pytest.importorskip("fcntl")
    root, _, out = cohort
    out.mkdir()
    with open(out / ".lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running fes run holds it
        with pytest.raises(runner.UsageError, match="another fes run"):
            run(root, out)
    assert run(root, out).exit_code == 0  # released (a killed run releases it too)


def test_a_stage_that_cannot_be_imported_fails_its_stage_not_the_run(cohort):
    from dataclasses import replace

    root, _, out = cohort

    def broken_config(params):  # noqa: ARG001 - stage_config signature
        raise runner.StageUnavailable("stage 'analyze' needs pipeline.nowhere.params (gone)")

    registry = {**FAKES, "analyze": replace(FAKES["analyze"], stage_config=broken_config)}
    report = runner.run(root, out, jobs=1, registry=registry)
    assert report.exit_code == 1
    assert {s.status for s in report.sessions} == {"failed"}
    assert all(s.error.startswith("StageUnavailable: stage 'analyze' needs") for s in report.sessions)
    assert all(s.log[0]["action"] == "ran" for s in report.sessions)  # ingest still ran
    assert (out / "mcap" / "V00" / "2019-05-03_right.mcap").is_file()

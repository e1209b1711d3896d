"""Issue 13 on the runner: nothing a session can hold aborts the batch or loses another's results.

Run against the stand-in workers (``runner_fakes.py``), which keep the real stages' declared
inputs and outputs; the kill test (``test_kill.py``) runs the real stages.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from pipeline import _io
from pipeline import run as runner
from pipeline.run import plan
from pipeline.session import _name_problem

sys.path.insert(0, str(Path(__file__).parent))  # spawned workers inherit sys.path
from runner_fakes import FAKES, MANIFEST, make_cohort


def run(root, out, **kwargs):
    return runner.run(root, out, jobs=1, registry=FAKES, **kwargs)


@pytest.fixture()
def cohort(tmp_path):
    root = tmp_path / "root"
    return root, make_cohort(root, 3), tmp_path / "out"


def _files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in ("run.json", ".lock")}


@pytest.mark.parametrize("volunteer", ["V" * 300, "V\x00x", "a/b", "..", ".hidden", "tab\tname"],
                         ids=["300-bytes", "nul", "slash", "dotdot", "dot", "control"])
def test_a_volunteer_id_that_cannot_be_a_folder_fails_only_its_session(cohort, volunteer):
    root, folders, out = cohort
    toml = folders[1] / "session.toml"
    text = toml.read_text().replace('volunteer = "V01"', f"volunteer = {json.dumps(volunteer)}")
    toml.write_text(text)
    for _ in range(2):  # and every re-run survives it the same way
        report = run(root, out)
        assert report.exit_code == 1
        failed = report.failed
        assert len(failed) == 1 and "volunteer" in failed[0].error
        assert "cannot be used as a folder name" in failed[0].error
        assert len(failed[0].error) < 400  # the 300-byte id is shortened in the message
        assert {s.volunteer for s in report.sessions if s.status != "failed"} == {"V00", "V02"}
        assert (out / "tables" / "trials.csv").is_file()
        assert json.loads((out / "run.json").read_text())["sessions"]


def test_the_cache_survives_unusable_record_paths(tmp_path):
    from pipeline.run.cache import StageMemory

    for bad in ("x" * 300, "a\x00b"):
        memory = StageMemory(tmp_path / bad / "ingest.json", stage="ingest", version="0")
        assert memory.recorded_outputs() == []
        memory.forget()  # no exception
        assert _name_problem(bad) is not None


def test_a_session_removed_from_root_loses_its_outputs_and_is_not_reported_again(cohort):
    root, folders, out = cohort
    run(root, out)
    assert (out / "reports" / "V02.html").is_file()
    import shutil

    shutil.rmtree(folders[2].parent)
    report = run(root, out)
    assert report.exit_code == 0
    assert not list(out.glob("*/V02")) and not (out / ".cache" / "sessions" / "V02").exists()
    assert not (out / "reports" / "V02.html").exists()  # the report stage dropped the page
    record = json.loads((out / "run.json").read_text())
    removed = [Path(p) for p in record["removed"]]
    assert removed and all("V02" in p.parts for p in removed)
    for kind in ("mcap", "analysis", "rerun", ".cache"):  # every output folder and the records
        assert any(kind in p.parts for p in removed), kind
    assert "V02" not in (out / "tables" / "trials.csv").read_text()
    # fes report starts from OUT/mcap: the removed session does not come back
    again = runner.run(None, out, jobs=1, registry=FAKES, stages=("rerun", "tables", "report"))
    assert {s.volunteer for s in again.sessions} == {"V00", "V01"}
    assert "V02" not in (out / "tables" / "trials.csv").read_text()


def test_a_failure_keeps_every_other_session_and_removes_only_its_own_stale_outputs(cohort):
    root, folders, out = cohort
    run(root, out)
    before = _files(out)
    (folders[1] / "t01_log.csv").write_text("CORRUPT\n")
    report = run(root, out)
    assert [s.volunteer for s in report.failed] == ["V01"]
    after = _files(out)
    for name, data in before.items():
        if "/V01/" in name or "V01.html" in name:
            continue
        if name.startswith(("tables/", "reports/", ".cache/cohort/")):
            continue  # the cohort outputs are rebuilt without V01
        assert after[name] == data, name
    # V01's outputs are gone (they described the old inputs); its folders too
    assert not (out / "mcap" / "V01").exists() and not (out / "analysis" / "V01").exists()
    assert not (out / "reports" / "V01.html").exists()
    failed = report.failed[0]
    assert any(p.endswith("2019-05-03_right.mcap") for p in failed.removed)
    # the report shows the failure and links to no missing file
    index = (out / "reports" / "index.html").read_text()
    assert "V01" in index and "V01.html" not in index.replace("failed: ['V01']", "")


def test_a_failed_cohort_stage_removes_its_outputs(cohort):
    root, _, out = cohort
    run(root, out)
    assert (out / "reports" / "V00.html").is_file()

    def broken_report(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
        raise RuntimeError("the template is gone")

    registry = {**FAKES, "report": replace(FAKES["report"], worker=broken_report)}
    report = runner.run(root, out, jobs=1, registry=registry, force=True)
    assert report.cohort["report"]["action"] == "failed"
    assert not list((out / "reports").glob("*.html"))  # no page describes other data
    assert (out / "tables" / "trials.csv").is_file()


def test_failed_sessions_leave_no_empty_folders(cohort):
    root, folders, out = cohort
    (folders[0] / "t01_log.csv").write_text("CORRUPT\n")
    run(root, out)
    assert not (out / "mcap" / "V00").exists()
    assert not [d for d in out.rglob("*") if d.is_dir() and not any(d.iterdir())]


def test_warnings_of_a_skipped_session_are_carried_over_from_its_record(cohort):
    import warnings

    root, _, out = cohort

    def warning_analyze(**kwargs):
        warnings.warn("poor alignment 17.3 s RMS", UserWarning, stacklevel=1)
        import logging

        logging.getLogger("pipeline.ingest").warning("a logged warning")
        return FAKES["analyze"].worker(**kwargs)

    registry = {**FAKES, "analyze": replace(FAKES["analyze"], worker=warning_analyze)}
    first = runner.run(root, out, jobs=1, registry=registry)
    second = runner.run(root, out, jobs=1, registry=registry)
    assert {s.status for s in second.sessions} == {"skipped"}
    for a, b in zip(first.sessions, second.sessions, strict=True):
        assert a.warnings == b.warnings
        assert "UserWarning: poor alignment 17.3 s RMS" in b.warnings
        assert "WARNING pipeline.ingest: a logged warning" in b.warnings
    record = json.loads((out / "run.json").read_text())
    assert all(s["warnings"] for s in record["sessions"])


def test_failed_trials_are_counted_and_shown_but_the_run_succeeds(cohort):
    root, _, out = cohort

    def analyze_with_a_failed_trial(**kwargs):
        FAKES["analyze"].worker(**kwargs)
        return {"failed_trials": {"t03": "stimulation never starts"}}

    registry = {**FAKES, "analyze": replace(FAKES["analyze"], worker=analyze_with_a_failed_trial)}
    for _ in range(2):  # fresh, then replayed from the cache
        report = runner.run(root, out, jobs=1, registry=registry)
        assert report.exit_code == 0 and report.failed_trials == 3
        record = json.loads((out / "run.json").read_text())
        assert record["failed_trials"] == 3
        assert record["sessions"][0]["failed_trials"] == {"t03": "stimulation never starts"}
        text = runner.format_summary(report)
        assert "ok, 1 trial failed: t03: stimulation never starts" in text.replace(
            "skipped, 1", "ok, 1")
        assert "warning: 3 trial(s) could not be analysed" in text


def test_every_writer_uses_the_one_temp_scheme_the_cleaner_knows(tmp_path):
    nested = _io.temp_path(_io.temp_path(tmp_path / "V01" / "S.mcap"))
    assert nested.name == f"..S.tmp{os.getpid()}.tmp{os.getpid()}.mcap"
    for name in (nested.name, ".S.tmp12.mcap", ".trials.tmp3.parquet", ".V01.tmp9.html"):
        assert _io.is_temp_name(name), name
    for name in ("S.mcap", ".lock", "trials.csv", ".cache"):
        assert not _io.is_temp_name(name), name
    nested.parent.mkdir(parents=True)
    nested.write_bytes(b"partial")
    assert _io.remove_stale_temps(tmp_path) == [nested]


def test_a_writer_killed_midway_leaves_only_a_temp_the_next_run_removes(cohort):
    root, _, out = cohort
    run(root, out)
    stale = _io.temp_path(_io.temp_path(out / "mcap" / "V00" / "2019-05-03_right.mcap"))
    stale.write_bytes(b"half an MCAP")
    run(root, out)
    assert not stale.exists()
    assert not [p for p in out.rglob("*") if _io.is_temp_name(p.name)]


def test_plan_never_raises_on_an_unreadable_manifest(tmp_path):
    root = tmp_path / "root"
    folder = root / "V00" / "S"
    folder.mkdir(parents=True)
    (folder / "session.toml").write_bytes(b"\xff\xfe not toml \x00")
    planned, failed = plan.plan_from_root(root)
    assert planned == [] and len(failed) == 1 and "session.toml" in failed[0].error
    assert MANIFEST  # the fake cohort's template stays importable for the other tests


def test_a_copied_out_never_touches_the_original(cohort, tmp_path):
    import shutil

    root, folders, out = cohort
    run(root, out)
    before = _files(out)
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(folders[2].parent)  # a volunteer leaves: their report page is dropped
    (folders[1] / "t01_log.csv").write_text("CORRUPT\n")  # and one session fails
    run(root, copy)
    assert _files(out) == before


def test_a_session_failing_in_fes_analyze_loses_its_later_outputs_too(cohort):
    root, folders, out = cohort
    run(root, out)
    rrd = out / "rerun" / "V01" / "2019-05-03_right.rrd"
    assert rrd.is_file()
    mcap = out / "mcap" / "V01" / "2019-05-03_right.mcap"
    mcap.write_bytes(mcap.read_bytes() + b"BUG")  # analyze now fails on it
    report = runner.run(None, out, jobs=1, registry=FAKES, stages=("analyze",))
    assert [s.volunteer for s in report.failed] == ["V01"]
    assert not rrd.exists()  # made from the analysis that is gone
    assert (out / "rerun" / "V00" / "2019-05-03_right.rrd").is_file()

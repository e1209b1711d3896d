"""A folder under ROOT that cannot be listed is a failed entry, never a silently missing session.

``os.walk`` skips a folder it cannot list unless it is given ``onerror``; a session inside it
would vanish from the batch without a word. The permission error is injected through
``os.scandir`` (what ``os.walk`` lists with), because the suite may run as root, where
``chmod 000`` does not stop a listing.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from pipeline import run as runner
from pipeline.session import discover_sessions, scan_sessions

sys.path.insert(0, str(Path(__file__).parent))
from runner_fakes import FAKES, make_cohort


@pytest.fixture()
def locked(tmp_path, monkeypatch):
    """A three-session cohort whose V01 volunteer folder raises PermissionError when listed."""
    root = tmp_path / "root"
    folders = make_cohort(root, 3)
    blocked = (root / "V01").resolve()
    real = os.scandir

    def scandir(path="."):
        if Path(path).resolve() == blocked:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    return root, folders, blocked, tmp_path / "out"


def test_scan_lists_the_folder_it_could_not_read(locked):
    root, folders, blocked, _ = locked
    scan = scan_sessions(root)
    assert scan.folders == (folders[0].resolve(), folders[2].resolve())
    assert scan.unreadable == ((blocked, "Permission denied"),)
    assert discover_sessions(root) == list(scan.folders)


def test_run_reports_the_unreadable_folder_and_analyses_the_others(locked):
    root, _, blocked, out = locked
    report = runner.run(root, out, jobs=1, registry=FAKES)
    assert report.exit_code == 1
    (failed,) = report.failed
    assert failed.path == str(blocked)
    assert "cannot list this folder (Permission denied)" in failed.error
    assert "chmod" in failed.error  # the next step
    assert {s.volunteer for s in report.sessions if s.status == "ok"} == {"V00", "V02"}


def test_validate_reports_the_unreadable_folder(locked):
    root, _, blocked, _ = locked
    results = runner.validate(root, jobs=1)
    assert [(r.path, r.status) for r in results][0] == (str(blocked), "failed")
    assert "Permission denied" in results[0].error
    assert sorted(r.status for r in results[1:]) == ["ok", "ok"]

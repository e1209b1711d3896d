"""The audit hook of tests/conftest.py flags reads outside the repository and nothing else."""

from __future__ import annotations

import os
import tempfile

from tests.conftest import SOURCE_NOTES_FOLDER


def test_neighbour_of_the_repository_is_flagged(outside_reads, repo_dir):
    roots = outside_reads.roots
    if str(repo_dir.parent) not in (tempfile.gettempdir(), "/tmp", "/var/tmp"):
        # the work folder holding the clone is not allowed (a clone directly under /tmp has the
        # temporary folder as its parent, which the suite must be able to use)
        assert str(repo_dir.parent) not in roots
    shared = repo_dir.parent.joinpath(SOURCE_NOTES_FOLDER, "reference", "souza2019_tests.csv")
    before = set(outside_reads.paths)
    outside_reads("open", (str(shared), "r", 0))
    assert str(shared) in outside_reads.paths
    outside_reads.paths.clear()
    outside_reads.paths.update(before)


def test_repository_temp_and_installation_are_allowed(outside_reads, repo_dir, tmp_path):
    import numpy

    before = set(outside_reads.paths)
    for path in (repo_dir / "README.md", tmp_path / "x.csv", numpy.__file__, "/etc/hosts"):
        outside_reads("open", (os.fspath(path), "r", 0))
    outside_reads("os.listdir", (os.fspath(repo_dir / "tests"),))
    outside_reads("open", (3, "r", 0))  # a file descriptor is no path
    assert outside_reads.paths == before


def test_a_real_open_goes_through_the_hook(outside_reads, repo_dir):
    # the notes folder is a neighbour wherever the clone lies, even directly under /tmp
    target = repo_dir.parent / SOURCE_NOTES_FOLDER / "no-such-neighbour.txt"
    before = set(outside_reads.paths)
    try:
        open(target).close()
    except OSError:
        pass  # the hook fires before the file system answers
    assert str(target) in outside_reads.paths
    outside_reads.paths.clear()
    outside_reads.paths.update(before)

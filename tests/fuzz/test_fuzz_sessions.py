"""Standing fuzz test of ``fes validate`` and ``fes run`` on mutated session folders (issue 13).

Each case rewrites the tiny session (``conftest.write_tiny_session``) with one file mutated (the
manifest by value or by bytes, a log, the capture) and calls the runner's Python API as the CLI
does (``pipeline.run.validate`` / ``pipeline.run.run`` with one worker, so in this process). A
session may pass or fail, but a failure must be the project's own error: its text names a file
of the session and a line or a key, never ``TypeError: ... (at pipeline/x.py:N)``.
"""

from __future__ import annotations

import re
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

from pipeline.run import run, validate

from .conftest import MANIFEST, fuzz_settings, manifests, mutate, mutations, write_tiny_session

FILES = ("session.toml", "ol_log.csv", "ol_scope.csv", "t01_log.csv")
#: ``file:line: message``, ``file: key: message`` or ``file: N problems: ...``.
_LOCATED = re.compile(r"^(?P<file>[^:]+?)(?::\d+: |: [^ :][^:]*: |: \d+ problems: )")


def assert_located(error: str, folder: Path) -> None:
    """``error`` (a run.json / validate text) names a file of the session and a line or key."""
    m = _LOCATED.match(error)
    assert m is not None, error
    assert Path(m["file"]).resolve().is_relative_to(folder.parent.resolve()), error
    assert error.isprintable() and " (at pipeline/" not in error, error


@st.composite
def session_edits(draw) -> dict[str, bytes]:
    """New bytes for one or two files of the tiny session."""
    edits = {}
    for _ in range(draw(st.integers(1, 2))):
        name = draw(st.sampled_from(FILES))
        if name == "session.toml" and draw(st.booleans()):
            edits[name] = draw(manifests())
        else:
            edits[name] = draw(mutations)  # applied to the pristine bytes below
    return edits


def _rewrite(folder: Path, pristine: dict[str, bytes], edits: dict) -> None:
    for name, data in pristine.items():
        edit = edits.get(name)
        if isinstance(edit, list):
            data = mutate(data, edit)
        elif isinstance(edit, bytes):
            data = edit
        (folder / name).write_bytes(data)


def _pristine(folder: Path) -> dict[str, bytes]:
    write_tiny_session(folder)
    return {name: (folder / name).read_bytes() for name in FILES}


@fuzz_settings(300)
@given(edits=session_edits())
def test_fuzz_validate(tmp_path_factory, edits):
    folder = tmp_path_factory.getbasetemp() / "fuzz_validate" / "F01" / "2020-03-02_left"
    pristine = _PRISTINE.setdefault("validate", _pristine(folder))
    _rewrite(folder, pristine, edits)
    (result,) = validate(folder.parent.parent, jobs=1)
    assert result.status in ("ok", "failed")
    if result.status == "failed":
        assert_located(result.error, folder)


@fuzz_settings(12)
@given(edits=session_edits())
def test_fuzz_run(tmp_path_factory, edits):
    """The session stages and the tables (the report reads only the typed analysis documents
    these produce; it is left out to keep the case count up within the time budget)."""
    base = tmp_path_factory.getbasetemp() / "fuzz_run"
    folder = base / "root" / "F01" / "2020-03-02_left"
    pristine = _PRISTINE.setdefault("run", _pristine(folder))
    _rewrite(folder, pristine, edits)
    report = run(base / "root", base / "out", jobs=1,
                 stages=("ingest", "analyze", "rerun", "tables"))
    for session in report.sessions:
        assert session.status in ("ok", "failed", "skipped"), session
        if session.status == "failed":
            assert_located(session.error, folder)
    assert (base / "out" / "run.json").is_file()


_PRISTINE: dict[str, dict[str, bytes]] = {}


def test_pristine_tiny_session_passes(tiny_session):
    """The fuzz starts from a session that validates and runs (else every case just fails)."""
    assert MANIFEST in (tiny_session / "session.toml").read_text(encoding="utf-8")
    (result,) = validate(tiny_session, jobs=1)
    assert result.status == "ok", result.error


# ----------------------------------------------------------------------------- found by the fuzz
def test_a_control_character_in_a_capture_channel_is_quoted(tmp_path):
    """A capture header 'C1\\x1a in V' names a channel the manifest's 'C1' is not: the message
    quotes both (it printed the control character raw)."""
    folder = write_tiny_session(tmp_path / "F01" / "s")
    scope = folder / "ol_scope.csv"
    scope.write_bytes(scope.read_bytes().replace(b"C1 in V", b"C1\x1a in V", 1))
    (result,) = validate(folder, jobs=1)
    assert result.status == "failed"
    assert_located(result.error, folder)
    assert "(it has 'C1\\x1a')" in result.error

"""Fixtures shared by every test package."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# CI clones the repository next to a copy of shared/, exactly as the work tree is laid out here.
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.fail(f"expected the shared/ folder beside the repository at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def example_dir() -> Path:
    """The committed example cohort (``datasets/example``)."""
    return REPO / "datasets" / "example"


@pytest.fixture(scope="session")
def example_analyzed(example_dir, tmp_path_factory):
    """The example cohort through the real ingest and analyze stages, once per test run.

    Returns ``(out_dir, [(Session, analysis_doc), ...])`` with the MCAPs under
    ``out_dir/mcap/<volunteer>/<session>.mcap``; the documents went through the runner's JSON
    writer, as the files on disk would.
    """
    import json

    from pipeline.analyze import analyze_session
    from pipeline.ingest import ingest_session
    from pipeline.runner import dump_json
    from pipeline.session import discover_sessions, read_manifest
    from pipeline.store import read_session

    folders = discover_sessions(example_dir) if example_dir.is_dir() else []
    if not folders:
        pytest.fail(f"the committed example cohort is missing at {example_dir} (make example)")
    out = tmp_path_factory.mktemp("example-out")
    made = []
    for folder in folders:
        manifest = read_manifest(folder)
        path = out / "mcap" / manifest.volunteer / f"{manifest.name}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        ingest_session(manifest, path)
        session = read_session(path)
        made.append((session, json.loads(dump_json(analyze_session(session)))))
    return out, made

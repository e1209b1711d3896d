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

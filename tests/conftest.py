"""Fixtures shared by every test package."""

from __future__ import annotations

import os
import site
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# Real files the tests read (captures, source tables), with their provenance in tests/data/README.md.
TEST_DATA = REPO / "tests" / "data"


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO


@pytest.fixture(scope="session")
def test_data_dir() -> Path:
    """``tests/data``: committed real inputs (see its README for where each file comes from)."""
    return TEST_DATA


@pytest.fixture(scope="session")
def example_dir() -> Path:
    """The committed example cohort (``datasets/example``)."""
    return REPO / "datasets" / "example"


@pytest.fixture(scope="session")
def bench_accuracy():
    """``tests/benchmarks/bench_accuracy.py`` as a module: its comparison and its classifiers."""
    import importlib.util

    if "bench_accuracy" in sys.modules:
        return sys.modules["bench_accuracy"]
    path = REPO / "tests" / "benchmarks" / "bench_accuracy.py"
    spec = importlib.util.spec_from_file_location("bench_accuracy", path)
    module = importlib.util.module_from_spec(spec)
    # Registered before executing: its dataclasses resolve their module through sys.modules.
    sys.modules["bench_accuracy"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture()
def small_example(example_dir, tmp_path) -> Path:
    """A cohort of one example session with its open-loop and first closed-loop trial.

    For tests of what a run does with a session (kills, parameters) rather than of the numbers of
    every trial: a cold run of it costs a fraction of the whole example's.
    """
    import re
    import shutil

    root = tmp_path / "small-root"
    source = example_dir / "V01" / "2019-05-03_right"
    target = root / "V01" / source.name
    shutil.copytree(source, target)
    shutil.copy(example_dir / "V01" / "volunteer.toml", root / "V01" / "volunteer.toml")
    toml = target / "session.toml"
    blocks = re.split(r"(?m)^(?=\[\[trials\]\])", toml.read_text(encoding="utf-8"))
    toml.write_text("".join(blocks[:3]), encoding="utf-8")  # header, open loop, first closed
    return root


@pytest.fixture(scope="session")
def example_analyzed(example_dir, tmp_path_factory):
    """The example cohort through the real ingest and analyze stages, once per test run.

    Returns ``(out_dir, [(Session, analysis_doc), ...])`` with the MCAPs under
    ``out_dir/mcap/<volunteer>/<session>.mcap``; the documents went through the runner's JSON
    writer, as the files on disk would.
    """
    import json

    from pipeline._io import dump_json
    from pipeline.analyze import analyze_session
    from pipeline.ingest import ingest_session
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


# ---------------------------------------------------------------------------------------------
# The suite is self-contained (issue 12): a user's clone has nothing beside it, so a test that
# reads a sibling folder of notes or any other neighbour passes here and fails there. An audit hook (PEP 578)
# sees every ``open``/``os.listdir``/``os.scandir`` of the test process; a path is allowed in the
# repository, a temporary folder, the Python installation (prefixes and ``sys.path``), the
# operating system's folders and the user's cache/config folders (matplotlib, npm, fontconfig).
# Anything else fails the run at the end. Subprocesses are not watched (the CLI tests run the same
# code in-process elsewhere). The hook stays for the whole process: audit hooks cannot be removed.
EVENTS = frozenset({"open", "os.listdir", "os.scandir"})
_SYSTEM = ("/usr", "/lib", "/lib64", "/bin", "/sbin", "/etc", "/proc", "/sys", "/dev", "/run",
           "/var/lib", "/var/cache", "/opt", "/snap")
_USER = (".cache", ".config", ".local", ".npm", ".matplotlib", ".fontconfig", ".pyenv")


def allowed_roots(repo: Path) -> tuple[str, ...]:
    """The folders whose files the suite may read (absolute, without trailing separators)."""
    home = Path.home()
    roots = {str(repo), tempfile.gettempdir(), "/tmp", "/var/tmp", *_SYSTEM,
             sys.prefix, sys.base_prefix, sys.exec_prefix, *site.getsitepackages(),
             *(str(home / d) for d in _USER)}
    roots.update(p for p in sys.path if p and os.path.isabs(p) and not _is_parent_of(p, repo))
    return tuple(sorted(os.path.abspath(r) for r in roots))


def _is_parent_of(path: str, repo: Path) -> bool:
    # a sys.path entry that contains the repository (e.g. the work folder) must not allow its
    # neighbours
    folder = os.path.abspath(path)
    return folder != str(repo) and str(repo).startswith(folder.rstrip(os.sep) + os.sep)


#: The folder of source notes that sits beside the development checkout (never beside a user's).
SOURCE_NOTES_FOLDER = "shared"


def _under(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def is_outside(path: str, roots: tuple[str, ...], repo: Path = REPO) -> bool:
    """True when ``path`` (made absolute against the working folder) may not be read.

    A neighbour of the repository (anything beside it in its parent folder, such as the
    notes folder) is outside even when that parent lies in an allowed root (a clone under
    ``/tmp``); when the parent is the temporary folder itself, only the notes folder is known to
    be a neighbour. Otherwise a path is outside when it is under none of ``roots``.
    """
    full = os.path.abspath(path)
    if _under(full, str(repo)):
        return False
    parent = str(repo.parent)
    if _under(full, parent):
        if parent not in (tempfile.gettempdir(), "/tmp", "/var/tmp"):
            return True
        if _under(full, os.path.join(parent, SOURCE_NOTES_FOLDER)):
            return True
    return not any(_under(full, r) for r in roots)


class OutsideReads:
    """Records the paths outside the allowed roots that the process opens or lists."""

    def __init__(self, repo: Path):
        self.roots = allowed_roots(repo)
        self.paths: set[str] = set()

    def __call__(self, event: str, args: tuple) -> None:
        if event not in EVENTS or not args:
            return
        path = args[0]
        if isinstance(path, bytes):
            path = os.fsdecode(path)
        if isinstance(path, (str, os.PathLike)):
            path = os.fspath(path)
            if path and is_outside(path, self.roots):
                self.paths.add(os.path.abspath(path))


OUTSIDE_READS = OutsideReads(REPO)
sys.addaudithook(OUTSIDE_READS)


@pytest.fixture(scope="session")
def outside_reads() -> OutsideReads:
    """The hook recording reads outside the repository (for the test that proves it works)."""
    return OUTSIDE_READS


#: The test files that take longest (tens of seconds each on 2 cores: cohort simulations, pipeline
#: runs, kill tests), longest first. They run first, so that under pytest-xdist (``make test``,
#: with ``--no-loadscope-reorder``, which keeps this order) the last files a worker is given are
#: short ones and neither worker waits long for the other at the end. Order only: a file not
#: listed runs in its collection place after these.
SLOW_FIRST = ("runner/test_end_to_end.py", "runner/test_kill.py", "report/test_browser.py",
              "simulate/test_cohorts.py", "test_analyze.py", "test_cli.py", "report/test_html.py",
              "test_accuracy_small.py", "fuzz/test_fuzz_inputs.py", "test_elbow.py",
              "identify/test_accuracy_seeds.py", "fuzz/test_fuzz_sessions.py", "test_quickstart.py")


#: Files whose tests share one pytest-xdist worker, one after the other: the two kill tests draw
#: their kill points over a reference run's duration, which a neighbour's process pools or Dask
#: cluster would stretch while that reference runs.
SAME_WORKER = {"runner/test_end_to_end.py": "kill-tests", "runner/test_kill.py": "kill-tests"}


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): tests that pytest-xdist runs on one "
                                       "worker (make test: every file is one group)")


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items):
    rank = {REPO / "tests" / name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(Path(item.path), len(SLOW_FIRST)))  # stable: in-file order
    # --dist loadgroup: a file is one unit of work (its module fixtures are built once), or
    # shares one with the files of SAME_WORKER
    for item in items:
        name = Path(item.path).relative_to(REPO / "tests").as_posix()
        item.add_marker(pytest.mark.xdist_group(SAME_WORKER.get(name, name)))


# Under pytest-xdist (``make test`` runs ``-n 2``) every worker is its own process with its own
# hook: a worker hands its paths to the controller (``workeroutput``), which fails the run.
_WORKER_READS: set[str] = set()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):  # noqa: ARG001  (pytest-xdist's hook signature)
    _WORKER_READS.update(getattr(node, "workeroutput", {}).get("outside_reads", ()))


def pytest_sessionfinish(session, exitstatus):  # noqa: ARG001  (pytest's hook signature)
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker: the controller reports
        workeroutput["outside_reads"] = sorted(OUTSIDE_READS.paths)
        return
    paths = OUTSIDE_READS.paths | _WORKER_READS
    if paths:
        listed = "\n  ".join(sorted(paths)[:20])
        print(f"\nthe suite read {len(paths)} path(s) outside the repository "
              f"(copy what a test needs into tests/data with its provenance):\n  {listed}")
        session.exitstatus = 1

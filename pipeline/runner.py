"""Batch orchestration of ``fes run``: stages, caching, failure isolation, executors.

The runner is the only code that walks ``ROOT`` and ``OUT/``, chooses paths, writes outputs and
starts processes (STYLE.md section 4). Each stage is declared like an MNE-BIDS-Pipeline step
(STYLE.md section 2.5) as a :class:`Stage`: a function listing its input files, a worker, the
files it writes and a ``stage_config(config)`` that copies only the settings it reads.

Per session (in worker processes): ``ingest`` (session folder -> MCAP), ``analyze``
(MCAP -> analysis.json), ``rerun`` (MCAP + analysis.json -> .rrd). Per cohort (in this
process, after every session): ``tables`` (analysis.json files -> trials.csv, trials.parquet,
correlations.csv) and ``report`` (analysis.json files -> HTML; the per-volunteer pages are
rendered on the run's workers, :class:`pipeline._executors.Executor`).

Caching (:mod:`pipeline._cache`): a stage is skipped when the SHA-256 of its input files, its
config slice and the package version match its record under ``OUT/.cache/`` and its outputs still
hash to what was written. Failures are caught per session and stored in ``OUT/run.json``; every
output goes through a temporary name and ``os.replace``, so a killed run never leaves a partial file
under a final name.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import math
import os
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

from pipeline import __version__
from pipeline._cache import (
    StageMemory,
    atomic_write_text,
    commit,
    is_temp_name,
    sha256_file,
    sha256_json,
    temp_path,
)
from pipeline._executors import Executor, default_jobs
from pipeline.errors import FormatError, ManifestError

logger = logging.getLogger("pipeline.runner")

SESSION_STAGES = ("ingest", "analyze", "rerun")
COHORT_STAGES = ("tables", "report")
ALL_STAGES = SESSION_STAGES + COHORT_STAGES
EXECUTORS = ("local", "dask")

_PACKAGE_DIR = Path(__file__).resolve().parent


class UsageError(Exception):
    """A problem with the command line or ``ROOT``/``OUT`` (``fes`` exits with status 2)."""


class CachedFailure(Exception):
    """A stage failed before on the same inputs; ``str()`` is the stored error text."""


class StageUnavailable(RuntimeError):
    """A stage's implementation cannot be imported (not written or not installed)."""


def _stage_function(stage: str, module: str, name: str) -> Callable:
    """Import ``module.name`` for ``stage`` when it runs; the error says what is missing."""
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise StageUnavailable(
            f"stage {stage!r} needs {module}.{name}, which cannot be imported ({exc})"
        ) from exc


# --------------------------------------------------------------------------------------------
# Contexts: what a stage knows about the unit of work it is given.


@dataclass(frozen=True)
class SessionContext:
    """One session: where its inputs are and where its outputs go.

    Attributes
    ----------
    out : Path
        The output root ``OUT``.
    volunteer, session : str
        Output names: ``OUT/<kind>/<volunteer>/<session>.<ext>``.
    path : Path
        The session folder, or the MCAP file when the run starts from ``OUT`` (``fes analyze``).
    manifest : SessionManifest or None
        The parsed ``session.toml`` (None when starting from an MCAP).
    memo : dict
        Objects shared between the stages of this session within one task (the decoded MCAP),
        so that analyze and rerun do not read the same file twice.
    """

    out: Path
    volunteer: str
    session: str
    path: Path
    manifest: object | None = None
    memo: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def label(self) -> str:
        return f"{self.volunteer}/{self.session}"

    def output(self, kind: str, suffix: str) -> Path:
        return self.out / kind / self.volunteer / f"{self.session}{suffix}"

    def record_path(self, stage: str) -> Path:
        return self.out / ".cache" / "sessions" / self.volunteer / self.session / f"{stage}.json"

    def load_session(self, mcap_path: Path):
        """Read the session MCAP once per task (:func:`pipeline.store.read_session`)."""
        key = ("session", str(mcap_path), sha256_file(mcap_path))
        if key not in self.memo:
            read_session = _stage_function("analyze", "pipeline.store", "read_session")
            self.memo[key] = read_session(mcap_path)
        return self.memo[key]


@dataclass(frozen=True)
class CohortContext:
    """The cohort: every session whose analysis.json the cohort stages read.

    Attributes
    ----------
    out : Path
        The output root ``OUT``.
    sessions : tuple of (str, str)
        ``(volunteer, session)`` pairs, sorted.
    memo : dict
        Decoded analysis documents shared by the cohort stages.
    executor : Executor or None
        The run's workers, for cohort stages that fan out (one report page per volunteer);
        None runs everything in this process.
    """

    out: Path
    sessions: tuple[tuple[str, str], ...]
    memo: dict = field(default_factory=dict, compare=False, repr=False)
    executor: Executor | None = field(default=None, compare=False, repr=False)

    def map(self, fn: Callable, tasks: list) -> list:
        """``[fn(task) for task in tasks]`` on the run's workers; re-raises a task's error."""
        executor = self.executor if self.executor is not None else Executor("local", jobs=1)
        results: list = [None] * len(tasks)
        for i, outcome in executor.map(fn, tasks):
            if isinstance(outcome, BaseException):
                raise outcome
            results[i] = outcome
        return results

    label = "cohort"

    @property
    def volunteers(self) -> list[str]:
        return sorted({v for v, _ in self.sessions})

    def record_path(self, stage: str) -> Path:
        return self.out / ".cache" / "cohort" / f"{stage}.json"

    @property
    def summary_path(self) -> Path:
        """Session statuses without timings (deterministic): an input of the report stage."""
        return self.out / ".cache" / "cohort" / "sessions.json"

    def analysis_inputs(self) -> dict[str, Path]:
        return {
            f"analysis:{v}/{s}": self.out / "analysis" / v / f"{s}.json" for v, s in self.sessions
        }

    def load_docs(self, in_files: dict) -> list[dict]:
        """Pop every ``analysis:*`` input and return the documents in (volunteer, session) order."""
        names = sorted(name for name in in_files if name.startswith("analysis:"))
        docs = []
        for name in names:
            path = in_files.pop(name)
            key = ("doc", str(path), sha256_file(path))
            if key not in self.memo:
                self.memo[key] = _read_json(path)
            docs.append(self.memo[key])
        return docs


# --------------------------------------------------------------------------------------------
# Stages.


@dataclass(frozen=True)
class Stage:
    """One pipeline step, declared the MNE-BIDS-Pipeline way (STYLE.md section 2.5).

    Attributes
    ----------
    name : str
        Stage name (``ingest``, ``analyze``...); also the key of its timing in ``run.json``.
    scope : str
        ``"session"`` (runs once per session, in a worker) or ``"cohort"`` (once per run).
    inputs : callable(ctx) -> dict of str to Path
        The files the worker reads, by name. Their bytes enter the cache key.
    outputs : callable(ctx) -> dict of str to Path
        The files the worker writes (final names), by name.
    worker : callable
        ``worker(*, ctx, in_files, out_files, config)``. It pops every entry of ``in_files`` it
        reads (the runner checks that none is left, so declared inputs cannot drift from what the
        worker reads) and writes every path of ``out_files``, which are temporary names the
        runner renames afterwards.
    stage_config : callable(config) -> dict
        The slice of the run config this stage reads (JSON-serialisable; enters the cache key).
        Called once per run, in the submitting process.
    output_dir : callable(ctx) -> Path, optional
        For stages whose file names depend on the data (one report per volunteer): the worker
        may also write ``out_files[name]`` for any new ``name``, created in this folder. Those
        outputs are a function of the inputs, so the cache record lists them and a hit verifies
        the recorded ones.
    """

    name: str
    scope: str
    inputs: Callable
    outputs: Callable
    worker: Callable
    stage_config: Callable
    output_dir: Callable | None = None

    def __post_init__(self):
        if self.scope not in ("session", "cohort"):
            raise ValueError(f"Stage.scope must be 'session' or 'cohort', got {self.scope!r}")


def _no_config(config: dict) -> dict:
    return {}


# ingest ------------------------------------------------------------------------------------


def _ingest_inputs(ctx: SessionContext) -> dict[str, Path]:
    manifest = ctx.manifest
    if manifest is None:
        raise StageUnavailable(f"{ctx.path}: ingest needs a session folder (session.toml)")
    folder = Path(manifest.folder)
    files = {"session.toml": Path(manifest.path)}
    volunteer_toml = folder.parent / "volunteer.toml"
    if volunteer_toml.is_file():
        files["../volunteer.toml"] = volunteer_toml
    for trial in manifest.trials:
        for path in (trial.log, trial.scope.file if trial.scope is not None else None):
            if path is not None:
                files[Path(os.path.relpath(path, folder)).as_posix()] = Path(path)
    return files


def _ingest_outputs(ctx: SessionContext) -> dict[str, Path]:
    return {"mcap": ctx.output("mcap", ".mcap")}


def _ingest_worker(*, ctx, in_files, out_files, config):
    ingest_session = _stage_function("ingest", "pipeline.ingest", "ingest_session")
    # ingest_session reads every file the manifest names, which are exactly the declared inputs.
    in_files.clear()
    ingest_session(ctx.manifest, out_files["mcap"])


# analyze -----------------------------------------------------------------------------------


def _analyze_config(config: dict) -> dict:
    resolve_params = _stage_function("analyze", "pipeline.params", "resolve_params")
    return {"params": resolve_params(config.get("analyze"))}


def _analyze_inputs(ctx: SessionContext) -> dict[str, Path]:
    return {"mcap": ctx.output("mcap", ".mcap")}


def _analyze_outputs(ctx: SessionContext) -> dict[str, Path]:
    return {"analysis": ctx.output("analysis", ".json")}


def _analyze_worker(*, ctx, in_files, out_files, config):
    analyze_session = _stage_function("analyze", "pipeline.analyze", "analyze_session")
    session = ctx.load_session(in_files.pop("mcap"))
    doc = analyze_session(session, params=config["params"])
    out_files["analysis"].write_text(dump_json(doc), encoding="utf-8")


# rerun -------------------------------------------------------------------------------------


def _rerun_inputs(ctx: SessionContext) -> dict[str, Path]:
    return {"mcap": ctx.output("mcap", ".mcap"), "analysis": ctx.output("analysis", ".json")}


def _rerun_outputs(ctx: SessionContext) -> dict[str, Path]:
    return {"rrd": ctx.output("rerun", ".rrd")}


def _rerun_worker(*, ctx, in_files, out_files, config):
    write = _stage_function("rerun", "pipeline.viz.rerun", "write_session_recording")
    session = ctx.load_session(in_files.pop("mcap"))
    doc = _read_json(in_files.pop("analysis"))
    write(session, doc, out_files["rrd"])


# tables ------------------------------------------------------------------------------------


def _tables_outputs(ctx: CohortContext) -> dict[str, Path]:
    tables = ctx.out / "tables"
    return {
        "trials_csv": tables / "trials.csv",
        "trials_parquet": tables / "trials.parquet",
        "correlations_csv": tables / "correlations.csv",
    }


def _cohort_tables(ctx: CohortContext, docs: list[dict]):
    """``(trials_df, corr_df)`` of ``docs``, computed once per run for tables and report."""
    key = ("tables", tuple(id(d) for d in docs))
    if key not in ctx.memo:
        trials_table = _stage_function("tables", "pipeline.report.tables", "trials_table")
        correlation_table = _stage_function("tables", "pipeline.report.tables", "correlation_table")
        ctx.memo[key] = (trials_table(docs), correlation_table(docs))
    return ctx.memo[key]


def _tables_worker(*, ctx, in_files, out_files, config):
    trials, correlations = _cohort_tables(ctx, ctx.load_docs(in_files))
    write_csv = _stage_function("tables", "pipeline.report.tables", "write_csv")
    write_csv(trials, out_files["trials_csv"])
    trials.to_parquet(out_files["trials_parquet"], index=False)
    write_csv(correlations, out_files["correlations_csv"])


# report ------------------------------------------------------------------------------------


def _report_inputs(ctx: CohortContext) -> dict[str, Path]:
    # The index lists failed sessions and the reports print input hashes: both come from the
    # session summary, which the runner writes before the cohort stages (see _write_summary).
    return {**ctx.analysis_inputs(), "sessions": ctx.summary_path}


def _report_outputs(ctx: CohortContext) -> dict[str, Path]:
    # Volunteer pages are named by pipeline.report.html.volunteer_filename: dynamic outputs.
    return {name: ctx.out / "reports" / name for name in ("index.html", "cohort.html")}


def _report_dir(ctx: CohortContext) -> Path:
    return ctx.out / "reports"


def _volunteer_page(task: tuple[str, list[dict], dict]) -> tuple[str, str]:
    """``(file name, HTML)`` of one volunteer's report (a task for the run's workers)."""
    volunteer, docs, context = task
    html = "pipeline.report.html"
    tables = "pipeline.report.tables"
    # The page reads only this volunteer's rows and within-session pairs, so its own tables are
    # enough (and much smaller to ship to a worker than the cohort's).
    page = _stage_function("report", html, "render_volunteer_report")(
        volunteer, docs, trials_df=_stage_function("report", tables, "trials_table")(docs),
        corr_df=_stage_function("report", tables, "correlation_table")(docs), context=context)
    return _stage_function("report", html, "volunteer_filename")(volunteer), page


def _report_worker(*, ctx, in_files, out_files, config):
    # pipeline.report.build_reports renders the same pages one after the other; the volunteer
    # pages are independent, so they go to the run's workers while this process renders the
    # cohort page.
    html = "pipeline.report.html"
    summary = _read_json(in_files.pop("sessions"))
    docs = ctx.load_docs(in_files)
    trials, correlations = _cohort_tables(ctx, docs)
    context = {"input_hashes": {f"{s['volunteer']}/{s['session']}": s["input_hash"]
                                for s in summary["sessions"]}}
    volunteers = list(dict.fromkeys(str(d.get("volunteer")) for d in docs))
    tasks = [(v, [d for d in docs if d.get("volunteer") == v], context) for v in volunteers]
    executor = ctx.executor if ctx.executor is not None else Executor("local", jobs=1)
    pending = executor.map(_volunteer_page, tasks)  # submitted now, collected below
    pages = {
        "index.html": _stage_function("report", html, "render_index")(
            volunteers, run_doc=summary, context=context),
        "cohort.html": _stage_function("report", html, "render_cohort_report")(
            docs, trials_df=trials, corr_df=correlations, run_doc=summary, context=context),
    }
    for _, outcome in pending:
        if isinstance(outcome, BaseException):
            raise outcome
        name, text = outcome
        pages[name] = text
    for name, text in pages.items():
        out_files[name].write_text(text, encoding="utf-8")


STAGES: dict[str, Stage] = {
    "ingest": Stage(
        "ingest", "session", _ingest_inputs, _ingest_outputs, _ingest_worker, _no_config
    ),
    "analyze": Stage(
        "analyze", "session", _analyze_inputs, _analyze_outputs, _analyze_worker, _analyze_config
    ),
    "rerun": Stage("rerun", "session", _rerun_inputs, _rerun_outputs, _rerun_worker, _no_config),
    "tables": Stage(
        "tables", "cohort", CohortContext.analysis_inputs, _tables_outputs, _tables_worker,
        _no_config,
    ),
    "report": Stage("report", "cohort", _report_inputs, _report_outputs, _report_worker, _no_config,
                    output_dir=_report_dir),
}
"""The default stage registry, in execution order."""


# --------------------------------------------------------------------------------------------
# JSON helpers.


def to_jsonable(obj):
    """Plain JSON types: numpy scalars/arrays to Python, NaN/inf to null (JSON has neither)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str | bool | int):
        return obj
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return to_jsonable(obj.tolist())
    if isinstance(obj, Path):
        return obj.as_posix()
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON: {obj!r}")


def dump_json(doc) -> str:
    """Deterministic JSON text: sorted keys, shortest round-trip floats, one trailing newline."""
    return json.dumps(to_jsonable(doc), sort_keys=True, indent=1, ensure_ascii=False,
                      allow_nan=False) + "\n"


def _read_json(path: Path):
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


# --------------------------------------------------------------------------------------------
# Running one stage.


@dataclass(frozen=True)
class StageLogEntry:
    """What happened to one stage of one session (or of the cohort) in this run."""

    stage: str
    action: str  # "ran" | "skipped" | "failed" | "pending"
    reason: str
    seconds: float

    def to_dict(self) -> dict:
        return {"stage": self.stage, "action": self.action, "reason": self.reason,
                "seconds": round(self.seconds, 3)}


class _TempOutputs(dict):
    """``name -> temporary path``; with an output folder, new names are accepted on first use."""

    def __init__(self, declared: dict[str, Path], folder: Path | None):
        super().__init__({name: temp_path(p) for name, p in declared.items()})
        self.finals = dict(declared)
        self.folder = folder

    def __missing__(self, name: str) -> Path:
        if self.folder is None or Path(name).name != name or is_temp_name(name):
            raise KeyError(f"{name!r} is not a declared output")
        self.finals[name] = self.folder / name
        self[name] = temp_path(self.finals[name])
        return self[name]


def _run_stage(stage: Stage, ctx, config_slice: dict, *, force: bool, dry: bool
               ) -> StageLogEntry:
    """Check the cache of one stage and run its worker when needed.

    With ``dry=True`` nothing runs: a needed run is returned as action ``"pending"``.
    """
    if isinstance(config_slice, Exception):  # stage_config failed (see _config_slices)
        raise config_slice
    t0 = time.perf_counter()
    in_files = stage.inputs(ctx)
    out_files = stage.outputs(ctx)
    folder = stage.output_dir(ctx) if stage.output_dir is not None else None
    memory = StageMemory(ctx.record_path(stage.name), stage=stage.name, version=__version__)
    decision = memory.check(in_files, config_slice, out_files, force=force,
                            dynamic_dir=folder)
    if decision.error is not None:
        raise CachedFailure(decision.error)
    if not decision.run:
        return StageLogEntry(stage.name, "skipped", decision.reason, time.perf_counter() - t0)
    if dry:
        return StageLogEntry(stage.name, "pending", decision.reason, time.perf_counter() - t0)
    tmp_files = _TempOutputs(out_files, folder)
    try:
        for directory in {p.parent for p in tmp_files.values()} | ({folder} - {None}):
            directory.mkdir(parents=True, exist_ok=True)
        unread = dict(in_files)
        try:
            stage.worker(ctx=ctx, in_files=unread, out_files=tmp_files, config=config_slice)
        except (FormatError, ManifestError) as exc:
            # A bad input file fails identically on the same bytes: remember it, so that an
            # unchanged re-run does not parse it again. Other errors (bugs, missing stages,
            # resources) are retried on every run.
            memory.save_failure(decision, config_slice, str(exc))
            raise
        if unread:
            raise RuntimeError(
                f"stage {stage.name!r} declares inputs its worker did not read: {sorted(unread)}"
            )
        unwritten = sorted(name for name, p in tmp_files.items() if not p.is_file())
        if unwritten:
            raise RuntimeError(f"stage {stage.name!r} did not write its output(s) {unwritten}")
        for name, p in tmp_files.items():
            commit(p, tmp_files.finals[name])
    finally:
        for p in tmp_files.values():
            p.unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    memory.save(decision, config_slice, tmp_files.finals, seconds=seconds)
    return StageLogEntry(stage.name, "ran", decision.reason, seconds)


def _discard_outputs(stage: Stage, ctx, *, forget: bool = True) -> None:
    """Remove a stage's outputs (and record): after a failure they no longer match the inputs."""
    with contextlib.suppress(Exception):  # outputs() may itself need what just failed
        for path in stage.outputs(ctx).values():
            Path(path).unlink(missing_ok=True)
    if forget:
        StageMemory(ctx.record_path(stage.name), stage=stage.name, version=__version__).forget()


def describe_error(exc: BaseException) -> tuple[str, list[str]]:
    """The ``run.json`` text of an error and the project frames of its traceback.

    ``FormatError`` and ``ManifestError`` are stored verbatim (``file:line: message`` /
    ``file: key: message``); anything else as ``Type: message (at pipeline/x.py:N in f)`` with the
    innermost frame inside this package.
    """
    frames = [
        f for f in traceback.extract_tb(exc.__traceback__)
        if Path(f.filename).resolve().is_relative_to(_PACKAGE_DIR)
    ]
    lines = [
        f"{Path(f.filename).resolve().relative_to(_PACKAGE_DIR.parent).as_posix()}:{f.lineno} "
        f"in {f.name}: {f.line}"
        for f in frames
    ]
    if isinstance(exc, FormatError | ManifestError | CachedFailure):
        return str(exc), lines
    text = f"{type(exc).__name__}: {exc}"
    # The runner's own frames say nothing about the cause: prefer the deepest frame outside it.
    own = {_PACKAGE_DIR / f"{m}.py" for m in ("runner", "_cache", "_executors")}
    inner = [f for f in frames if Path(f.filename).resolve() not in own] or frames
    if inner:
        f = inner[-1]
        where = Path(f.filename).resolve().relative_to(_PACKAGE_DIR.parent).as_posix()
        text += f" (at {where}:{f.lineno} in {f.name})"
    return text, lines


# --------------------------------------------------------------------------------------------
# One session, start to finish (runs in a worker process; never raises).


@dataclass(frozen=True)
class SessionTask:
    """Everything a worker needs to process one session (picklable).

    Attributes
    ----------
    out : Path
        The output root.
    volunteer, session : str
        Output names.
    path : Path
        Session folder, or MCAP file when starting from ``OUT``.
    manifest : SessionManifest or None
        Parsed manifest (None when starting from an MCAP).
    stages : tuple of str
        Session stages to run, in order.
    slices : dict of str to dict
        Each stage's config slice (``Stage.stage_config`` of the run config).
    force : bool
        Ignore the cache.
    registry : mapping of str to Stage, or None
        Stage implementations; None means :data:`STAGES` (resolved in the worker).
    dry : bool
        Only check the cache (used by the parent to avoid starting workers for nothing).
    """

    out: Path
    volunteer: str
    session: str
    path: Path
    manifest: object | None
    stages: tuple[str, ...]
    slices: dict
    force: bool = False
    registry: Mapping[str, Stage] | None = None
    dry: bool = False


@dataclass
class SessionResult:
    """One ``run.json`` session entry (DESIGN.md section 5, plus ``log``, ``warnings``...)."""

    volunteer: str
    session: str
    path: str
    status: str  # ok | failed | skipped
    error: str | None = None
    stages: dict[str, float] = field(default_factory=dict)
    input_hash: str | None = None
    log: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    traceback: list[str] | None = None
    pending: bool = False  # dry check only: some stage needs to run

    def to_dict(self) -> dict:
        doc = {
            "volunteer": self.volunteer, "session": self.session, "path": self.path,
            "status": self.status, "error": self.error,
            "stages": {k: round(v, 3) for k, v in self.stages.items()},
            "input_hash": self.input_hash, "log": self.log, "warnings": self.warnings,
        }
        if self.traceback:
            doc["traceback"] = self.traceback
        return doc


def process_session(task: SessionTask) -> SessionResult:
    """Run (or, with ``task.dry``, only check) every requested stage of one session.

    Errors are caught: the session is marked failed with :func:`describe_error`'s text, the
    stages after the failing one do not run, and the outputs of the failing and later stages are
    removed (they would no longer describe the inputs). Warnings raised meanwhile are recorded.
    """
    registry = task.registry if task.registry is not None else STAGES
    ctx = SessionContext(task.out, task.volunteer, task.session, Path(task.path), task.manifest)
    result = SessionResult(task.volunteer, task.session, str(task.path), status="skipped")
    if task.stages:
        with contextlib.suppress(Exception):  # missing inputs are reported by the stage itself
            result.input_hash = sha256_json(_first_inputs(registry[task.stages[0]], ctx))
    with warnings.catch_warnings(record=True) as caught, _collect_log(result):
        warnings.simplefilter("always")
        for i, name in enumerate(task.stages):
            stage = registry[name]
            t0 = time.perf_counter()
            try:
                entry = _run_stage(stage, ctx, task.slices[name], force=task.force,
                                   dry=task.dry)
            except Exception as exc:
                result.stages[name] = time.perf_counter() - t0
                cached = isinstance(exc, CachedFailure)
                if task.dry and not cached:  # let the worker hit the error for real
                    result.pending = True
                    break
                result.status = "failed"
                result.error, frames = describe_error(exc)
                result.traceback = None if cached else frames
                result.log.append(StageLogEntry(
                    name, "skipped" if cached else "failed",
                    "failed before on the same inputs, config and version" if cached
                    else result.error, result.stages[name]).to_dict())
                for later in task.stages[i:]:
                    # a data error's record stays: it is what lets the next run skip the parse
                    keep = later == name and isinstance(exc, CachedFailure | FormatError
                                                        | ManifestError)
                    _discard_outputs(registry[later], ctx, forget=not keep)
                break
            result.stages[name] = entry.seconds
            result.log.append(entry.to_dict())
            if entry.action == "pending":
                result.pending = True
                break
            if entry.action == "ran":
                result.status = "ok"
    result.warnings += [f"{w.category.__name__}: {w.message}" for w in caught]
    return result


class _ListHandler(logging.Handler):
    def __init__(self, sink: list[str]):
        super().__init__(logging.WARNING)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink.append(f"{record.levelname} {record.name}: {record.getMessage()}")


@contextlib.contextmanager
def _collect_log(result: SessionResult):
    """In a worker process (no handler on the package logger), keep the stage code's warnings
    and errors with the session's result, so that the parent logs them in order with its own
    lines instead of having them printed through the progress bar."""
    package = logging.getLogger("pipeline")
    if package.handlers:  # running in the CLI's process: its handler already shows them
        yield
        return
    handler = _ListHandler(result.warnings)
    package.addHandler(handler)
    try:
        yield
    finally:
        package.removeHandler(handler)


def _first_inputs(stage: Stage, ctx) -> dict[str, str]:
    return {name: sha256_file(p) for name, p in sorted(stage.inputs(ctx).items())}


# --------------------------------------------------------------------------------------------
# The whole run.


@dataclass
class RunReport:
    """What :func:`run` did.

    Attributes
    ----------
    sessions : list of SessionResult
        Sorted by volunteer, session.
    cohort : dict of str to dict
        Cohort stage name -> ``{"action", "reason", "seconds", "error"}``.
    run_json : Path
        Where the record was written.
    """

    started: str
    finished: str
    sessions: list[SessionResult]
    cohort: dict[str, dict]
    run_json: Path
    out: Path

    @property
    def failed(self) -> list[SessionResult]:
        return [s for s in self.sessions if s.status == "failed"]

    @property
    def exit_code(self) -> int:
        """0 when everything succeeded, 1 when a session or a cohort stage failed."""
        cohort_failed = any(c.get("action") == "failed" for c in self.cohort.values())
        return 1 if self.failed or cohort_failed else 0

    def stage_log(self) -> list[dict]:
        """Every stage decision of the run: ``{"unit", "stage", "action", "reason", "seconds"}``."""
        rows = [{"unit": f"{s.volunteer}/{s.session}", **e} for s in self.sessions for e in s.log]
        rows += [{"unit": "cohort", "stage": k, **{kk: v for kk, v in c.items() if kk != "error"}}
                 for k, c in self.cohort.items()]
        return rows


_VERSIONED = ("numpy", "scipy", "pandas", "pyarrow", "control", "filterpy", "mcap", "rerun-sdk",
              "jinja2", "matplotlib", "dask", "distributed")


def _versions() -> dict[str, str | None]:
    """Python and the installed versions of the libraries the results depend on."""
    import platform
    from importlib import metadata

    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@contextlib.contextmanager
def _out_lock(out: Path):
    """Hold ``OUT/.lock`` so two runs never write the same outputs at once."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(out / ".lock", "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UsageError(f"{out}: another fes run is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _remove_stale_temps(out: Path) -> None:
    """Delete temporary files a killed run left behind."""
    for dirpath, _, filenames in os.walk(out):
        for name in filenames:
            if is_temp_name(name):
                Path(dirpath, name).unlink(missing_ok=True)
                logger.info("removed the temporary file %s left by an interrupted run",
                            Path(dirpath, name))


def _check_name(value: str, manifest_path: Path, key: str) -> None:
    if not value or value in (".", "..") or "/" in value or "\\" in value or is_temp_name(value):
        raise ManifestError(manifest_path, key, f"{value!r} cannot be used as a folder name")


def _plan_from_root(root: Path) -> tuple[list[dict], list[SessionResult]]:
    """Read every manifest under ``root``: session descriptions, and failures for bad manifests."""
    discover_sessions = _stage_function("ingest", "pipeline.session", "discover_sessions")
    read_manifest = _stage_function("ingest", "pipeline.session", "read_manifest")
    planned: list[dict] = []
    failed: list[SessionResult] = []
    seen: dict[tuple[str, str], Path] = {}
    for folder in discover_sessions(root):
        folder = Path(folder)
        try:
            manifest = read_manifest(folder)
            _check_name(manifest.volunteer, manifest.path, "volunteer")
            name = manifest.name
            key = (manifest.volunteer, name)
            if key in seen:
                raise ManifestError(
                    manifest.path, "volunteer",
                    f"session {manifest.volunteer}/{name} also defined by {seen[key]}; output "
                    "names must be unique (rename one folder)",
                )
            seen[key] = folder
            planned.append({"volunteer": manifest.volunteer, "session": name, "path": folder,
                            "manifest": manifest})
        except Exception as exc:
            error, frames = describe_error(exc)
            toml = folder / "session.toml"
            toml_hash = {"session.toml": sha256_file(toml)} if toml.is_file() else None
            failed.append(SessionResult(
                volunteer=folder.parent.name, session=folder.name, path=str(folder),
                status="failed", error=error, traceback=frames or None,
                input_hash=sha256_json(toml_hash) if toml_hash else None,
                log=[StageLogEntry("manifest", "failed", error, 0.0).to_dict()],
            ))
    return planned, failed


def _plan_from_out(out: Path) -> list[dict]:
    """Sessions already ingested: ``OUT/mcap/<volunteer>/<session>.mcap``."""
    return [
        {"volunteer": p.parent.name, "session": p.stem, "path": p, "manifest": None}
        for p in sorted((out / "mcap").glob("*/*.mcap")) if not is_temp_name(p.name)
    ]


def _code_fingerprint() -> str:
    """Identity of the installed package code (every module's size and modification time)."""
    files = sorted(_PACKAGE_DIR.rglob("*.py"))
    return sha256_json([__version__] + [
        (f.relative_to(_PACKAGE_DIR).as_posix(), f.stat().st_size, f.stat().st_mtime_ns)
        for f in files])


def _config_slices(out: Path, registry: Mapping[str, Stage], names: tuple[str, ...],
                   config: dict) -> dict[str, dict]:
    """Every stage's config slice, computed once per run.

    A slice is a pure function of the run config and of the code (``default_params()``), but
    computing it imports the whole analysis stack (about a second). It is therefore kept in
    ``OUT/.cache/config.json`` with the code's fingerprint, so that an unchanged re-run decides
    everything without importing the stages.
    """
    memo_path = out / ".cache" / "config.json"
    key = sha256_json({"code": _code_fingerprint(), "config": config, "stages": sorted(names),
                       "registry": sorted((n, s.stage_config.__module__,
                                           s.stage_config.__qualname__)
                                          for n, s in registry.items() if n in names)})
    with contextlib.suppress(FileNotFoundError, json.JSONDecodeError, KeyError, TypeError):
        memo = _read_json(memo_path)
        if memo["key"] == key:
            return memo["slices"]
    slices: dict = {}
    for name in names:
        try:
            # A JSON round trip makes a slice exactly what a memoised run reads back.
            slices[name] = json.loads(json.dumps(to_jsonable(registry[name].stage_config(config))))
        except Exception as exc:  # e.g. a stage that cannot be imported: its stage fails, later
            slices[name] = exc
    if not any(isinstance(v, Exception) for v in slices.values()):
        atomic_write_text(memo_path, json.dumps({"key": key, "slices": slices}, indent=1,
                                                sort_keys=True) + "\n")
    return slices


def _check_config(config: dict, registry: Mapping[str, Stage]) -> None:
    # A setting outside every stage's slice would be silently ignored by the cache key.
    unknown = sorted(set(config) - set(registry))
    if unknown:
        raise UsageError(f"config keys {unknown} are not stage names ({sorted(registry)})")


def run(
    root: str | Path | None,
    out: str | Path,
    *,
    stages: Iterable[str] = ALL_STAGES,
    jobs: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = False,
    config: dict | None = None,
    registry: Mapping[str, Stage] | None = None,
    record_name: str = "run.json",
) -> RunReport:
    """Run the pipeline over every session under ``root`` into ``out``.

    Parameters
    ----------
    root : str, Path or None
        Folder holding session folders (any depth). None: start from the MCAP files already in
        ``OUT/mcap`` (``fes analyze``/``fes report``); the ``ingest`` stage is then not allowed.
    out : str or Path
        Output root (DESIGN.md section 5 layout).
    stages : iterable of str
        Stages to run, a subset of :data:`ALL_STAGES`; run in registry order.
    jobs : int, optional
        Worker processes (local) or Dask workers for a LocalCluster; default: CPU count.
    executor : {"local", "dask"}
        ``local``: this process when one worker suffices, else a spawned process pool.
        ``dask``: one task per session on a distributed cluster.
    scheduler : str, optional
        Dask scheduler address; without it a LocalCluster is started.
    force : bool
        Run every stage regardless of the cache.
    progress : bool
        Show a progress bar on stderr (only when stderr is a terminal).
    config : dict, optional
        Stage settings keyed by stage name (e.g. ``{"analyze": {...}}``); only a stage's own key
        enters its cache key.
    registry : mapping of str to Stage, optional
        Stage implementations (tests inject fakes); default :data:`STAGES`.
    record_name : str
        File name of the run record in ``out``.

    Returns
    -------
    RunReport
        Also written to ``OUT/<record_name>``.

    Raises
    ------
    UsageError
        Nonexistent ``root``, no session found, bad ``jobs``/``executor``/``stages``/``config``.
    """
    started = _now()
    custom_registry = registry is not None
    registry = dict(registry if custom_registry else STAGES)
    config = dict(config or {})
    _check_config(config, registry)
    wanted = set(stages)
    unknown = sorted(wanted - set(registry))
    if unknown:
        raise UsageError(f"unknown stage(s) {unknown}; known: {list(registry)}")
    session_stages = tuple(n for n, s in registry.items() if n in wanted and s.scope == "session")
    cohort_stages = tuple(n for n, s in registry.items() if n in wanted and s.scope == "cohort")
    if executor not in EXECUTORS:
        raise UsageError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    if scheduler is not None and executor != "dask":
        raise UsageError("--scheduler needs --executor dask")
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise UsageError(f"jobs must be >= 1, got {jobs}")
    out = Path(out).resolve()
    if root is not None:
        root = Path(root).resolve()
        if not root.is_dir():
            raise UsageError(f"{root}: no such folder")
        if out == root:
            raise UsageError("OUT must differ from ROOT")
    elif "ingest" in session_stages:
        raise UsageError("the ingest stage needs ROOT (session folders)")
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    with _out_lock(out):
        _remove_stale_temps(out)
        slices = _config_slices(out, registry, session_stages + cohort_stages, config)
        if root is not None:
            planned, results = _plan_from_root(root)
            if not planned and not results:
                raise UsageError(f"{root}: no session folder (holding a session.toml) found")
        else:
            planned, results = _plan_from_out(out), []
            if not planned:
                raise UsageError(f"{out / 'mcap'}: no session MCAP found; run fes ingest first")
        tasks = [
            SessionTask(out=out, stages=session_stages, slices=slices, force=force,
                        registry=registry if custom_registry else None, **p)
            for p in planned
        ]
        with Executor(executor, jobs=jobs, scheduler=scheduler) as workers:
            results.extend(_run_sessions(tasks, workers, force=force, progress=progress))
            results.sort(key=lambda r: (r.volunteer, r.session, r.path))
            cohort = _run_cohort(out, results, cohort_stages, registry, slices, workers,
                                 force=force)
        report = RunReport(started=started, finished=_now(), sessions=results, cohort=cohort,
                           run_json=out / record_name, out=out)
        record = {
            "version": __version__, "versions": _versions(),
            "started": report.started, "finished": report.finished,
            "root": str(root) if root is not None else None, "out": str(out),
            "requested_stages": list(session_stages + cohort_stages), "executor": executor,
            "jobs": jobs, "force": force, "sessions": [r.to_dict() for r in results],
            "cohort": cohort,
        }
        atomic_write_text(report.run_json, json.dumps(record, indent=1) + "\n")
    return report


def _log_result(result: SessionResult) -> None:
    label = f"{result.volunteer}/{result.session}"
    for entry in result.log:
        logger.info("%s %s: %s (%s)", label, entry["stage"], entry["action"], entry["reason"])
    for text in result.warnings:
        logger.warning("%s: %s", label, text)
    if result.status == "failed":
        logger.error("%s failed: %s", label, result.error)


def _prehash(tasks: list[SessionTask]) -> None:
    """Hash every declared input and output of the sessions on a few threads.

    hashlib releases the GIL on large buffers, so this spreads the cache check's dominant cost
    (re-reading every file) over the cores; the digests land in the per-process memo that the
    sequential checks then read.
    """
    from concurrent.futures import ThreadPoolExecutor

    paths: set[Path] = set()
    for task in tasks:
        registry = task.registry if task.registry is not None else STAGES
        ctx = SessionContext(task.out, task.volunteer, task.session, Path(task.path),
                             task.manifest)
        for name in task.stages:
            with contextlib.suppress(Exception):  # the checks report what is wrong
                paths.update(registry[name].inputs(ctx).values())
                paths.update(registry[name].outputs(ctx).values())

    def digest(path: Path) -> None:
        with contextlib.suppress(OSError):
            sha256_file(path)

    with ThreadPoolExecutor(max_workers=max(2, default_jobs())) as pool:
        list(pool.map(digest, sorted(p for p in paths if p.is_file())))


def _run_sessions(tasks: list[SessionTask], executor: Executor, *, force: bool,
                  progress: bool) -> list[SessionResult]:
    """Check every session's cache here, then send the sessions with work to the executor."""
    from tqdm import tqdm

    results: list[SessionResult] = []
    todo: list[SessionTask] = []
    # disable=None: tqdm shows the bar only when stderr is a terminal (no \r noise in logs)
    bar = tqdm(total=len(tasks), desc="sessions", unit="session",
               disable=None if progress else True, dynamic_ncols=True, leave=False)
    try:
        if not force:
            _prehash(tasks)
        for task in tasks:
            check = process_session(replace(task, dry=True)) if not force else None
            if check is not None and not check.pending:
                results.append(check)
                _log_result(check)
                bar.update()
            else:
                todo.append(task)
        for i, outcome in executor.map(process_session, todo):
            if isinstance(outcome, BaseException):
                task = todo[i]
                error = (f"{type(outcome).__name__}: worker lost while processing this "
                         f"session ({outcome})")
                outcome = SessionResult(task.volunteer, task.session, str(task.path), "failed",
                                        error=error)
            results.append(outcome)
            _log_result(outcome)
            bar.update()
            if outcome.status == "failed":
                bar.set_postfix(failed=sum(r.status == "failed" for r in results))
    finally:
        bar.close()
    return results


def _write_summary(ctx: CohortContext, results: list[SessionResult]) -> None:
    """The part of run.json the reports show, free of timings so that it changes only with data.

    ``skipped`` (nothing to redo) is reported as ``ok``: the outputs are the same either way.
    """
    sessions = [
        {"volunteer": r.volunteer, "session": r.session, "path": r.path,
         "status": "failed" if r.status == "failed" else "ok", "error": r.error,
         "input_hash": r.input_hash}
        for r in results
    ]
    text = json.dumps({"version": __version__, "sessions": sessions}, indent=1, sort_keys=True)
    path = ctx.summary_path
    if not path.is_file() or path.read_text(encoding="utf-8") != text + "\n":
        atomic_write_text(path, text + "\n")


def _run_cohort(out: Path, results: list[SessionResult], names: tuple[str, ...],
                registry: Mapping[str, Stage], slices: dict, executor: Executor, *,
                force: bool) -> dict[str, dict]:
    """Run the cohort stages over every session that has a valid analysis.json."""
    usable = tuple(sorted(
        (r.volunteer, r.session) for r in results
        if r.status != "failed" and (out / "analysis" / r.volunteer / f"{r.session}.json").is_file()
    ))
    ctx = CohortContext(out, usable, executor=executor)
    _write_summary(ctx, results)
    cohort: dict[str, dict] = {}
    for name in names:
        if not usable:
            cohort[name] = {"action": "skipped", "reason": "no analysed session", "seconds": 0.0,
                            "error": None}
            logger.warning("cohort %s: skipped (no analysed session)", name)
            continue
        t0 = time.perf_counter()
        try:
            entry = _run_stage(registry[name], ctx, slices[name], force=force, dry=False)
            cohort[name] = {**entry.to_dict(), "error": None}
            del cohort[name]["stage"]
            logger.info("cohort %s: %s (%s)", name, entry.action, entry.reason)
        except Exception as exc:
            error, frames = describe_error(exc)
            cohort[name] = {"action": "failed", "reason": error,
                            "seconds": round(time.perf_counter() - t0, 3), "error": error,
                            "traceback": frames}
            logger.error("cohort %s failed: %s", name, error)
    return cohort


# --------------------------------------------------------------------------------------------
# fes validate


@dataclass(frozen=True)
class ValidateResult:
    """One session checked by :func:`validate`."""

    path: str
    status: str  # ok | failed
    error: str | None
    warnings: tuple[str, ...] = ()


def _validate_one(folder: Path) -> ValidateResult:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            read_manifest = _stage_function("validate", "pipeline.session", "read_manifest")
            check_session = _stage_function("validate", "pipeline.ingest", "check_session")
            check_session(read_manifest(folder))
            status, error = "ok", None
        except Exception as exc:
            status, error = "failed", describe_error(exc)[0]
    return ValidateResult(str(folder), status, error,
                          tuple(f"{w.category.__name__}: {w.message}" for w in caught))


def validate(root: str | Path, *, jobs: int | None = None, progress: bool = False
             ) -> list[ValidateResult]:
    """Parse and check every session under ``root`` exactly as ingest would, writing nothing.

    Raises
    ------
    UsageError
        ``root`` does not exist or holds no session.
    """
    from tqdm import tqdm

    root = Path(root).resolve()
    if not root.is_dir():
        raise UsageError(f"{root}: no such folder")
    discover_sessions = _stage_function("validate", "pipeline.session", "discover_sessions")
    folders = [Path(f) for f in discover_sessions(root)]
    if not folders:
        raise UsageError(f"{root}: no session folder (holding a session.toml) found")
    jobs = min(default_jobs() if jobs is None else jobs, len(folders))
    results: list[ValidateResult | None] = [None] * len(folders)
    with Executor("local", jobs=jobs) as executor, tqdm(
            total=len(folders), desc="validate", unit="session",
            disable=None if progress else True, leave=False) as bar:
        for i, outcome in executor.map(_validate_one, folders):
            if isinstance(outcome, BaseException):
                outcome = ValidateResult(str(folders[i]), "failed",
                                         f"{type(outcome).__name__}: {outcome}")
            results[i] = outcome
            bar.update()
    return results


# --------------------------------------------------------------------------------------------
# Summary


def format_summary(report: RunReport, *, failures_only: bool = False) -> str:
    """A plain-text table of the run (the CLI prints it on stderr)."""
    names = sorted({n for s in report.sessions for n in s.stages},
                   key=lambda n: ALL_STAGES.index(n) if n in ALL_STAGES else len(ALL_STAGES))
    rows = [["volunteer", "session", "status", *names, "error"]]
    for s in report.sessions:
        if failures_only and s.status != "failed":
            continue
        rows.append([s.volunteer, s.session, s.status,
                     *[f"{s.stages[n]:.2f}s" if n in s.stages else "-" for n in names],
                     s.error or ""])
    lines = []
    if len(rows) > 1:
        widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]
        for r in rows:
            lines.append("  ".join(v.ljust(w) for v, w in zip(r[:-1], widths, strict=True))
                         + ("  " + r[-1] if r[-1] else ""))
    for name, c in report.cohort.items():
        if failures_only and c["action"] != "failed":
            continue
        lines.append(f"cohort {name}: {c['action']} ({c['seconds']:.2f}s)"
                     + (f": {c['error']}" if c.get("error") else ""))
    counts = {k: sum(s.status == k for s in report.sessions) for k in ("ok", "skipped", "failed")}
    lines.append(f"{len(report.sessions)} session(s): {counts['ok']} ok, {counts['skipped']} "
                 f"unchanged (skipped), {counts['failed']} failed; record: {report.run_json}")
    return "\n".join(lines)

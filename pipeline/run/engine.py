"""The engine of ``fes run``: one stage, one session, the cohort, the whole run, validate.

The engine is the only code that walks ``ROOT`` and ``OUT/``, chooses paths, writes outputs and
starts processes (STYLE.md section 4). A stage is skipped when the SHA-256 of its input files,
its config slice and the package version match its record under ``OUT/.cache/`` and its
outputs still hash to what was written (:mod:`pipeline.run.cache`). Failures are caught per
session and stored in ``OUT/run.json``; every output goes through a temporary name
(:mod:`pipeline._io`), so a killed run never leaves a partial file under a final name, and the
next run removes the temporaries.

A stage failure removes the outputs of that session's failing and later stages (they would no
longer describe the inputs) and nothing of any other session; the cohort stages then run on the
sessions that still have an analysis, so no report links to a removed file.
"""

from __future__ import annotations

import contextlib
import logging
import time
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline import __version__
from pipeline._io import (
    atomic_write_text,
    dump_json,
    is_temp_name,
    read_json,
    remove_stale_temps,
    temp_path,
)
from pipeline.errors import FormatError, ManifestError
from pipeline.params import Params, ParamsError
from pipeline.run.cache import StageMemory, sha256_file, sha256_json
from pipeline.run.executors import Executor, default_jobs
from pipeline.run.plan import (
    SessionTask,
    UnreadableFolderError,
    orphans,
    output_kinds,
    plan_from_out,
    plan_from_root,
    prune_empty_dirs,
)
from pipeline.run.record import (
    CachedFailure,
    RunReport,
    SessionResult,
    StageLogEntry,
    UsageError,
    describe_error,
    now,
    versions,
)
from pipeline.run.stages import STAGES, CohortContext, SessionContext, Stage

logger = logging.getLogger("pipeline.run")

EXECUTORS = ("local", "dask")


# --------------------------------------------------------------------------------------------
# One stage.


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


class _ListHandler(logging.Handler):
    def __init__(self, sink: list[str]):
        super().__init__(logging.WARNING)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink.append(f"{record.levelname} {record.name}: {record.getMessage()}")


@contextlib.contextmanager
def _capture(sink: list[str]):
    """Collect the warnings and WARNING log lines a worker emits into ``sink``.

    They are stored in the stage's cache record and replayed on a hit, so a skipped session
    reports the same warnings as the run that computed it; the CLI prints them once, with the
    session's result.
    """
    package = logging.getLogger("pipeline")
    saved = (package.handlers[:], package.level, package.propagate)
    for h in saved[0]:
        package.removeHandler(h)
    handler = _ListHandler(sink)
    package.addHandler(handler)
    package.propagate = False
    if package.getEffectiveLevel() > logging.WARNING:
        package.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield
    finally:
        package.removeHandler(handler)
        for h in saved[0]:
            package.addHandler(h)
        package.setLevel(saved[1])
        package.propagate = saved[2]
        sink.extend(f"{w.category.__name__}: {w.message}" for w in caught)


@dataclass(frozen=True)
class StageOutcome:
    """One stage's log entry plus what it reported (fresh, or replayed from its record)."""

    entry: StageLogEntry
    warnings: tuple[str, ...] = ()
    facts: dict | None = None


def _remove(paths: Iterable[Path]) -> list[str]:
    removed = []
    for path in paths:
        with contextlib.suppress(OSError, ValueError):
            if Path(path).is_file():
                Path(path).unlink()
                removed.append(str(path))
    return removed


def _execute(stage: Stage, ctx, in_files: dict, tmp_files: _TempOutputs, config_slice: dict,
             sink: list[str]):
    """Run the worker on temporary outputs and check it kept its declaration."""
    unread = dict(in_files)
    with _capture(sink):
        facts = stage.worker(ctx=ctx, in_files=unread, out_files=tmp_files, config=config_slice)
    if unread:
        raise RuntimeError(
            f"stage {stage.name!r} declares inputs its worker did not read: {sorted(unread)}")
    unwritten = sorted(name for name, p in tmp_files.items() if not p.is_file())
    if unwritten:
        raise RuntimeError(f"stage {stage.name!r} did not write its output(s) {unwritten}")
    return facts if isinstance(facts, dict) else None


def run_stage(stage: Stage, ctx, config_slice: dict, *, force: bool, dry: bool) -> StageOutcome:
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
    decision = memory.check(in_files, config_slice, out_files, force=force, dynamic_dir=folder)
    if decision.error is not None:
        raise CachedFailure(decision.error)
    if not decision.run:
        return StageOutcome(StageLogEntry(stage.name, "skipped", decision.reason,
                                          time.perf_counter() - t0),
                            decision.warnings, decision.facts)
    if dry:
        return StageOutcome(StageLogEntry(stage.name, "pending", decision.reason,
                                          time.perf_counter() - t0))
    tmp_files = _TempOutputs(out_files, folder)
    sink: list[str] = []
    try:
        for directory in {p.parent for p in tmp_files.values()} | ({folder} - {None}):
            directory.mkdir(parents=True, exist_ok=True)
        try:
            facts = _execute(stage, ctx, in_files, tmp_files, config_slice, sink)
        except (FormatError, ManifestError) as exc:
            # A bad input file fails identically on the same bytes: remember it, so that an
            # unchanged re-run does not parse it again. Other errors (bugs, missing stages,
            # resources) are retried on every run.
            memory.save_failure(decision, config_slice, str(exc))
            raise
        for name, p in tmp_files.items():
            p.replace(tmp_files.finals[name])
    finally:
        for p in tmp_files.values():
            p.unlink(missing_ok=True)
    # Outputs named by the data that this run no longer writes (a volunteer who left). Records
    # hold absolute paths (an OUT copied elsewhere still points at the original): only files in
    # this run's output folder are touched.
    if folder is not None:
        _remove(p for p in set(decision.previous_outputs) - set(tmp_files.finals.values())
                if p.parent == folder)
    seconds = time.perf_counter() - t0
    memory.save(decision, config_slice, tmp_files.finals, seconds=seconds, warnings=sink,
                facts=facts)
    return StageOutcome(StageLogEntry(stage.name, "ran", decision.reason, seconds),
                        tuple(sink), facts)


def _discard_outputs(stage: Stage, ctx, *, forget: bool = True) -> list[str]:
    """Remove a stage's outputs (and record): after a failure they no longer match the inputs."""
    memory = StageMemory(ctx.record_path(stage.name), stage=stage.name, version=__version__)
    # Records hold absolute paths: never follow one out of this run's OUT (a copied OUT).
    paths = {p for p in memory.recorded_outputs() if p.is_relative_to(ctx.out)}
    with contextlib.suppress(Exception):  # outputs() may itself need what just failed
        paths.update(Path(p) for p in stage.outputs(ctx).values())
    removed = _remove(sorted(paths))
    if forget:
        memory.forget()
    return removed


# --------------------------------------------------------------------------------------------
# One session, start to finish (runs in a worker process; never raises).


def _first_inputs(stage: Stage, ctx) -> dict[str, str]:
    return {name: sha256_file(p) for name, p in sorted(stage.inputs(ctx).items())}


def _fail(result: SessionResult, task: SessionTask, registry, i: int, exc: Exception,
          seconds: float, ctx) -> None:
    """Mark the session failed at stage ``i`` and remove what no longer matches its inputs."""
    name = task.stages[i]
    cached = isinstance(exc, CachedFailure)
    result.status = "failed"
    result.error, frames = describe_error(exc)
    result.traceback = None if cached else frames
    result.stages[name] = seconds
    result.log.append(StageLogEntry(
        name, "skipped" if cached else "failed",
        "failed before on the same inputs, config and version" if cached else result.error,
        seconds).to_dict())
    # Every later session stage of the registry, requested or not: their outputs were made from
    # what just failed (``fes analyze`` failing a session also removes its stale .rrd).
    session_stages = [n for n, s in registry.items() if s.scope == "session"]
    for later in session_stages[session_stages.index(name):]:
        # a data error's record stays: it is what lets the next run skip the parse
        keep = later == name and isinstance(exc, CachedFailure | FormatError | ManifestError)
        result.removed += _discard_outputs(registry[later], ctx, forget=not keep)


def process_session(task: SessionTask) -> SessionResult:
    """Run (or, with ``task.dry``, only check) every requested stage of one session.

    Errors are caught: the session is marked failed with :func:`describe_error`'s text, the
    stages after the failing one do not run, and the outputs of the failing and later stages are
    removed (they would no longer describe the inputs). Warnings are recorded per stage.
    """
    registry = task.registry if task.registry is not None else STAGES
    ctx = SessionContext(task.out, task.volunteer, task.session, Path(task.path), task.manifest)
    result = SessionResult(task.volunteer, task.session, str(task.path), status="skipped")
    if task.stages:
        with contextlib.suppress(Exception):  # missing inputs are reported by the stage itself
            result.input_hash = sha256_json(_first_inputs(registry[task.stages[0]], ctx))
    for i, name in enumerate(task.stages):
        t0 = time.perf_counter()
        try:
            outcome = run_stage(registry[name], ctx, task.slices[name], force=task.force,
                                dry=task.dry)
        except Exception as exc:
            if task.dry and not isinstance(exc, CachedFailure):
                result.pending = True  # let the worker hit the error for real
                break
            _fail(result, task, registry, i, exc, time.perf_counter() - t0, ctx)
            break
        entry = outcome.entry
        result.stages[name] = entry.seconds
        result.log.append(entry.to_dict())
        result.warnings += outcome.warnings
        result.failed_trials.update((outcome.facts or {}).get("failed_trials") or {})
        if entry.action == "pending":
            result.pending = True
            break
        if entry.action == "ran":
            result.status = "ok"
    return result


# --------------------------------------------------------------------------------------------
# Every session.


def _log_result(result: SessionResult) -> None:
    label = result.label
    for entry in result.log:
        logger.info("%s %s: %s (%s)", label, entry["stage"], entry["action"], entry["reason"])
    for text in result.warnings:
        logger.warning("%s: %s", label, text)
    for trial, why in result.failed_trials.items():
        logger.warning("%s: trial %s could not be analysed: %s", label, trial, why)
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
        with contextlib.suppress(OSError, ValueError):
            if path.is_file():
                sha256_file(path)

    with ThreadPoolExecutor(max_workers=max(2, default_jobs())) as pool:
        list(pool.map(digest, sorted(paths)))


def _lost(task: SessionTask, exc: BaseException) -> SessionResult:
    error = f"{type(exc).__name__}: worker lost while processing this session ({exc})"
    return SessionResult(task.volunteer, task.session, str(task.path), "failed", error=error)


def _check_in_parent(task: SessionTask) -> SessionResult | None:
    """Return the session's result when the cache decides everything, else None (work to do)."""
    try:
        check = process_session(replace(task, dry=True))
    except Exception:  # anything odd about this session: let the worker report it
        return None
    return None if check.pending else check


def run_sessions(tasks: list[SessionTask], executor: Executor, *, force: bool,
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
            check = None if force else _check_in_parent(task)
            if check is None:
                todo.append(task)
                continue
            results.append(check)
            _log_result(check)
            bar.update()
        for i, outcome in executor.map(process_session, todo):
            if isinstance(outcome, BaseException):
                outcome = _lost(todo[i], outcome)
            results.append(outcome)
            _log_result(outcome)
            bar.update()
            if outcome.status == "failed":
                bar.set_postfix(failed=sum(r.status == "failed" for r in results))
    finally:
        bar.close()
    return results


# --------------------------------------------------------------------------------------------
# The cohort.


def _made_by(out: Path, result: SessionResult, names: Iterable[str]) -> dict[str, dict]:
    """Return ``{stage: {"seconds", "finished"}}`` of the cache records that made the outputs."""
    ctx = SessionContext(out, result.volunteer, result.session, Path(result.path))
    made = {}
    for name in names:
        with contextlib.suppress(OSError, ValueError):  # no record: the stage did not run
            record = read_json(ctx.record_path(name))
            if isinstance(record.get("seconds"), int | float):
                made[name] = {"seconds": record["seconds"], "finished": record.get("finished")}
    return made


def _write_summary(ctx: CohortContext, results: list[SessionResult],
                   registry: Mapping[str, Stage]) -> None:
    """Write the part of run.json the reports show: it changes only when the outputs do.

    ``skipped`` (nothing to redo) is reported as ``ok``: the outputs are the same either way.
    The stage times are those of the runs that made each session's outputs (from the cache
    records), so an unchanged re-run writes the same summary and the reports stay cached;
    ``started`` and ``finished`` span those stage runs.
    """
    names = [n for n, s in registry.items() if s.scope == "session"]
    sessions, spans = [], []
    for r in results:
        made = _made_by(ctx.out, r, names) if r.status != "failed" else {}
        sessions.append({
            "volunteer": r.volunteer, "session": r.session, "path": r.path,
            "status": "failed" if r.status == "failed" else "ok", "error": r.error,
            "input_hash": r.input_hash,
            "stages": {name: m["seconds"] for name, m in made.items()}})
        spans += [(m["finished"], m["seconds"]) for m in made.values() if m["finished"]]
    started = min((_minus(f, s) for f, s in spans), default=None)
    finished = max((f for f, _ in spans), default=None)
    text = dump_json({"version": __version__, "started": started, "finished": finished,
                      "sessions": sessions})
    path = ctx.summary_path
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        atomic_write_text(path, text)


def _minus(iso: str, seconds: float) -> str:
    """Return the ISO time ``seconds`` before ``iso`` (a stage run's start from its end)."""
    from datetime import datetime, timedelta

    return (datetime.fromisoformat(iso) - timedelta(seconds=seconds)).isoformat(
        timespec="seconds")


def _usable(out: Path, results: list[SessionResult]) -> tuple[tuple[str, str], ...]:
    return tuple(sorted(
        (r.volunteer, r.session) for r in results
        if r.status != "failed" and (out / "analysis" / r.volunteer / f"{r.session}.json").is_file()
    ))


def run_cohort(out: Path, results: list[SessionResult], names: tuple[str, ...],
               registry: Mapping[str, Stage], slices: dict, executor: Executor, *,
               force: bool) -> dict[str, dict]:
    """Run the cohort stages over every session that has a valid analysis.json.

    A failed cohort stage's outputs are removed (a report must not describe other data).
    """
    ctx = CohortContext(out, _usable(out, results), executor=executor)
    _write_summary(ctx, results, registry)
    cohort: dict[str, dict] = {}
    for name in names:
        if not ctx.sessions:
            cohort[name] = {"action": "skipped", "reason": "no analysed session", "seconds": 0.0,
                            "error": None}
            logger.warning("cohort %s: skipped (no analysed session)", name)
            continue
        t0 = time.perf_counter()
        try:
            outcome = run_stage(registry[name], ctx, slices[name], force=force, dry=False)
            cohort[name] = {**outcome.entry.to_dict(), "error": None,
                            "warnings": list(outcome.warnings)}
            del cohort[name]["stage"]
            logger.info("cohort %s: %s (%s)", name, outcome.entry.action, outcome.entry.reason)
            for text in outcome.warnings:
                logger.warning("cohort %s: %s", name, text)
        except Exception as exc:
            error, frames = describe_error(exc)
            cohort[name] = {"action": "failed", "reason": error,
                            "seconds": round(time.perf_counter() - t0, 3), "error": error,
                            "traceback": frames,
                            "removed": _discard_outputs(registry[name], ctx)}
            logger.error("cohort %s failed: %s", name, error)
    return cohort


# --------------------------------------------------------------------------------------------
# The whole run.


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


def _config_slices(registry: Mapping[str, Stage], names: tuple[str, ...],
                   params: Params) -> dict[str, dict | Exception]:
    """Every stage's config slice, computed once per run (a JSON round trip: plain types)."""
    import json

    slices: dict = {}
    for name in names:
        try:
            slices[name] = json.loads(dump_json(registry[name].stage_config(params)))
        except Exception as exc:  # e.g. a stage that cannot be imported: its stage fails, later
            slices[name] = exc
    return slices


def _as_params(params: Params | Mapping | None) -> Params:
    if isinstance(params, Params):
        return params
    try:
        return Params.from_overrides(params)
    except ParamsError as exc:
        raise UsageError(str(exc)) from None


@dataclass(frozen=True)
class _Setup:
    """The checked arguments of :func:`run`."""

    root: Path | None
    out: Path
    session_stages: tuple[str, ...]
    cohort_stages: tuple[str, ...]
    registry: dict
    custom_registry: bool
    params: Params
    jobs: int


def _setup(root, out, *, stages, jobs, executor, scheduler, params, registry) -> _Setup:
    """Check every argument of :func:`run` before anything is read or written."""
    custom = registry is not None
    registry = dict(registry if custom else STAGES)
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
            raise UsageError(f"{root}: no such folder" if not root.exists()
                             else f"{root}: is a file; ROOT is the folder holding the sessions")
        if out == root:
            raise UsageError("OUT must differ from ROOT")
    elif "ingest" in session_stages:
        raise UsageError("the ingest stage needs ROOT (session folders)")
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    return _Setup(root, out, session_stages, cohort_stages, registry, custom,
                  _as_params(params), jobs)


def _plan(setup: _Setup) -> tuple[list[dict], list[SessionResult]]:
    if setup.root is not None:
        planned, results = plan_from_root(setup.root)
        if not planned and not results:
            raise UsageError(f"{setup.root}: no session folder (holding a session.toml) found")
        return planned, results
    out = setup.out
    if not out.is_dir():
        raise UsageError(f"{out}: no such folder")
    if not (out / "mcap").is_dir():
        raise UsageError(f"{out}: not a fes output folder (no mcap/ inside); "
                         "run fes run ROOT --out OUT (or fes ingest) first")
    planned = plan_from_out(out)
    if not planned:
        raise UsageError(f"{out / 'mcap'}: no session MCAP found; run fes ingest first")
    needs_analysis = "analyze" not in setup.session_stages and (
        set(setup.session_stages) | set(setup.cohort_stages)) & {"rerun", "figures", "tables",
                                                                 "report"}
    if needs_analysis and not any((out / "analysis").glob("*/*.json")):
        raise UsageError(f"{out / 'analysis'}: no analysis found; run fes analyze {out} first")
    return planned, []


def _mirror_root(out: Path, planned: list[dict], kinds: tuple[str, ...]) -> list[str]:
    """Remove the outputs of sessions that are no longer in ROOT (OUT mirrors ROOT)."""
    keep = {(p["volunteer"], p["session"]) for p in planned}
    removed = _remove(orphans(out, keep, kinds))
    for path in removed:
        logger.info("removed %s (its session is no longer in ROOT)", path)
    return removed


def _record(setup: _Setup, report: RunReport, executor: str, force: bool) -> dict:
    return {
        "version": __version__, "versions": versions(),
        "started": report.started, "finished": report.finished,
        "root": str(setup.root) if setup.root is not None else None, "out": str(setup.out),
        "requested_stages": list(setup.session_stages + setup.cohort_stages),
        "executor": executor, "jobs": setup.jobs, "force": force,
        "params": setup.params.to_dict(),
        "sessions": [r.to_dict() for r in report.sessions],
        "failed_trials": report.failed_trials,
        "removed": report.removed, "cohort": report.cohort,
    }


def run(
    root: str | Path | None,
    out: str | Path,
    *,
    stages: Iterable[str] = tuple(STAGES),
    jobs: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = False,
    params: Params | Mapping | None = None,
    registry: Mapping[str, Stage] | None = None,
    record_name: str = "run.json",
) -> RunReport:
    """Run the pipeline over every session under ``root`` into ``out``.

    Parameters
    ----------
    root : str, Path or None
        Folder holding session folders (any depth). None: start from the MCAP files already in
        ``OUT/mcap`` (``fes analyze``/``fes report``); the ``ingest`` stage is then not allowed.
        With ``root``, ``OUT`` mirrors it: outputs of sessions no longer there are removed.
    out : str or Path
        Output root (DESIGN.md section 5 layout).
    stages : iterable of str
        Stages to run, a subset of the registry's; run in registry order.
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
    params : Params or dict, optional
        The analysis parameters, or overrides ``{section: {key: value}}`` checked by
        :meth:`pipeline.params.Params.from_overrides`; each stage's slice enters its cache key.
    registry : mapping of str to Stage, optional
        Stage implementations (tests inject fakes); default :data:`pipeline.run.stages.STAGES`.
    record_name : str
        File name of the run record in ``out``.

    Returns
    -------
    RunReport
        Also written to ``OUT/<record_name>``.

    Raises
    ------
    UsageError
        Nonexistent ``root``, no session found, bad ``jobs``/``executor``/``stages``/``params``.
        Raised before anything under ``out`` is written or deleted.
    """
    started = now()
    setup = _setup(root, out, stages=stages, jobs=jobs, executor=executor, scheduler=scheduler,
                   params=params, registry=registry)
    planned, results = _plan(setup)
    out = setup.out
    out.mkdir(parents=True, exist_ok=True)
    with _out_lock(out):
        for path in remove_stale_temps(out):
            logger.info("removed the temporary file %s left by an interrupted run", path)
        kinds = output_kinds(setup.registry, out)
        removed = _mirror_root(out, planned, kinds) if setup.root is not None else []
        names = setup.session_stages + setup.cohort_stages
        slices = _config_slices(setup.registry, names, setup.params)
        tasks = [SessionTask(out=out, stages=setup.session_stages, slices=slices, force=force,
                             registry=setup.registry if setup.custom_registry else None, **p)
                 for p in planned]
        with Executor(executor, jobs=setup.jobs, scheduler=scheduler) as workers:
            results.extend(run_sessions(tasks, workers, force=force, progress=progress))
            results.sort(key=lambda r: (r.volunteer, r.session, r.path))
            cohort = run_cohort(out, results, setup.cohort_stages, setup.registry, slices,
                                workers, force=force)
        prune_empty_dirs(out, kinds)
        report = RunReport(started=started, finished=now(), sessions=results, cohort=cohort,
                           run_json=out / record_name, out=out, removed=removed)
        atomic_write_text(report.run_json, dump_json(_record(setup, report, executor, force)))
    return report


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
    from pipeline.ingest import check_session
    from pipeline.session import read_manifest

    sink: list[str] = []
    with _capture(sink):
        try:
            check_session(read_manifest(folder))
            status, error = "ok", None
        except Exception as exc:
            status, error = "failed", describe_error(exc)[0]
    return ValidateResult(str(folder), status, error, tuple(sink))


def validate(root: str | Path, *, jobs: int | None = None, progress: bool = False
             ) -> list[ValidateResult]:
    """Parse and check every session under ``root`` exactly as ingest would, writing nothing.

    ``root`` may also be one session's ``session.toml`` (or its folder).

    Raises
    ------
    UsageError
        ``root`` does not exist or holds no session.
    """
    from tqdm import tqdm

    from pipeline.session import scan_sessions

    root = Path(root).resolve()
    if root.is_file() and root.name == "session.toml":
        root = root.parent
    if not root.is_dir():
        raise UsageError(f"{root}: no such folder" if not root.exists() else
                         f"{root}: not a folder or a session.toml")
    scan = scan_sessions(root)
    unreadable = [ValidateResult(str(folder), "failed", str(UnreadableFolderError(folder, why)))
                  for folder, why in scan.unreadable]
    folders = list(scan.folders)
    if not folders:
        if unreadable:
            return unreadable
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
    return unreadable + results

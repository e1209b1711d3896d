"""The stages of ``fes run``, one declaration each: inputs, outputs, config slice, worker.

Each stage is declared the MNE-BIDS-Pipeline way (STYLE.md section 2.5) as a :class:`Stage`.
Per session (in worker processes): ``ingest`` (session folder -> MCAP), ``analyze``
(MCAP -> analysis.json), ``rerun`` (MCAP + analysis.json -> .rrd), ``figures`` (analysis.json ->
the figures of the session's part of its volunteer page). Per cohort (in the run's process,
after every session): ``tables`` (analysis.json files -> trials.csv/.parquet,
correlations.csv/.parquet) and ``report`` (tables, documents and session figures -> HTML,
assembled only).

Adding a stage: write its ``inputs``, ``outputs`` and ``worker`` here and add one
:class:`Stage` to :data:`STAGES`; the engine (:mod:`pipeline.run.engine`) caches it, isolates
its failures and records it in ``run.json`` without further changes.

The workers import the computation inside their body (``from pipeline.analyze import ...``):
importing the whole stack costs 8-10 s on this machine (``pipeline.report.html`` alone 6.5 s,
``pipeline.analyze`` 4.4 s), while deciding from the cache that nothing needs to run costs
about 0.2 s. A run whose stages are all cached therefore never loads the numerical stack.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline._io import dump_json, read_json
from pipeline.run.cache import sha256_file
from pipeline.run.executors import Executor

# --------------------------------------------------------------------------------------------
# Contexts: what a stage knows about the unit of work it is given.


class StageUnavailable(RuntimeError):
    """A stage cannot run on this unit of work (e.g. ingest without a session folder)."""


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
        """``volunteer/session``."""
        return f"{self.volunteer}/{self.session}"

    def output(self, kind: str, suffix: str) -> Path:
        """``OUT/<kind>/<volunteer>/<session><suffix>``."""
        return self.out / kind / self.volunteer / f"{self.session}{suffix}"

    def record_path(self, stage: str) -> Path:
        """Return the cache record path of ``stage`` for this session."""
        return self.out / ".cache" / "sessions" / self.volunteer / self.session / f"{stage}.json"

    def load_session(self, mcap_path: Path):
        """Read the session MCAP once per task (:func:`pipeline.store.read_session`)."""
        from pipeline.store import read_session

        key = ("session", str(mcap_path), sha256_file(mcap_path))
        if key not in self.memo:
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

    label = "cohort"

    def map(self, fn: Callable, tasks: list) -> list:
        """``[fn(task) for task in tasks]`` on the run's workers; re-raises a task's error."""
        executor = self.executor if self.executor is not None else Executor("local", jobs=1)
        results: list = [None] * len(tasks)
        for i, outcome in executor.map(fn, tasks):
            if isinstance(outcome, BaseException):
                raise outcome
            results[i] = outcome
        return results

    @property
    def volunteers(self) -> list[str]:
        """The cohort's volunteers, sorted."""
        return sorted({v for v, _ in self.sessions})

    def record_path(self, stage: str) -> Path:
        """Return the cache record path of a cohort stage."""
        return self.out / ".cache" / "cohort" / f"{stage}.json"

    @property
    def summary_path(self) -> Path:
        """Session statuses and the stage times of their outputs: an input of the report."""
        return self.out / ".cache" / "cohort" / "sessions.json"

    def analysis_inputs(self) -> dict[str, Path]:
        """``analysis:<volunteer>/<session>`` -> its analysis.json, for every usable session."""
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
                self.memo[key] = read_json(path)
            docs.append(self.memo[key])
        return docs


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
        reads (the engine checks that none is left, so declared inputs cannot drift from what the
        worker reads) and writes every path of ``out_files``, which are temporary names the
        engine renames afterwards.
    stage_config : callable(params) -> dict
        The slice of the run's parameters (:class:`pipeline.params.Params`) this stage reads
        (JSON-serialisable; enters the cache key). Called once per run, in the submitting
        process.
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


def no_config(params) -> dict:  # noqa: ARG001 - the stage_config signature
    """Return the (empty) config slice of a stage that reads no parameter."""
    return {}


# ingest ------------------------------------------------------------------------------------


def ingest_inputs(ctx: SessionContext) -> dict[str, Path]:
    """session.toml, the optional ../volunteer.toml and every file a trial names."""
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


def ingest_outputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session MCAP."""
    return {"mcap": ctx.output("mcap", ".mcap")}


def ingest_worker(*, ctx, in_files, out_files, config):  # noqa: ARG001 - the worker signature
    """Session folder -> MCAP (:func:`pipeline.ingest.ingest_session`)."""
    from pipeline.ingest import ingest_session

    # ingest_session reads every file the manifest names, which are exactly the declared inputs.
    in_files.clear()
    ingest_session(ctx.manifest, out_files["mcap"])


# analyze -----------------------------------------------------------------------------------


def analyze_config(params) -> dict:
    """Return the analysis parameters that enter the results (conventions excluded)."""
    return {"params": params.to_dict()}


def analyze_inputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session MCAP."""
    return {"mcap": ctx.output("mcap", ".mcap")}


def analyze_outputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session's analysis.json."""
    return {"analysis": ctx.output("analysis", ".json")}


def analyze_worker(*, ctx, in_files, out_files, config) -> dict:
    """MCAP -> analysis.json (:func:`pipeline.analyze.analyze_session`); the failed trials."""
    from pipeline.analyze import analyze_session

    session = ctx.load_session(in_files.pop("mcap"))
    doc = analyze_session(session, params=config["params"])
    out_files["analysis"].write_text(dump_json(doc), encoding="utf-8")
    # The session stays "ok" (its other trials are valid); run.json and the summary name these.
    return {"failed_trials": dict(doc.get("failed_trials") or {})}


# rerun -------------------------------------------------------------------------------------


def rerun_inputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session MCAP and its analysis.json."""
    return {"mcap": ctx.output("mcap", ".mcap"), "analysis": ctx.output("analysis", ".json")}


def rerun_outputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session's Rerun recording."""
    return {"rrd": ctx.output("rerun", ".rrd")}


def rerun_worker(*, ctx, in_files, out_files, config):  # noqa: ARG001 - the worker signature
    """MCAP + analysis.json -> .rrd (:func:`pipeline.viz.rerun.write_session_recording`)."""
    from pipeline.viz.rerun import write_session_recording

    session = ctx.load_session(in_files.pop("mcap"))
    doc = read_json(in_files.pop("analysis"))
    write_session_recording(session, doc, out_files["rrd"])


# figures -----------------------------------------------------------------------------------


def figures_inputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session's analysis.json."""
    return {"analysis": ctx.output("analysis", ".json")}


def figures_outputs(ctx: SessionContext) -> dict[str, Path]:
    """Return the session's figures for its volunteer page (``OUT/figures/.../<session>.json``)."""
    return {"figures": ctx.output("figures", ".json")}


def figures_worker(*, ctx, in_files, out_files, config):  # noqa: ARG001 - the worker signature
    """analysis.json -> the session's figures (:func:`pipeline.report.figures.session_figures`).

    Per session, so that they are cached with the session and rendered on the run's workers;
    the report stage only assembles them.
    """
    from pipeline.report.figures import session_figures_document

    doc = read_json(in_files.pop("analysis"))
    out_files["figures"].write_text(dump_json(session_figures_document(doc)), encoding="utf-8")


# tables ------------------------------------------------------------------------------------


def tables_inputs(ctx: CohortContext) -> dict[str, Path]:
    """Every usable session's analysis.json."""
    return ctx.analysis_inputs()


def tables_outputs(ctx: CohortContext) -> dict[str, Path]:
    """trials.csv, trials.parquet, correlations.csv, trends.csv and groups.csv in ``OUT/tables``."""
    tables = ctx.out / "tables"
    return {
        "trials_csv": tables / "trials.csv",
        "trials_parquet": tables / "trials.parquet",
        "correlations_csv": tables / "correlations.csv",
        "trends_csv": tables / "trends.csv",
        "groups_csv": tables / "groups.csv",
        # the report reads the parquet twins: exact values and text (the CSVs round and
        # neutralise formula-like text for spreadsheets)
        "correlations_parquet": tables / "correlations.parquet",
    }


def cohort_tables(ctx: CohortContext, docs: list[dict]):
    """``(trials_df, corr_df)`` of ``docs``, computed once per run for tables and report."""
    from pipeline.report.tables import correlation_table, trials_table

    key = ("tables", tuple(id(d) for d in docs))
    if key not in ctx.memo:
        ctx.memo[key] = (trials_table(docs), correlation_table(docs))
    return ctx.memo[key]


def tables_worker(*, ctx, in_files, out_files, config):  # noqa: ARG001 - the worker signature
    """analysis.json files -> the cohort tables and statistics (docs/statistics.md)."""
    from pipeline.analysis.cohort import cohort_tables as cohort_statistics
    from pipeline.report.tables import write_csv

    trials, correlations = cohort_tables(ctx, ctx.load_docs(in_files))
    write_csv(trials, out_files["trials_csv"])
    trials.to_parquet(out_files["trials_parquet"], index=False)
    write_csv(correlations, out_files["correlations_csv"])
    # The report reads these and computes none of them.
    trends, groups = cohort_statistics(trials)
    write_csv(trends, out_files["trends_csv"])
    write_csv(groups, out_files["groups_csv"])
    correlations.to_parquet(out_files["correlations_parquet"], index=False)


# report ------------------------------------------------------------------------------------


def report_inputs(ctx: CohortContext) -> dict[str, Path]:
    """Return the cohort tables, every analysis.json and figures file, the session summary."""
    # The index lists failed sessions and the reports print input hashes and stage times: all
    # come from the session summary, which the engine writes before the cohort stages.
    tables = ctx.out / "tables"
    figures = {f"figures:{v}/{s}": ctx.out / "figures" / v / f"{s}.json" for v, s in ctx.sessions}
    return {**ctx.analysis_inputs(), **figures, "sessions": ctx.summary_path,
            "trials": tables / "trials.parquet", "correlations": tables / "correlations.parquet",
            "trends": tables / "trends.csv", "groups": tables / "groups.csv"}


def report_outputs(ctx: CohortContext) -> dict[str, Path]:
    """index.html and cohort.html; volunteer pages are dynamic outputs (see ``output_dir``)."""
    return {name: ctx.out / "reports" / name for name in ("index.html", "cohort.html")}


def report_dir(ctx: CohortContext) -> Path:
    """``OUT/reports``: where the volunteer pages (named by the data) go."""
    return ctx.out / "reports"


def report_worker(*, ctx, in_files, out_files, config):  # noqa: ARG001 - the worker signature
    """Tables, documents and session figures -> index, cohort and volunteer pages.

    Assembly only (:func:`pipeline.report.build_reports` given every piece): the session figures
    come from the figures stage and the statistics from the tables.
    """
    import pandas as pd

    from pipeline.report import build_reports
    from pipeline.report.figures import figures_from_document

    summary = read_json(in_files.pop("sessions"))
    trials = pd.read_parquet(in_files.pop("trials"))
    correlations = pd.read_parquet(in_files.pop("correlations"))
    trends = pd.read_csv(in_files.pop("trends"))
    groups = pd.read_csv(in_files.pop("groups"))
    figures = {}
    for name in sorted(n for n in in_files if n.startswith("figures:")):
        path = in_files.pop(name)
        volunteer, session = name.removeprefix("figures:").split("/", 1)
        figures[(volunteer, session)] = figures_from_document(read_json(path), source=str(path))
    docs = ctx.load_docs(in_files)
    pages = build_reports(docs, trials_df=trials, corr_df=correlations, trends_df=trends,
                          groups_df=groups, figures=figures, run_doc=summary)
    for name, text in pages.items():
        out_files[name].write_text(text, encoding="utf-8")


# --------------------------------------------------------------------------------------------

STAGES: dict[str, Stage] = {
    "ingest": Stage("ingest", "session", inputs=ingest_inputs, outputs=ingest_outputs,
                    worker=ingest_worker, stage_config=no_config),
    "analyze": Stage("analyze", "session", inputs=analyze_inputs, outputs=analyze_outputs,
                     worker=analyze_worker, stage_config=analyze_config),
    "rerun": Stage("rerun", "session", inputs=rerun_inputs, outputs=rerun_outputs,
                   worker=rerun_worker, stage_config=no_config),
    "figures": Stage("figures", "session", inputs=figures_inputs, outputs=figures_outputs,
                     worker=figures_worker, stage_config=no_config),
    "tables": Stage("tables", "cohort", inputs=tables_inputs, outputs=tables_outputs,
                    worker=tables_worker, stage_config=no_config),
    "report": Stage("report", "cohort", inputs=report_inputs, outputs=report_outputs,
                    worker=report_worker, stage_config=no_config, output_dir=report_dir),
}
"""The default stage registry, in execution order."""

SESSION_STAGES = tuple(n for n, s in STAGES.items() if s.scope == "session")
COHORT_STAGES = tuple(n for n, s in STAGES.items() if s.scope == "cohort")
ALL_STAGES = tuple(STAGES)

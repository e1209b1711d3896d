"""Batch orchestration of ``fes run``: stages, caching, failure isolation, executors.

- :mod:`pipeline.run.stages`: one declaration per stage (inputs, outputs, config slice, worker);
- :mod:`pipeline.run.engine`: runs a stage, a session, the cohort, the whole run; ``validate``;
- :mod:`pipeline.run.plan`: which sessions a run processes, which outputs are orphaned;
- :mod:`pipeline.run.record`: session results, ``run.json``, error texts, the summary;
- :mod:`pipeline.run.cache`: content hashes and per-stage cache records;
- :mod:`pipeline.run.executors`: this process, a local process pool, or Dask.

See ``docs/runner.md``.
"""

from pipeline._io import dump_json, read_json, to_jsonable
from pipeline.run.engine import EXECUTORS, ValidateResult, process_session, run, validate
from pipeline.run.record import (
    CachedFailure,
    RunReport,
    SessionResult,
    StageLogEntry,
    UsageError,
    describe_error,
)
from pipeline.run.record import format_summary as _format_summary
from pipeline.run.stages import (
    ALL_STAGES,
    COHORT_STAGES,
    SESSION_STAGES,
    STAGES,
    CohortContext,
    SessionContext,
    Stage,
    StageUnavailable,
)

__all__ = [
    "ALL_STAGES", "COHORT_STAGES", "EXECUTORS", "SESSION_STAGES", "STAGES", "CachedFailure",
    "CohortContext", "RunReport", "SessionContext", "SessionResult", "Stage", "StageLogEntry",
    "StageUnavailable", "UsageError", "ValidateResult", "describe_error", "dump_json",
    "format_summary", "process_session", "read_json", "run", "to_jsonable", "validate",
]


def format_summary(report: RunReport, *, failures_only: bool = False) -> str:
    """Format the run as a plain-text table, stage columns in pipeline order (the CLI prints it)."""
    return _format_summary(report, failures_only=failures_only, stage_order=ALL_STAGES)

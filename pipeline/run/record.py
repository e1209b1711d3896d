"""What a run did: per-stage log entries, session results, the run record (``run.json``).

Also the one place an exception becomes the text stored in ``run.json``
(:func:`describe_error`) and the plain-text summary the CLI prints (:func:`format_summary`).
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from pipeline.errors import FormatError, ManifestError
from pipeline.run.cache import MissingInput

_PACKAGE_DIR = Path(__file__).resolve().parent.parent


class UsageError(Exception):
    """A problem with the command line or ``ROOT``/``OUT`` (``fes`` exits with status 2)."""


class CachedFailure(Exception):
    """A stage failed before on the same inputs; ``str()`` is the stored error text."""


@dataclass(frozen=True)
class StageLogEntry:
    """What happened to one stage of one session (or of the cohort) in this run."""

    stage: str
    action: str  # "ran" | "skipped" | "failed" | "pending"
    reason: str
    seconds: float

    def to_dict(self) -> dict:
        """Return the ``log`` entry of ``run.json``."""
        return {"stage": self.stage, "action": self.action, "reason": self.reason,
                "seconds": round(self.seconds, 3)}


@dataclass
class SessionResult:
    """One ``run.json`` session entry (DESIGN.md section 5, plus ``log``, ``warnings``...).

    ``failed_trials`` maps a trial id to the reason it could not be analysed: the session is
    still ``ok`` (its other trials are valid), but the summary and ``run.json`` show it.
    ``removed`` lists the outputs deleted because they no longer describe the inputs.
    """

    volunteer: str
    session: str
    path: str
    status: str  # ok | failed | skipped
    error: str | None = None
    stages: dict[str, float] = field(default_factory=dict)
    input_hash: str | None = None
    log: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    failed_trials: dict[str, str] = field(default_factory=dict)
    removed: list[str] = field(default_factory=list)
    traceback: list[str] | None = None
    pending: bool = False  # dry check only: some stage needs to run

    @property
    def label(self) -> str:
        """``volunteer/session``."""
        return f"{self.volunteer}/{self.session}"

    def to_dict(self) -> dict:
        """Return the ``run.json`` entry."""
        doc = {
            "volunteer": self.volunteer, "session": self.session, "path": self.path,
            "status": self.status, "error": self.error,
            "stages": {k: round(v, 3) for k, v in self.stages.items()},
            "input_hash": self.input_hash, "log": self.log, "warnings": self.warnings,
            "failed_trials": self.failed_trials,
        }
        if self.removed:
            doc["removed"] = self.removed
        if self.traceback:
            doc["traceback"] = self.traceback
        return doc

    def status_text(self) -> str:
        """``ok``, or ``ok, 1 trial failed: t03: stimulation never starts``."""
        if not self.failed_trials or self.status == "failed":
            return self.status
        n = len(self.failed_trials)
        first = ", ".join(f"{t}: {why}" for t, why in self.failed_trials.items())
        return f"{self.status}, {n} trial{'s' if n > 1 else ''} failed: {first}"


@dataclass
class RunReport:
    """What :func:`pipeline.run.run` did.

    Attributes
    ----------
    sessions : list of SessionResult
        Sorted by volunteer, session.
    cohort : dict of str to dict
        Cohort stage name -> ``{"action", "reason", "seconds", "error"}``.
    run_json : Path
        Where the record was written.
    removed : list of str
        Outputs of sessions no longer in ROOT, deleted by this run.
    """

    started: str
    finished: str
    sessions: list[SessionResult]
    cohort: dict[str, dict]
    run_json: Path
    out: Path
    removed: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[SessionResult]:
        """The failed sessions."""
        return [s for s in self.sessions if s.status == "failed"]

    @property
    def failed_trials(self) -> int:
        """How many trials of otherwise successful sessions could not be analysed."""
        return sum(len(s.failed_trials) for s in self.sessions if s.status != "failed")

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


def describe_error(exc: BaseException) -> tuple[str, list[str]]:
    """Return the ``run.json`` text of an error and the project frames of its traceback.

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
    if isinstance(exc, FormatError | ManifestError | CachedFailure | MissingInput):
        return str(exc), lines
    text = f"{type(exc).__name__}: {exc}"
    # The runner's own frames say nothing about the cause: prefer the deepest frame outside it.
    own = _PACKAGE_DIR / "run"
    inner = [f for f in frames if not Path(f.filename).resolve().is_relative_to(own)] or frames
    if inner:
        f = inner[-1]
        where = Path(f.filename).resolve().relative_to(_PACKAGE_DIR.parent).as_posix()
        text += f" (at {where}:{f.lineno} in {f.name})"
    return text, lines


_VERSIONED = ("numpy", "scipy", "pandas", "pyarrow", "control", "filterpy", "mcap", "rerun-sdk",
              "jinja2", "matplotlib", "dask", "distributed")


def versions() -> dict[str, str | None]:
    """Python and the installed versions of the libraries the results depend on."""
    import platform
    from importlib import metadata

    found: dict[str, str | None] = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def now() -> str:
    """Return the current UTC time, ISO 8601 to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def _table(rows: list[list[str]]) -> list[str]:
    """Left-aligned columns; the last column is not padded."""
    if len(rows) < 2:
        return []
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]
    return ["  ".join(v.ljust(w) for v, w in zip(r[:-1], widths, strict=True))
            + ("  " + r[-1] if r[-1] else "") for r in rows]


def format_summary(report: RunReport, *, failures_only: bool = False,
                   stage_order: tuple[str, ...] = ()) -> str:
    """Format the run as a plain-text table (the CLI prints it on stderr)."""
    names = sorted({n for s in report.sessions for n in s.stages},
                   key=lambda n: stage_order.index(n) if n in stage_order else len(stage_order))
    rows = [["volunteer", "session", "status", *names, "error"]]
    for s in report.sessions:
        if failures_only and s.status != "failed" and not s.failed_trials:
            continue
        rows.append([s.volunteer, s.session, s.status_text(),
                     *[f"{s.stages[n]:.2f}s" if n in s.stages else "-" for n in names],
                     s.error or ""])
    lines = _table(rows)
    for name, c in report.cohort.items():
        if failures_only and c["action"] != "failed":
            continue
        lines.append(f"cohort {name}: {c['action']} ({c['seconds']:.2f}s)"
                     + (f": {c['error']}" if c.get("error") else ""))
    if report.removed:
        lines.append(f"removed {len(report.removed)} output(s) of sessions no longer in ROOT")
    counts = {k: sum(s.status == k for s in report.sessions) for k in ("ok", "skipped", "failed")}
    trials = report.failed_trials
    lines.append(f"{len(report.sessions)} session(s): {counts['ok']} ok, {counts['skipped']} "
                 f"unchanged (skipped), {counts['failed']} failed"
                 + (f"; warning: {trials} trial(s) could not be analysed" if trials else "")
                 + f"; record: {report.run_json}")
    return "\n".join(lines)

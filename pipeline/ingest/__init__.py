"""Ingest: session folder -> one lossless MCAP (DESIGN.md sections 3 and 4).

:func:`ingest_session` parses every file of a session with the format readers, measures the
burst envelope of every mapped scope channel (:mod:`.envelope`), aligns each capture with its
log (:mod:`.align`) and writes the MCAP (:mod:`.writer`). :func:`check_session` does the same
without writing (``fes validate``).

Trial start times: a trial's ``start`` from the manifest when given (naive, taken as UTC), else
the trials are laid end to end in manifest order from 09:00 of the session date, each one
starting :data:`TRIAL_GAP_S` after the previous trial's last log row.
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import FormatError, ManifestError
from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv
from pipeline.ingest.scope import read_scope
from pipeline.ingest.tektronix import read_tektronix_csv

if TYPE_CHECKING:
    from pipeline.session import SessionManifest

__all__ = ["IngestReport", "TrialReport", "check_session", "ingest_session",
           "read_controller_log", "read_rohde_schwarz_csv", "read_scope", "read_tektronix_csv"]

logger = logging.getLogger("pipeline.ingest")

#: Gap between the last log row of a trial and the start of the next when starts are not given.
TRIAL_GAP_S = 60.0
#: Wall-clock time of the first trial when the manifest gives no start.
DAY_START = _dt.time(9, 0)
_EPOCH = _dt.datetime(1970, 1, 1)


@dataclass(frozen=True)
class TrialReport:
    """What was ingested for one trial.

    Attributes
    ----------
    id : str
    n_rows : int
        Controller-log rows (all written to ``/joint/angle``).
    start_ns, end_ns : int
        Wall clock of t = 0 and of the last log row, ns since the Unix epoch.
    n_bursts : dict of str to int
        Bursts found per mapped scope channel (0 = silent channel).
    alignment_offset_s, alignment_residual_s : float or None
        The capture's clock offset (add to capture time) and the RMS on/off-transition
        mismatch after alignment, seconds; None without a capture or when not measurable.
    alignment_method : str
        ``onset+xcorr``, ``onset``, ``none``, or ``""`` without a capture.
    """

    id: str
    n_rows: int
    start_ns: int
    end_ns: int
    n_bursts: dict[str, int] = field(default_factory=dict)
    alignment_offset_s: float | None = None
    alignment_residual_s: float | None = None
    alignment_method: str = ""


@dataclass(frozen=True)
class IngestReport:
    """Result of ingesting (or checking) one session.

    Attributes
    ----------
    session : str
        Session folder name.
    volunteer : str
    manifest : Path
        The ``session.toml``.
    out_path : Path or None
        The MCAP written; None for :func:`check_session`.
    trials : tuple of TrialReport
        In manifest order.
    warnings : tuple of str
        Every data-quality warning (``file[:line]: message``, the file relative to the session
        folder), as written to ``/events``.
    messages : dict of str to int
        Messages per topic (empty for :func:`check_session`).
    """

    session: str
    volunteer: str
    manifest: Path
    out_path: Path | None
    trials: tuple[TrialReport, ...]
    warnings: tuple[str, ...] = ()
    messages: dict[str, int] = field(default_factory=dict)

    def __post_init__(self):
        if self.out_path is None and self.messages:
            raise ValueError("IngestReport.messages must be empty when nothing was written")


def ingest_session(manifest: SessionManifest, out_path: str | Path) -> IngestReport:
    """Parse, measure and align every trial of a session and write its MCAP atomically.

    Parameters
    ----------
    manifest : SessionManifest
        From :func:`pipeline.session.read_manifest`.
    out_path : str or Path
        The ``.mcap`` to write (its folder is created). On any error nothing is left there.

    Returns
    -------
    IngestReport

    Raises
    ------
    FormatError
        A log or capture does not follow its format (``file:line: message``).
    ManifestError
        The manifest names a scope channel the capture does not have.
    """
    from pipeline.ingest.writer import write_session

    trials = _prepare(manifest)
    out_path = Path(out_path)
    messages = write_session(out_path, manifest, trials)
    logger.info("%s: wrote %s (%d messages)", manifest.name, out_path, sum(messages.values()))
    return _report(manifest, trials, out_path, messages)


def check_session(manifest: SessionManifest) -> IngestReport:
    """Everything :func:`ingest_session` does except writing (``fes validate``).

    Parameters
    ----------
    manifest : SessionManifest

    Returns
    -------
    IngestReport
        With ``out_path=None``.
    """
    return _report(manifest, _prepare(manifest), None, {})


def _prepare(manifest: SessionManifest) -> list:
    # Readers are imported here, not at module level, so that importing pipeline.ingest (and
    # its model) stays cheap and does not depend on every reader module.
    from pipeline.ingest.align import align_capture
    from pipeline.ingest.controller_log import read_controller_log
    from pipeline.ingest.envelope import burst_envelope
    from pipeline.ingest.scope import read_scope
    from pipeline.ingest.writer import TrialData

    burst_hz = float(manifest.stimulator["burst_hz"])
    cursor_ns = _to_ns(_dt.datetime.combine(manifest.date, DAY_START))
    trials = []
    for index, tm in enumerate(manifest.trials):
        trial_log = read_controller_log(tm.log, manifest.log_format, manifest.goniometer)
        _check_finite(trial_log)
        start_ns = _to_ns(tm.start) if tm.start is not None else cursor_ns
        capture, envelopes, alignment = None, {}, None
        if tm.scope is not None:
            capture = read_scope(tm.scope.file, tm.scope.format)
            missing = [ch for ch in tm.scope.channels if ch not in capture.channels]
            if missing:
                raise ManifestError(
                    manifest.path, f"trials[{index}].scope.channels.{_key_part(missing[0])}",
                    f"channel {missing[0]!r} is not in {capture.path.name!r} "
                    f"(it has {', '.join(map(repr, capture.channels))})")
            t_s = capture.time_s()
            for name in tm.scope.channels:
                ch = capture.channels[name]
                envelopes[name] = burst_envelope(t_s, ch.vmin, ch.vmax, burst_hz=burst_hz)
            alignment = align_capture(trial_log, envelopes[tm.agonist_channel], burst_hz=burst_hz)
        trial = TrialData(tm, trial_log, capture, envelopes, alignment, start_ns)
        trials.append(trial)
        cursor_ns = trial.end_ns + round(TRIAL_GAP_S * 1e9)
    return trials


def _key_part(name: str) -> str:
    """Return a manifest key as shown in a message (file content: quoted unless plain)."""
    return name if name.isprintable() and len(name) <= 40 else repr(name[:40])


def _check_finite(trial_log) -> None:
    for name in ("t_s", "angle_deg", "command_vpp"):
        bad = np.flatnonzero(~np.isfinite(getattr(trial_log, name)))
        if bad.size:
            raise FormatError(trial_log.path, int(trial_log.line[bad[0]]),
                              f"{name} is not a finite number; expected a number")


def _to_ns(moment: _dt.datetime) -> int:
    """Naive datetime (UTC) to integer ns since the Unix epoch, exactly."""
    return (moment - _EPOCH) // _dt.timedelta(microseconds=1) * 1000


def _report(manifest: SessionManifest, trials: list, out_path: Path | None, messages: dict) -> IngestReport:
    from pipeline.ingest.writer import LEVELS, trial_events

    warnings = []
    reports = []
    for t in trials:
        for e in trial_events(t, manifest.folder):
            if e.level >= LEVELS["warning"]:
                warnings.append(e.message)
                logger.warning("%s/%s: %s", manifest.name, t.id, e.message)
        al = t.alignment
        reports.append(TrialReport(
            id=t.id, n_rows=t.log.n_rows, start_ns=t.start_ns, end_ns=t.end_ns,
            n_bursts={ch: e.n_bursts for ch, e in t.envelopes.items()},
            alignment_offset_s=al.offset_s if al else None,
            alignment_residual_s=al.residual_s if al else None,
            alignment_method=al.method if al else ""))
    return IngestReport(session=manifest.name, volunteer=manifest.volunteer,
                        manifest=Path(manifest.path), out_path=out_path, trials=tuple(reports),
                        warnings=tuple(warnings), messages=messages)

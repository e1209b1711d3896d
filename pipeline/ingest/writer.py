"""Write one session MCAP (DESIGN.md section 4).

Layout: every channel is ``message_encoding="json"`` with a ``jsonschema`` schema loaded from
``schemas/<name>.json``; every message carries ``"trial"``; ``log_time`` (= ``publish_time``) is
the wall clock of the sample in ns, ``start_ns + t_s * 1e9``, where ``start_ns`` is the trial's
start on the session date. Messages are written in ``log_time`` order (so per channel too),
in zstd chunks.

========================  ====================  ===================================================
topic                     schema                one message per
========================  ====================  ===================================================
``/joint/angle``          fes.JointAngle        log row: ``t_s, angle_deg, raw`` (ADC count or null)
``/stim/command``         fes.StimCommand       log row: ``t_s, agonist_vpp, antagonist_vpp, on``
``/controller/setpoint``  fes.Setpoint          log row: ``t_s, target_deg``
``/stim/<muscle>/vpp``    fes.StimEnvelope      measured burst: ``t_s, vpp, channel``
``/scope/<channel>``      fes.WaveformBlock     <= 4096 raw values: ``t0_s, dt_s, unit, samples``
``/events``               foxglove.Log          trial start/end, stimulation on/off, warnings
========================  ====================  ===================================================

A silent scope channel is a warning event when its muscle is one the trial stimulates (or not a
known muscle), and an info event when the trial leaves it unstimulated (the hamstrings channel
of a quadriceps-only trial, DESIGN.md section 3): :func:`silence_expected`.

Metadata ``session`` and ``trial:<id>`` (values are strings; non-strings JSON-encoded, see
:data:`pipeline.constants.SESSION_STRING_KEYS` and ``TRIAL_STRING_KEYS``), and every raw input attached byte for
byte. ``trial:<id>`` also holds ``envelope_detection``: per channel the burst detection
threshold, noise level and spread, resolution, isolated bursts dropped and the settings used
(:class:`~pipeline.ingest.envelope.Envelope`). Serialisation builds the JSON text of a whole
column at once from ``repr`` of its floats (shortest round-trip form, so values read back
bit-identical) instead of one ``json.dumps`` per message.

The file is reproducible: its bytes depend only on the input files' bytes and the tool version
(the result cache and the crash-safety checks compare outputs). Every time in it comes from the
data (attachments carry their trial's start, never a file mtime), file names are relative to the
session folder, and record order follows the manifest and the data.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from pipeline import __version__
from pipeline._io import atomic_path
from pipeline._resources import load_schema
from pipeline.constants import (
    KNOWN_MUSCLES,
    MCAP_SCHEMA,
    SESSION_RECORD,
    SESSION_STRING_KEYS,
    STIMULATED,
    TOPIC_ANGLE,
    TOPIC_COMMAND,
    TOPIC_EVENTS,
    TOPIC_SETPOINT,
    TRIAL_STRING_KEYS,
    envelope_topic,
    normalise_muscle,
    scope_topic,
    trial_record,
)
from pipeline.ingest.align import Alignment, stimulation_on
from pipeline.ingest.envelope import Envelope
from pipeline.ingest.model import ControllerLog, ScopeCapture
from pipeline.session import SessionManifest, TrialManifest

__all__ = ["BLOCK_VALUES", "Event", "TrialData", "silence_expected", "trial_events",
           "write_session"]

#: Most raw values in one ``/scope/<channel>`` message (even, so peak-detect pairs never split).
BLOCK_VALUES = 4096
LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}
_MEDIA_TYPES = {".toml": "application/toml", ".tsv": "text/tab-separated-values"}
_dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
_LOCATED = re.compile(r"^(?P<file>.+?):(?P<line>\d+): (?P<message>.*)$", re.S)


@dataclass(frozen=True)
class TrialData:
    """One trial, parsed, measured and aligned: what the writer turns into messages.

    Attributes
    ----------
    manifest : TrialManifest
        The ``[[trials]]`` entry (``pipeline.session``).
    log : ControllerLog
        The parsed controller log.
    capture : ScopeCapture or None
        The parsed capture, when the trial has one.
    envelopes : dict of str to Envelope
        Per mapped scope channel (``CH1``), its bursts on the capture clock.
    alignment : Alignment or None
        None when the trial has no capture.
    start_ns : int
        Wall clock of the trial's t = 0, ns since the Unix epoch (UTC).
    """

    manifest: TrialManifest
    log: ControllerLog
    capture: ScopeCapture | None
    envelopes: dict[str, Envelope]
    alignment: Alignment | None
    start_ns: int

    def __post_init__(self):
        if self.start_ns < 0:
            raise ValueError(f"TrialData.start_ns must be >= 0, got {self.start_ns}")
        if (self.capture is None) != (self.alignment is None):
            raise ValueError("TrialData needs an alignment exactly when it has a capture")

    @property
    def id(self) -> str:
        """The trial id."""
        return self.manifest.id

    @property
    def offset_s(self) -> float:
        """Capture-to-trial clock offset used for placement (0 when it could not be aligned)."""
        if self.alignment is None or self.alignment.offset_s is None:
            return 0.0
        return self.alignment.offset_s

    @property
    def end_ns(self) -> int:
        """Wall clock of the last log row, ns since the Unix epoch."""
        return self.start_ns + _ns(self.log.t_s[-1])


@dataclass(frozen=True)
class Event:
    """One ``/events`` message (foxglove.Log) before serialisation."""

    t_s: float
    level: int
    name: str
    message: str
    file: str = ""
    line: int = 0


def trial_events(trial: TrialData, folder: Path) -> list[Event]:
    """Trial start/end, stimulation on/off and every warning of a trial, in time order.

    Parameters
    ----------
    trial : TrialData
    folder : Path
        The session folder (file names in events are relative to it).
    """
    log = trial.log
    t = log.t_s
    log_file = _rel(log.path, folder)
    events = [Event(float(t[0]), LEVELS["info"], "trial_start", f"trial {trial.id} starts"),
              Event(float(t[-1]), LEVELS["info"], "trial_end", f"trial {trial.id} ends")]
    step = np.diff(stimulation_on(log).astype(np.int8), prepend=0, append=0)
    for i in np.flatnonzero(step[:-1] > 0):
        events.append(Event(float(t[i]), LEVELS["info"], "stim_on", "stimulation on", log_file,
                            int(log.line[i])))
    for i in np.flatnonzero(step[1:-1] < 0) + 1:
        events.append(Event(float(t[i]), LEVELS["info"], "stim_off", "stimulation off", log_file,
                            int(log.line[i])))
    if step[-1] < 0:
        line = int(log.line[-1])
        events.append(Event(float(t[-1]), LEVELS["warning"], "stim_off",
                            f"{log_file}:{line}: stimulation still on at the last log row",
                            log_file, line))
    for text in log.warnings:
        events.append(_located(text, "parser", float(t[0]), folder, log))
    for text in log.notes:
        events.append(_located(text, "parser", float(t[0]), folder, log, LEVELS["info"]))
    if trial.capture is not None:
        scope = _rel(trial.capture.path, folder)
        for text in trial.capture.warnings:
            events.append(_located(text, "parser", float(t[0]), folder, None))
        for text in trial.capture.notes:
            events.append(_located(text, "parser", float(t[0]), folder, None, LEVELS["info"]))
        code = trial.manifest.muscles
        for channel, env in trial.envelopes.items():
            muscle = trial.manifest.scope.channels[channel]
            for text in env.warnings:
                if env.n_bursts == 0 and silence_expected(muscle, code):
                    events.append(Event(float(t[0]), LEVELS["info"], "envelope",
                                        f"{scope}: channel {channel}: {text} (expected: a "
                                        f"{code!r} trial does not stimulate the {muscle})", scope))
                else:
                    events.append(Event(float(t[0]), LEVELS["warning"], "envelope",
                                        f"{scope}: channel {channel} ({muscle}): {text}", scope))
        for text in trial.alignment.warnings:
            events.append(Event(float(t[0]), LEVELS["warning"], "alignment", f"{scope}: {text}",
                                scope))
    return sorted(events, key=lambda e: e.t_s)


def silence_expected(muscle: str, muscles: str) -> bool:
    """Whether a channel of ``muscle`` may be silent in a trial stimulating ``muscles``.

    Only a known muscle that the trial's ``muscles`` code does not stimulate (the hamstrings
    channel of a ``q`` trial) may be silent; the agonist, any stimulated muscle, a muscle name
    not in :data:`pipeline.constants.STIMULATED` or an unknown code make silence a data-quality warning.
    """
    name = normalise_muscle(muscle)
    return muscles in STIMULATED and name in KNOWN_MUSCLES and name not in STIMULATED[muscles]


def write_session(out_path: str | os.PathLike, manifest: SessionManifest,
                  trials: list[TrialData]) -> dict[str, int]:
    """Write the session MCAP atomically (temporary name in the target folder, then rename).

    Parameters
    ----------
    out_path : path-like
        The ``.mcap`` to create or replace. Nothing else is written; on any error the temporary
        file is removed and ``out_path`` is left as it was.
    manifest : SessionManifest
        The session (``pipeline.session``).
    trials : list of TrialData
        In manifest order.

    Returns
    -------
    dict of str to int
        Messages written per topic.
    """
    with atomic_path(out_path) as tmp, open(tmp, "wb") as fh:
        counts = _write(fh, manifest, trials)
        fh.flush()
        os.fsync(fh.fileno())
    return counts


# ----------------------------------------------------------------------------- writing
class _Channels:
    """Registers each schema and topic once, on first use."""

    def __init__(self, writer: Writer):
        self._writer = writer
        self._schemas: dict[str, int] = {}
        self.ids: dict[str, int] = {}

    def id(self, topic: str, schema_name: str, metadata: dict[str, str]) -> int:
        if topic not in self.ids:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema",
                    data=json.dumps(load_schema(schema_name)).encode())
            self.ids[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[schema_name],
                metadata=metadata)
        return self.ids[topic]


def _write(fh, manifest: SessionManifest, trials: list[TrialData]) -> dict[str, int]:
    writer = Writer(fh, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"fes-pipeline {__version__}")
    channels = _Channels(writer)
    ids, times, datas, windows = [], [], [], {}
    for trial in trials:
        first = last = trial.start_ns
        for topic, schema, meta, log_time, data in _trial_messages(trial, manifest.folder):
            ids.append(np.full(len(data), channels.id(topic, schema, meta), dtype=np.int64))
            times.append(log_time)
            datas.extend(data)
            if log_time.size:
                first, last = min(first, int(log_time.min())), max(last, int(log_time.max()))
        windows[trial.id] = (first, last)
    channel = np.concatenate(ids) if ids else np.empty(0, np.int64)
    log_time = np.concatenate(times) if times else np.empty(0, np.int64)
    if log_time.size and log_time.min() < 0:
        raise ValueError("a message would have a negative log_time: trial starts before 1970?")
    order = np.argsort(log_time, kind="stable")
    add = writer.add_message
    for cid, ns, i in zip(channel[order].tolist(), log_time[order].tolist(), order.tolist(), strict=True):
        add(channel_id=cid, log_time=ns, data=datas[i], publish_time=ns)

    writer.add_metadata(SESSION_RECORD, _session_metadata(manifest, trials))
    for trial in trials:
        writer.add_metadata(trial_record(trial.id),
                            _trial_metadata(trial, manifest.folder, windows[trial.id]))
    attached = set()
    for path, ns in _raw_inputs(manifest, trials):
        if path in attached:
            continue
        attached.add(path)
        # Both times come from the data, never from the file system (mtimes change when a
        # folder is copied): the MCAP bytes depend only on the input bytes and the tool version.
        writer.add_attachment(create_time=ns, log_time=ns, name=_rel(path, manifest.folder),
                              media_type=_MEDIA_TYPES.get(path.suffix.lower(), "text/csv"),
                              data=path.read_bytes())
    writer.finish()
    names = {cid: topic for topic, cid in channels.ids.items()}
    counts = np.bincount(channel, minlength=max(names, default=0) + 1)
    return {names[cid]: int(counts[cid]) for cid in sorted(names)}


def _trial_messages(trial: TrialData, folder: Path):
    """(topic, schema, channel metadata, log_time ns array, list of JSON bytes) per topic."""
    log = trial.log
    head = '{"trial":' + json.dumps(trial.id)
    t = _num(log.t_s)
    log_time = trial.start_ns + _ns(log.t_s)
    raw = _num(log.angle_raw) if log.angle_raw is not None else ["null"] * log.n_rows
    yield (TOPIC_ANGLE, "fes.JointAngle", {"unit": "deg"}, log_time, _encode(
        f'{head},"t_s":{a},"angle_deg":{b},"raw":{c}}}'
        for a, b, c in zip(t, _num(log.angle_deg), raw, strict=True)))

    antagonist = _antagonist(trial)
    on = np.where(stimulation_on(log), "true", "false").tolist()
    yield (TOPIC_COMMAND, "fes.StimCommand", {"unit": "Vpp"}, log_time, _encode(
        f'{head},"t_s":{a},"agonist_vpp":{b},"antagonist_vpp":{c},"on":{d}}}'
        for a, b, c, d in zip(t, _num(log.command_vpp), _num(antagonist), on, strict=True)))

    setpoint = _setpoint(trial)
    if setpoint is not None:
        yield (TOPIC_SETPOINT, "fes.Setpoint", {"unit": "deg"}, log_time, _encode(
            f'{head},"t_s":{a},"target_deg":{b}}}' for a, b in zip(t, _num(setpoint), strict=True)))

    if trial.capture is not None:
        offset = trial.offset_s
        muscles = trial.manifest.scope.channels
        for name, env in trial.envelopes.items():
            if env.n_bursts == 0:
                continue
            t_trial = env.t_s + offset
            ch = json.dumps(name)
            yield (envelope_topic(muscles[name]), "fes.StimEnvelope", {"unit": "Vpp"},
                   trial.start_ns + _ns(t_trial), _encode(
                       f'{head},"t_s":{a},"vpp":{b},"channel":{ch}}}'
                       for a, b in zip(_num(t_trial), _num(env.vpp), strict=True)))
        cap = trial.capture
        per_time = 2 if cap.peak_detect else 1
        for name, channel in cap.channels.items():
            values = channel.samples
            starts = np.arange(0, values.size, BLOCK_VALUES)
            t0 = cap.t0_s + offset + cap.dt_s * (starts // per_time)
            # json.dumps of a plain list of floats runs its repr loop in C: the fastest exact
            # text for the bulk of the file (ingest has checked that every value is finite).
            plain = values.tolist()
            tail = (f',"dt_s":{cap.dt_s!r},"unit":{json.dumps(channel.unit)},'
                    f'"peak_detect":{"true" if cap.peak_detect else "false"},"samples":')
            yield (scope_topic(name), "fes.WaveformBlock", {"unit": channel.unit},
                   trial.start_ns + _ns(t0), _encode(
                       f'{head},"t0_s":{a}{tail}{_dumps(plain[i:i + BLOCK_VALUES])}}}'
                       for a, i in zip(_num(t0), starts.tolist(), strict=True)))

    events = trial_events(trial, folder)
    ev_t = np.array([e.t_s for e in events])
    ev_ns = trial.start_ns + _ns(ev_t)
    yield (TOPIC_EVENTS, "foxglove.Log", {}, ev_ns, [json.dumps({
        "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
        "level": e.level, "message": e.message, "name": e.name, "file": e.file, "line": e.line,
        "trial": trial.id, "t_s": e.t_s}).encode() for e, ns in zip(events, ev_ns.tolist(), strict=True)])


def _antagonist(trial: TrialData) -> np.ndarray:
    """Commanded antagonist Vpp: the log's column, else ``antagonist_ratio`` x agonist."""
    if trial.log.antagonist_vpp is not None:
        return trial.log.antagonist_vpp
    return trial.manifest.antagonist_ratio * trial.log.command_vpp


def _setpoint(trial: TrialData) -> np.ndarray | None:
    """Setpoint per row: the log's column, else the manifest's target (None when neither)."""
    if trial.log.setpoint_deg is not None:
        return trial.log.setpoint_deg
    if trial.manifest.target_deg is not None:
        return np.full(trial.log.n_rows, float(trial.manifest.target_deg))
    return None


def _session_metadata(manifest: SessionManifest, trials: list[TrialData]) -> dict[str, str]:
    return _as_strings({
        "schema": MCAP_SCHEMA, "volunteer": manifest.volunteer, "session": manifest.name,
        "date": manifest.date.isoformat(), "side": manifest.side, "joint": manifest.joint,
        "condition": manifest.condition or "", "stimulator": manifest.stimulator,
        "log_format": manifest.log_format, "goniometer": manifest.goniometer,
        "volunteer_info": manifest.volunteer_info, "tool_version": __version__,
        "trials": [t.id for t in trials],
    }, SESSION_STRING_KEYS)


def _trial_metadata(trial: TrialData, folder: Path, window: tuple[int, int]) -> dict[str, str]:
    """Build the ``trial:<id>`` metadata record.

    ``window``: log_time of the trial's first and last message (the capture may extend past
    ``start_ns``/``end_ns``), so a reader can fetch one trial by time range.
    """
    m = trial.manifest
    al = trial.alignment
    values = {
        "id": m.id, "kind": m.kind, "muscles": m.muscles, "controller": m.controller,
        "target_deg": m.target_deg, "antagonist_ratio": m.antagonist_ratio,
        "hamstring_ratio": m.antagonist_ratio, "start_ns": trial.start_ns,
        "end_ns": trial.end_ns, "first_ns": window[0], "last_ns": window[1],
        "n_rows": trial.log.n_rows,
        "log_file": _rel(m.log, folder),
        "scope_file": _rel(m.scope.file, folder) if m.scope else "",
        "scope_format": m.scope.format if m.scope else "",
        "capture_format": trial.capture.format if trial.capture else "",
        "channels": dict(m.scope.channels) if m.scope else {},
        "antagonist_source": "log" if trial.log.antagonist_vpp is not None else "antagonist_ratio",
        "setpoint_source": ("log" if trial.log.setpoint_deg is not None
                            else "target_deg" if m.target_deg is not None else "none"),
        "alignment_offset_s": al.offset_s if al else None,
        "alignment_residual_s": al.residual_s if al else None,
        "alignment_method": al.method if al else "",
        "alignment_residual_vpp": al.residual_vpp if al else None,
        "alignment_correlation": al.correlation if al else None,
        "alignment_scale": al.scale if al else None,
        "alignment_reasons": al.reasons if al else {"offset_s": "the trial has no capture"},
        "alignment_params": al.params if al else {},
        "log_dialect": {"sep": trial.log.sep, "decimal": trial.log.decimal},
        "n_bursts": {ch: env.n_bursts for ch, env in trial.envelopes.items()},
        "envelope_detection": {ch: {
            "detect_v": env.detect_v, "noise_level_v": env.noise_level_v, "noise_v": env.noise_v,
            "resolution_v": env.resolution_v, "n_isolated": env.n_isolated, "params": env.params}
            for ch, env in trial.envelopes.items()},
    }
    return _as_strings(values, TRIAL_STRING_KEYS)


def _as_strings(values: dict, string_keys: frozenset) -> dict[str, str]:
    return {k: (v if k in string_keys else json.dumps(v, allow_nan=False))
            for k, v in values.items()}


def _raw_inputs(manifest: SessionManifest, trials: list[TrialData]) -> list[tuple[Path, int]]:
    """List every raw input with its attachment time.

    A trial's files at the trial's start, the session's own files at the first trial's start (0
    for a session without trials).
    """
    session_ns = min((t.start_ns for t in trials), default=0)
    paths = [(Path(manifest.path), session_ns)]
    volunteer = Path(manifest.folder).parent / "volunteer.toml"
    if manifest.volunteer_info and volunteer.is_file():
        paths.append((volunteer, session_ns))
    for trial in trials:
        paths.append((Path(trial.manifest.log), trial.start_ns))
        if trial.manifest.scope is not None:
            paths.append((Path(trial.manifest.scope.file), trial.start_ns))
    return paths


# ----------------------------------------------------------------------------- helpers
def _ns(t_s) -> np.ndarray | int:
    """Seconds to integer nanoseconds (rounded)."""
    ns = np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)
    return int(ns) if ns.ndim == 0 else ns


def _num(values) -> list[str]:
    """JSON number text of every value (shortest round-trip repr); non-finite become null."""
    values = np.asarray(values, dtype=float)
    text = list(map(repr, values.tolist()))
    for i in np.flatnonzero(~np.isfinite(values)).tolist():
        text[i] = "null"
    return text


def _encode(strings) -> list[bytes]:
    return [s.encode() for s in strings]


def _rel(path, folder: Path) -> str:
    """Path relative to the session folder (POSIX), or its name when outside it."""
    path = Path(path)
    try:
        return path.resolve().relative_to(Path(folder).resolve()).as_posix()
    except ValueError:
        return path.name


def _located(text: str, name: str, t_s: float, folder: Path, log: ControllerLog | None,
             level: int = LEVELS["warning"]) -> Event:
    """Make an event from a ``file:line: message`` warning, at its log row's time if it has one.

    The message names the file relative to the session folder: readers put the absolute path
    in their warnings, which would make the MCAP depend on where the folder lies.
    """
    m = _LOCATED.match(text)
    if m is None:
        return Event(t_s, level, name, text)
    line = int(m["line"])
    if log is not None:
        row = np.searchsorted(log.line, line)
        if row < log.n_rows and log.line[row] == line:
            t_s = float(log.t_s[row])
    file = _rel(m["file"], folder)
    return Event(t_s, level, name, f"{file}:{line}: {m['message']}", file, line)


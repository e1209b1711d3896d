"""Rerun recordings of a session: every signal and event of every trial on one timeline.

One ``.rrd`` per session (``OUT/rerun/<volunteer>/<session>.rrd``), written through a
:class:`rerun.RecordingStream` object (never the global stream) with bulk ``send_columns``
calls, one per entity, and a default blueprint. rerun-sdk 0.41 names: ``rr.Scalars``,
``rr.SeriesLines``, ``rr.SeriesPoints``, ``rr.TimeColumn``.

Timeline ``session_time`` (a duration, seconds) counts from the start of the session's first
trial: trial ``k`` sits at ``(start_ns[k] - start_ns[0]) / 1e9`` plus its own trial clock, so the
trials follow each other as they were recorded. Entities:

``/joint/angle/raw``, ``/joint/angle/setpoint``
    The controller log's angle (deg, as logged) and the controller's target.
``/joint/angle/smoothed``
    The Kalman-smoothed angle on the same (absolute) scale, when analysis.json gives the
    trial's pre-stimulus ``baseline_deg``.
``/analysis/angle_from_baseline/{measured,smoothed,target,replay_recorded,replay_recommended}``
    The onset-aligned analysis trajectories (deg relative to the pre-stimulus baseline).
``/analysis/angle_from_baseline/markers/{stim_onset,movement_onset,first_passage,settling_held,settling}``
    Event markers (points on the smoothed curve): onset, onset + EMD, onset + PPM, and the two
    settling times. ``settling_held`` is onset + ``settling_held_s``, the held entry (the
    source's TA): the start of the first stay in the settling band that lasts
    ``settled_hold_s``. ``settling`` is onset + ``settling_s``, the final entry: the start of
    the stay that lasts to the end of stimulation. They coincide unless the angle leaves the
    band again after it settled (a late oscillation); each is absent when its metric is empty.
``/stim/command/{agonist,antagonist}``, ``/stim/measured/<muscle>``
    Commanded and measured (per burst, from the scope) amplitudes, Vpp.
``/scope/<channel>``
    The raw capture, values exactly as in the file; peak-detect captures as two series
    (min, max) per timestamp.
``/events``
    ``/events`` of the MCAP (trial start/end, stimulation on/off, parser warnings) and one line
    per marker naming it and its metric by the column label, e.g. ``t01: settling held
    (settling, held entry (TA) = 8.15 s)`` and ``t01: settling (settling, final entry = 21.3 s)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline._io import atomic_path
from pipeline.store import Session

#: Application id of every recording.
APPLICATION_ID = "fes_pipeline"
#: The one timeline of a session recording (duration, seconds from the first trial's start).
TIMELINE = "session_time"

_REL = "/analysis/angle_from_baseline"
_LEVELS = {0: "INFO", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}
#: (marker entity, metric key): each marker sits at onset + the metric (stim_onset at the onset).
_MARKERS = (("stim_onset", None), ("movement_onset", "emd_s"), ("first_passage", "ppm_s"),
            ("settling_held", "settling_held_s"), ("settling", "settling_s"))
_STYLE = {
    "/joint/angle/raw": ([120, 120, 120], "angle (raw log)"),
    "/joint/angle/smoothed": ([31, 119, 180], "angle (smoothed)"),
    "/joint/angle/setpoint": ([44, 160, 44], "setpoint"),
    f"{_REL}/measured": ([120, 120, 120], "measured"),
    f"{_REL}/smoothed": ([31, 119, 180], "smoothed"),
    f"{_REL}/target": ([44, 160, 44], "target"),
    f"{_REL}/replay_recorded": ([255, 127, 14], "recorded controller, replayed"),
    f"{_REL}/replay_recommended": ([148, 103, 189], "recommended controller, replayed"),
    "/stim/command/agonist": ([214, 39, 40], "commanded agonist"),
    "/stim/command/antagonist": ([140, 86, 75], "commanded antagonist"),
}


def session_blueprint() -> rrb.Blueprint:
    """Return the default layout: angles, analysis, stimulation, raw capture and events stacked."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/joint", name="Joint angle, as logged (deg)"),
            rrb.TimeSeriesView(origin="/analysis", name="From onset: smoothed, replays, markers (deg)"),
            rrb.TimeSeriesView(origin="/stim", name="Stimulation amplitude (Vpp)"),
            rrb.TimeSeriesView(origin="/scope", name="Raw oscilloscope capture"),
            rrb.TextLogView(origin="/events", name="Events"),
            row_shares=[3, 3, 3, 2, 2],
        ),
        collapse_panels=True,
    )


def _trial_offsets(session: Session) -> dict[str, float]:
    """Session-clock offset of each trial, seconds (end to end with 60 s gaps when unknown)."""
    starts = {tid: tr.params.get("start_ns") for tid, tr in session.trials.items()}
    if all(isinstance(v, int | float) for v in starts.values()) and starts:
        first = min(starts.values())
        return {tid: (v - first) / 1e9 for tid, v in starts.items()}
    offsets, t = {}, 0.0
    for tid, trial in session.trials.items():
        offsets[tid] = t
        t_s = trial.angle["t_s"].to_numpy()
        t += (float(t_s[-1]) if t_s.size else 0.0) + 60.0
    return offsets


def _floats(values) -> np.ndarray:
    return np.array([math.nan if v is None else v for v in values], dtype=float)


class _Columns:
    """Per-entity time and value chunks, concatenated and sent in one call each."""

    def __init__(self):
        self.series: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        self.points: dict[str, tuple[list[float], list[float]]] = {}
        self.texts: list[tuple[float, str, str]] = []

    def add(self, entity: str, t_s: np.ndarray, values: np.ndarray) -> None:
        if len(t_s):
            times, vals = self.series.setdefault(entity, ([], []))
            times.append(np.asarray(t_s, dtype=float))
            vals.append(np.asarray(values, dtype=float))

    def point(self, entity: str, t_s: float, value: float) -> None:
        times, vals = self.points.setdefault(entity, ([], []))
        times.append(t_s)
        vals.append(value)

    def text(self, t_s: float, level: str, message: str) -> None:
        self.texts.append((t_s, level, message))

    def send(self, rec: rr.RecordingStream) -> dict[str, int]:
        counts = {}
        for entity, (times, vals) in self.series.items():
            t = np.concatenate(times)
            v = np.concatenate(vals)
            order = np.argsort(t, kind="stable")
            rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=t[order])],
                             columns=rr.Scalars.columns(scalars=v[order]))
            color, name = _STYLE.get(entity, (None, entity.rsplit("/", 1)[-1]))
            names = name if v.ndim == 1 else [f"{name} min", f"{name} max"]
            rec.log(entity, rr.SeriesLines(colors=color, names=names, widths=1.5), static=True)
            counts[entity] = int(t.size)
        for entity, (times, vals) in self.points.items():
            rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times))],
                             columns=rr.Scalars.columns(scalars=np.asarray(vals, dtype=float)))
            rec.log(entity, rr.SeriesPoints(names=entity.rsplit("/", 1)[-1], marker_sizes=6.0,
                                            markers="diamond"), static=True)
            counts[entity] = len(times)
        if self.texts:
            self.texts.sort(key=lambda e: e[0])
            rec.send_columns("/events", indexes=[rr.TimeColumn(TIMELINE, duration=[e[0] for e in self.texts])],
                             columns=rr.TextLog.columns(text=[e[2] for e in self.texts],
                                                        level=[e[1] for e in self.texts]))
            counts["/events"] = len(self.texts)
        return counts


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def _log_trial(cols: _Columns, trial, offset: float, doc_trial: Mapping | None) -> None:
    angle = trial.angle
    if len(angle):
        t = offset + angle["t_s"].to_numpy(dtype=float)
        cols.add("/joint/angle/raw", t, angle["angle_deg"].to_numpy(dtype=float))
    if len(trial.setpoint):
        cols.add("/joint/angle/setpoint", offset + trial.setpoint["t_s"].to_numpy(dtype=float),
                 trial.setpoint["target_deg"].to_numpy(dtype=float))
    if len(trial.command):
        t = offset + trial.command["t_s"].to_numpy(dtype=float)
        cols.add("/stim/command/agonist", t, trial.command["agonist_vpp"].to_numpy(dtype=float))
        cols.add("/stim/command/antagonist", t, trial.command["antagonist_vpp"].to_numpy(dtype=float))
    for muscle, group in trial.envelope.groupby("muscle", sort=True) if len(trial.envelope) else ():
        cols.add(f"/stim/measured/{_part(muscle)}", offset + group["t_s"].to_numpy(dtype=float),
                 group["vpp"].to_numpy(dtype=float))
    for channel, trace in sorted(trial.scope.items()):
        samples = np.asarray(trace.samples, dtype=float)
        if trace.peak_detect:
            samples = samples[: samples.size - samples.size % 2].reshape(-1, 2)
        t = offset + trace.t0_s + trace.dt_s * np.arange(samples.shape[0])
        cols.add(f"/scope/{_part(channel)}", t, samples)
    cols.text(offset, "INFO", f"trial {trial.id} ({trial.kind}, {trial.muscles})")
    for event in trial.events:
        level = event.get("level")
        level = _LEVELS.get(level, "INFO") if not isinstance(level, str) else level
        cols.text(offset + float(event.get("t_s") or 0.0), level,
                  f"{trial.id}: {event.get('name', '')}: {event.get('message', '')}")
    if doc_trial:
        _log_analysis(cols, trial.id, offset, doc_trial)


def _log_analysis(cols: _Columns, trial_id: str, offset: float, doc_trial: Mapping) -> None:
    traj = doc_trial.get("trajectory") or {}
    onset = doc_trial.get("stim_on_s")
    if onset is None or not traj.get("t_s"):
        return
    t_rel = _floats(traj["t_s"])
    t = offset + float(onset) + t_rel
    smoothed = None
    for key, entity in (("angle_deg", "measured"), ("smoothed_deg", "smoothed"),
                        ("replay_deg", "replay_recorded"), ("recommended_deg", "replay_recommended")):
        values = traj.get(key)
        if values and len(values) == t.size:
            arr = _floats(values)
            cols.add(f"{_REL}/{entity}", t, arr)
            smoothed = arr if key == "smoothed_deg" else smoothed
    if doc_trial.get("target_deg") is not None:
        cols.add(f"{_REL}/target", t, np.full(t.size, float(doc_trial["target_deg"])))
    metrics = doc_trial.get("metrics") or {}
    baseline = metrics.get("baseline_deg")
    if smoothed is not None and baseline is not None:
        cols.add("/joint/angle/smoothed", t, smoothed + float(baseline))
    for name, key in _MARKERS:
        delay = 0.0 if key is None else metrics.get(key)
        if delay is None:
            continue
        at = offset + float(onset) + float(delay)
        value = 0.0
        if smoothed is not None and np.isfinite(smoothed).any():
            ok = np.isfinite(smoothed)
            value = float(np.interp(float(delay), t_rel[ok], smoothed[ok]))
        cols.point(f"{_REL}/markers/{name}", at, value)
        label = name.replace("_", " ") + ("" if key is None else _metric_label(key, delay))
        cols.text(at, "INFO", f"{trial_id}: {label}")


def _metric_label(key: str, value: float) -> str:
    """`` (EMD = 1.09 s)``: the metric's label and unit from :data:`pipeline.columns.COLUMNS`."""
    from pipeline.columns import column

    col = column(key)
    return f" ({col.label} = {float(value):.3g}{' ' + col.unit if col.unit else ''})"


def log_session(rec: rr.RecordingStream, session: Session,
                analysis_doc: Mapping | None = None) -> dict[str, int]:
    """Log a whole session to ``rec``; returns the number of samples sent per entity."""
    offsets = _trial_offsets(session)
    rec.send_recording_name(f"{session.volunteer} / {session.name}")
    starts = [tr.params.get("start_ns") for tr in session.trials.values()]
    if starts and all(isinstance(v, int) for v in starts):
        # the session's own wall clock, not the time the recording was written
        rec.send_recording_start_time_nanos(min(starts))
    doc_trials = {t.get("trial"): t for t in (analysis_doc or {}).get("trials") or ()}
    cols = _Columns()
    for tid, trial in session.trials.items():
        _log_trial(cols, trial, offsets[tid], doc_trials.get(tid))
    meta = {k: v for k, v in session.metadata.items() if isinstance(v, str | int | float | bool)}
    meta["trials"] = ",".join(session.trials)
    rec.log("/session", rr.AnyValues(**meta), static=True)
    return cols.send(rec)


def _recording(session: Session) -> rr.RecordingStream:
    return rr.RecordingStream(APPLICATION_ID,
                              recording_id=f"{session.volunteer}/{session.name}")


def write_session_recording(session: Session, analysis_doc: Mapping | None,
                            out_path: str | Path) -> Path:
    """Write the session's Rerun recording to ``out_path`` (temporary name, then renamed).

    Parameters
    ----------
    session : Session
        The session as read from its MCAP (:func:`pipeline.store.read_session`).
    analysis_doc : dict or None
        The session's analysis.json (adds smoothed angles, replays and event markers).
    out_path : str or Path
        ``OUT/rerun/<volunteer>/<session>.rrd``.

    Returns
    -------
    Path
        ``out_path``.
    """
    out_path = Path(out_path)
    rec = _recording(session)
    with atomic_path(out_path) as tmp:
        try:
            rec.save(tmp, default_blueprint=session_blueprint())
            log_session(rec, session, analysis_doc)
            rec.flush()
        finally:
            rec.disconnect()
    return out_path


def _analysis_path(mcap_path: Path, volunteer: str) -> Path:
    """``OUT/analysis/<volunteer>/<session>.json`` beside ``OUT/mcap/<volunteer>/<session>.mcap``."""
    return mcap_path.parent.parent.parent / "analysis" / volunteer / f"{mcap_path.stem}.json"


def view_session(mcap_path: str | Path, *, save: str | Path | None = None,
                 analysis_path: str | Path | None = None) -> Path | None:
    """``fes view``: open a session MCAP in the Rerun viewer, or save it as an ``.rrd``.

    Parameters
    ----------
    mcap_path : str or Path
        ``OUT/mcap/<volunteer>/<session>.mcap``.
    save : str or Path, optional
        Write the recording here instead of spawning the viewer.
    analysis_path : str or Path, optional
        analysis.json to add (default: ``OUT/analysis/<volunteer>/<session>.json`` when present).

    Returns
    -------
    Path or None
        The saved file, or None when the viewer was spawned.
    """
    import json

    from pipeline.store import read_session

    mcap_path = Path(mcap_path)
    session = read_session(mcap_path)
    path = Path(analysis_path) if analysis_path else _analysis_path(mcap_path, session.volunteer)
    doc = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None
    if save is not None:
        return write_session_recording(session, doc, save)
    rec = _recording(session)
    rec.spawn(default_blueprint=session_blueprint())
    log_session(rec, session, doc)
    rec.flush()
    return None

"""Read a session MCAP back into pandas: the one type every analysis stage sees.

Analysis never opens raw files: it reads the MCAP written by :mod:`pipeline.ingest.writer`
(DESIGN.md section 4), so a session recorded elsewhere as MCAP with the same topics is analysed
the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader

from pipeline.constants import (
    MUSCLE_CODES,
    SESSION_RECORD,
    SESSION_STRING_KEYS,
    TOPIC_ANGLE,
    TOPIC_COMMAND,
    TOPIC_EVENTS,
    TOPIC_SETPOINT,
    TRIAL_RECORD_PREFIX,
    TRIAL_STRING_KEYS,
    agonist_channel,
    envelope_muscle,
    scope_channel_name,
    topic_part,
)
from pipeline.errors import FormatError


@dataclass(frozen=True)
class ScopeTrace:
    """One raw oscilloscope channel on the trial clock.

    Attributes
    ----------
    t0_s : float
        Trial-clock time of the first sample (capture time + alignment offset), seconds.
    dt_s : float
        Sample interval, seconds (for peak-detect captures, between distinct timestamps).
    unit : str
        Vertical unit.
    samples : ndarray of shape (n_values,)
        Values exactly as in the file (two per timestamp for peak-detect captures).
    peak_detect : bool
        True when ``samples`` holds (min, max) pairs.
    """

    t0_s: float
    dt_s: float
    unit: str
    samples: np.ndarray
    peak_detect: bool = False

    @property
    def end_s(self) -> float:
        """Trial-clock time one sample interval after the last timestamp: where the capture ends."""
        return self.t0_s + self.dt_s * (self.samples.size // (2 if self.peak_detect else 1))


@dataclass(frozen=True)
class Trial:
    """One trial of a session.

    Attributes
    ----------
    id : str
        Trial id from the manifest (``ol``, ``t01``).
    kind : str
        ``open_loop`` or ``closed_loop``.
    params : dict
        The ``trial:<id>`` metadata record, decoded: ``muscles``, ``controller`` (dict),
        ``target_deg`` (float or None), ``antagonist_ratio``, ``start_ns``, ``end_ns``,
        ``alignment_offset_s``, ``alignment_residual``, ``files``.
    angle : DataFrame
        Columns ``t_s``, ``angle_deg``, ``raw`` (ADC count or NaN): one row per log row.
    command : DataFrame
        Columns ``t_s``, ``agonist_vpp``, ``antagonist_vpp``, ``on`` (bool).
    setpoint : DataFrame
        Columns ``t_s``, ``target_deg``.
    envelope : DataFrame
        Measured peak-to-peak amplitude per burst, long format: columns ``muscle``, ``t_s``,
        ``vpp`` (empty when the trial has no capture).
    scope : dict of str to ScopeTrace
        Raw captures keyed by channel name (``CH1``, ``C1``).
    events : list of dict
        ``/events`` messages: ``t_s``, ``level``, ``name``, ``message``.
    """

    id: str
    kind: str
    params: dict
    angle: pd.DataFrame
    command: pd.DataFrame
    setpoint: pd.DataFrame
    envelope: pd.DataFrame
    scope: dict[str, ScopeTrace] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)

    @property
    def target_deg(self) -> float | None:
        """Target joint angle, degrees (None for open loop)."""
        return self.params.get("target_deg")

    @property
    def muscles(self) -> str:
        """The trial's ``muscles`` code (``q``, ``q+i``...)."""
        return self.params.get("muscles", "")

    @property
    def controller(self) -> dict:
        """The recorded controller (``{"type": "pi", "kc", "tc"}``...); ``{}`` for open loop."""
        return self.params.get("controller") or {}

    @property
    def agonist(self) -> str | None:
        """Muscle that drives the angle, as the envelope's ``muscle`` column names it.

        The first muscle of the trial's ``muscles`` code (quadriceps of ``q+i``, biceps of
        ``biceps+triceps``), when a scope channel records it; None otherwise
        (:attr:`agonist_reason` says why). The one definition of the agonist (ingest aligns
        the capture on this channel through :func:`pipeline.constants.agonist_channel`).
        """
        channels = self.params.get("channels") or {}
        channel, _ = agonist_channel(self.muscles, channels)
        return None if channel is None else topic_part(channels[channel])

    @property
    def agonist_reason(self) -> str | None:
        """Why :attr:`agonist` is None (None when it is not)."""
        return agonist_channel(self.muscles, self.params.get("channels") or {})[1]

    @property
    def muscle_label(self) -> str:
        """The ``muscles`` code spelled out (``quadriceps + hamstrings``), or the code as is."""
        code = MUSCLE_CODES.get(self.muscles)
        return code.label if code else self.muscles

    @property
    def capture_end_s(self) -> float | None:
        """End of the trial's scope capture on the trial clock, s (None without a capture).

        Its channels share one time base; the latest end is taken.
        """
        return max((tr.end_s for tr in self.scope.values()), default=None)

    @property
    def log_period_s(self) -> float:
        """Median interval between log rows, seconds."""
        t = self.angle["t_s"].to_numpy()
        return float(np.median(np.diff(t))) if t.size > 1 else float("nan")


@dataclass(frozen=True)
class Session:
    """One session read from its MCAP.

    Attributes
    ----------
    path : Path
        The MCAP file.
    metadata : dict
        The ``session`` metadata record, decoded (volunteer, date, side, joint, condition,
        stimulator settings, tool version, session name).
    trials : dict of str to Trial
        In manifest order.
    attachments : tuple of str
        Names of the raw files attached to the MCAP.
    """

    path: Path
    metadata: dict
    trials: dict[str, Trial]
    attachments: tuple[str, ...] = ()

    @property
    def volunteer(self) -> str:
        """The volunteer id."""
        return self.metadata["volunteer"]

    @property
    def name(self) -> str:
        """The session name (its folder's name at ingest)."""
        return self.metadata.get("session", self.path.stem)

    def stimulator(self, key: str) -> float:
        """Return a ``[stimulator]`` setting recorded at ingest (``max_vpp``, ``burst_hz``...).

        Raises
        ------
        FormatError
            The MCAP's ``session`` record lacks it (ingest always writes every setting, its
            defaults filled in, so a missing one means the file was not written by this tool).
        """
        value = (self.metadata.get("stimulator") or {}).get(key)
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise FormatError(self.path, None, f"session metadata: stimulator.{key} is "
                              f"{value!r}; expected a number (written by fes ingest)")
        return float(value)


def read_session(path: str | Path, *, trials: list[str] | None = None) -> Session:
    """Read one session MCAP into a :class:`Session`.

    Messages are decoded by the official ``mcap`` reader with a JSON decoder; metadata values
    are decoded back to Python (JSON for every key but the plain-string ones of
    :data:`pipeline.constants.TRIAL_STRING_KEYS` / ``SESSION_STRING_KEYS``).

    Parameters
    ----------
    path : str or Path
        ``OUT/mcap/<volunteer>/<session>.mcap``.
    trials : list of str, optional
        Read only these trials (each fetched by its time window, ``first_ns`` to ``last_ns``
        of its metadata). Default: all, in manifest order.

    Returns
    -------
    Session

    Raises
    ------
    FormatError
        The file has no ``session`` metadata record (not written by fes-pipeline), or a
        requested trial is not in it.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[_JsonDecoderFactory()])
        metadata, params = None, {}
        for record in reader.iter_metadata():
            if record.name == SESSION_RECORD:
                metadata = _decode(record.metadata, SESSION_STRING_KEYS)
            elif record.name.startswith(TRIAL_RECORD_PREFIX):
                params[record.name[len(TRIAL_RECORD_PREFIX):]] = _decode(record.metadata,
                                                                         TRIAL_STRING_KEYS)
        if metadata is None:
            raise FormatError(path, None, "no 'session' metadata record: not a fes-pipeline MCAP")
        order = [t for t in metadata.get("trials", list(params)) if t in params]
        wanted = order if trials is None else list(trials)
        unknown = [t for t in wanted if t not in params]
        if unknown:
            raise FormatError(path, None, f"no trial {unknown[0]!r}; trials: {order}")
        messages: dict[str, dict[str, list[dict]]] = {t: {} for t in wanted}
        windows = [(None, None)] if trials is None else \
            [(params[t]["first_ns"], params[t]["last_ns"] + 1) for t in wanted]
        for first, end in windows:
            for _, channel, _, msg in reader.iter_decoded_messages(
                    log_time_order=False, starting_at=first, ending_before=end):
                per_topic = messages.get(msg.get("trial"))
                if per_topic is not None:
                    per_topic.setdefault(channel.topic, []).append(msg)
        summary = reader.get_summary()
        attachments = tuple(a.name for a in summary.attachment_indexes) if summary else ()

    out = {}
    for tid in wanted:
        p = dict(params[tid])
        p["alignment_residual"] = p.get("alignment_residual_s")
        p["files"] = {"log": p.get("log_file"), "scope": p.get("scope_file") or None}
        out[tid] = _trial(tid, p, messages[tid])
    return Session(path=path, metadata=metadata, trials=out, attachments=attachments)


class _JsonDecoderFactory(DecoderFactory):
    """``mcap`` decoder factory for ``json`` channels (mcap ships none)."""

    def decoder_for(self, message_encoding, schema):  # noqa: ARG002 - the mcap interface
        return json.loads if message_encoding == "json" else None


def _decode(record: dict[str, str], string_keys) -> dict:
    return {k: (v if k in string_keys else json.loads(v)) for k, v in record.items()}


def _frame(msgs: list[dict], columns: dict[str, type]) -> pd.DataFrame:
    """Columns of ``msgs`` as a DataFrame (null -> NaN for float columns)."""
    data = {}
    for name, kind in columns.items():
        if kind is float:
            data[name] = np.array([np.nan if m[name] is None else m[name] for m in msgs], dtype=float)
        else:
            data[name] = np.array([m[name] for m in msgs], dtype=kind)
    return pd.DataFrame(data)


def _trial(tid: str, params: dict, topics: dict[str, list[dict]]) -> Trial:
    envelope = []
    scope = {}
    for topic, msgs in topics.items():
        muscle, channel = envelope_muscle(topic), scope_channel_name(topic)
        if muscle is not None:
            df = _frame(msgs, {"t_s": float, "vpp": float})
            df.insert(0, "muscle", muscle)
            envelope.append(df)
        elif channel is not None:
            blocks = sorted(msgs, key=lambda m: m["t0_s"])
            scope[channel] = ScopeTrace(
                t0_s=float(blocks[0]["t0_s"]), dt_s=float(blocks[0]["dt_s"]),
                unit=blocks[0]["unit"],
                samples=np.concatenate([np.asarray(b["samples"], dtype=float) for b in blocks]),
                peak_detect=bool(blocks[0].get("peak_detect", False)))
    envelope = pd.concat(envelope, ignore_index=True) if envelope else \
        pd.DataFrame({"muscle": np.array([], dtype=str), "t_s": np.array([], dtype=float),
                      "vpp": np.array([], dtype=float)})
    return Trial(
        id=tid, kind=params.get("kind", ""), params=params,
        angle=_frame(topics.get(TOPIC_ANGLE, []), {"t_s": float, "angle_deg": float, "raw": float}),
        command=_frame(topics.get(TOPIC_COMMAND, []),
                       {"t_s": float, "agonist_vpp": float, "antagonist_vpp": float, "on": bool}),
        setpoint=_frame(topics.get(TOPIC_SETPOINT, []), {"t_s": float, "target_deg": float}),
        envelope=envelope, scope=scope,
        events=[{k: e[k] for k in ("t_s", "level", "name", "message", "file", "line")}
                for e in sorted(topics.get(TOPIC_EVENTS, []), key=lambda e: e["t_s"])],
    )

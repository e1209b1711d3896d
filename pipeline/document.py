"""The analysis document of one session, typed: what ``OUT/analysis/<volunteer>/<session>.json`` holds.

:func:`pipeline.analyze.analyze` builds a :class:`SessionAnalysis` from the stages' result
objects; :meth:`SessionAnalysis.to_json` gives the ``analysis.json`` document
(``schemas/analysis.schema.json``) and :meth:`SessionAnalysis.from_json` reads one back. Both
check the schema. Readers (the tables, the report, the Rerun recording) take the typed document,
not the dict, so a key spelled wrong is an ``AttributeError`` rather than a silent ``None``.

The document is a tree of frozen dataclasses:

- :class:`SessionAnalysis`: identity (volunteer, session, date, joint, side, condition), the
  resolved parameters, the session plant, the PI design table, the recommended PI, the failed
  trials and one :class:`TrialAnalysis` per trial;
- :class:`TrialAnalysis`: the trial's protocol (kind, muscles, target, controller), its
  :class:`Window` (stimulation onset/offset), :class:`Alignment`, :class:`Smoothing`, the
  ``metrics``, ``first_order`` and ``arx`` fits, the ``replay`` and ``replay_own`` comparisons,
  its :class:`Trajectory`, slips and warnings; a trial that could not be analysed has ``error``
  set and every measured section empty.

Sections that are the JSON form of a result object (``metrics`` of
:class:`~pipeline.analysis.metrics.ResponseMetrics`, ``first_order`` of
:class:`~pipeline.identify.first_order.FirstOrderFit`, ``arx``, the replays, the plant, the PI
design and recommendation, the controller) are :class:`Values`: the result object's own
``to_dict`` / ``as_dict``, read with :meth:`Values.get` and explained with
:meth:`Values.reason`. A missing value is ``None`` with a reason, never a default: a missing
section is ``None`` and :meth:`TrialAnalysis.reason` says why.

Adding things
-------------
- **A metric** (or any value of a result object): add it to the result object (for a metric,
  :class:`~pipeline.analysis.metrics.ResponseMetrics` and ``METRIC_NAMES`` in
  ``pipeline/analysis/metrics.py``); it reaches ``analysis.json`` through ``as_dict`` with no
  change here, and the schema accepts it (the metrics object admits any further number-or-null
  member). Then add a row to :data:`pipeline.columns.COLUMNS` to put it in trials.csv and the
  report.
- **A new section of a trial** (say ``second_order``): add a field ``second_order: Values |
  None = None`` to :class:`TrialAnalysis` (a :class:`Values` when it is a result object's
  ``to_dict()``, else a small frozen dataclass with ``to_json`` / ``from_json``) and its entry
  ``"second_order": Values`` in ``_SECTIONS`` (that writes and reads it); set it in
  ``pipeline/analyze.py`` (``second_order=Values.of(fit)``) and declare it in
  ``schemas/analysis.schema.json``. A session-level section is the same with
  :class:`SessionAnalysis` and ``_SESSION_SECTIONS``. Existing documents without it read as
  None, which :meth:`TrialAnalysis.reason` explains.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from functools import cache
from types import MappingProxyType
from typing import Any

from pipeline._io import to_jsonable
from pipeline.errors import FormatError

SCHEMA = "fes-analysis/1"

__all__ = ["SCHEMA", "Alignment", "ReplayComparison", "SessionAnalysis", "Smoothing",
           "Trajectory", "TrialAnalysis", "Values", "Window", "as_documents", "validate"]


@cache
def _validator():
    import jsonschema

    from pipeline._resources import load_schema

    return jsonschema.Draft202012Validator(load_schema("analysis.schema"))


def validate(doc: Mapping, *, source: str = "analysis.json") -> None:
    """Check ``doc`` against ``schemas/analysis.schema.json``.

    Parameters
    ----------
    doc : dict
        An ``analysis.json`` document.
    source : str, default "analysis.json"
        Where it came from, for the message (a file name).

    Raises
    ------
    FormatError
        On the first violation, naming ``source``, the JSON path of the member and what the
        schema expected.
    """
    error = next(iter(sorted(_validator().iter_errors(_skeleton(doc, source)),
                             key=lambda e: list(e.path))), None)
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(document)"
        raise FormatError(source, None, f"{where}: {error.message}")


def _skeleton(doc: Mapping, source: str) -> Mapping:
    """``doc`` with each trajectory series checked here and cut to its first sample.

    The series are nine tenths of a document's values and all of one type (number or null);
    jsonschema checks each item in Python at some 50 us, which made validation 0.4 s a session.
    Checked in one pass here, they go to the schema one sample long, so everything else is
    still checked by the schema itself.
    """
    trials = doc.get("trials")
    if not isinstance(trials, list):
        return doc
    cut = []
    for i, trial in enumerate(trials):
        traj = trial.get("trajectory") if isinstance(trial, Mapping) else None
        if not isinstance(traj, Mapping):
            cut.append(trial)
            continue
        for name, series in traj.items():
            bad = _first_non_number(series)
            if bad is not None:
                raise FormatError(source, None, f"trials/{i}/trajectory/{name}/{bad}: "
                                  "expected a number or null")
        cut.append({**trial, "trajectory": {k: v[:1] if isinstance(v, list) else v
                                            for k, v in traj.items()}})
    return {**doc, "trials": cut}


def _first_non_number(series) -> int | None:
    """Index of the first item of a list that is neither a finite number nor None."""
    if not isinstance(series, list):
        return None  # the schema reports a series that is not an array
    for k, v in enumerate(series):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v)):
            return k
    return None


def _owned(value) -> Mapping:
    """Return a read-only view of a private plain-JSON copy of ``value`` (one normaliser pass).

    The copy's nested objects are plain dicts and lists no one else holds; ``to_json`` hands
    out another copy, so nothing a reader does to its result reaches the document.
    """
    return MappingProxyType(to_jsonable(value))


@dataclass(frozen=True, eq=False)
class Values:
    """The JSON form of one result object (metrics, a fit, a replay, a design), read-only.

    Parameters
    ----------
    data : mapping
        The object's ``to_dict()`` / ``as_dict()``; a ``reasons`` member (name -> why the value
        is None) is read by :meth:`reason`.
    """

    data: Mapping[str, Any]

    def __post_init__(self):
        object.__setattr__(self, "data", _owned(self.data))

    @classmethod
    def of(cls, result) -> Values:
        """Wrap a result object through its own ``to_dict`` (or ``as_dict``)."""
        to_dict = getattr(result, "to_dict", None) or result.as_dict
        return cls(to_dict())

    @classmethod
    def from_json(cls, data: Mapping | None) -> Values | None:
        """Read a section (None stays None)."""
        return None if data is None else cls(data)

    def get(self, key: str, default=None):
        """Return the value of ``key`` (``default`` when the section has no such member)."""
        return self.data.get(key, default)

    def __getitem__(self, key: str):
        return self.data[key]

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def keys(self):
        """Return the member names."""
        return self.data.keys()

    def reason(self, key: str) -> str | None:
        """Return why ``key`` is None (from the section's ``reasons``), or None if no reason."""
        reasons = self.data.get("reasons")
        return reasons.get(key) if isinstance(reasons, Mapping) else None

    def to_json(self) -> dict:
        """Return the section as plain JSON data."""
        return to_jsonable(self.data)

    def __eq__(self, other) -> bool:
        return isinstance(other, Values) and self.data == other.data

    __hash__ = None


@dataclass(frozen=True)
class ReplayComparison:
    """A trial's recorded controller replayed on a plant and compared with the recorded angle.

    Attributes
    ----------
    r : float or None
        Pearson correlation of the replayed and recorded angle from onset to offset.
    rmse_deg : float or None
        RMS difference of the two, degrees.
    reasons : mapping
        Why ``r`` or ``rmse_deg`` is None (open-loop trial, no plant, a failed replay).
    plant : str or None
        Plant model replayed on (None when the replay was not run).
    plant_trial : str or None
        Trial the plant was identified on.
    saturated_fraction : float or None
        Fraction of replay samples at the stimulator limit.
    success : bool or None
        Whether the replay ran to the end.
    message : str or None
        The replay's own message.
    form : str or None
        The PI form the replay ran (the manifest's, else ``[replay] pi_form``; None for other
        laws).
    ramp_s : float or None
        The stimulator's start ramp replayed, s (read from the log; None: none, reason in
        ``reasons``).
    setpoint_before_deg : float or None
        The setpoint the replayed controller remembered from before its first row, degrees
        (0: switched on with the stimulation; the target: set before the onset).
    command_rms_vpp : float or None
        RMS difference between the logged command and the recorded controller fed the recorded
        angle (ramp applied), Vpp: about the log's rounding when the replay runs the law that ran.
    """

    r: float | None
    rmse_deg: float | None
    reasons: Mapping[str, str] = field(default_factory=dict)
    plant: str | None = None
    plant_trial: str | None = None
    saturated_fraction: float | None = None
    success: bool | None = None
    message: str | None = None
    form: str | None = None
    ramp_s: float | None = None
    setpoint_before_deg: float | None = None
    command_rms_vpp: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "reasons", MappingProxyType(dict(self.reasons)))
        for name in ("r", "rmse_deg"):
            if getattr(self, name) is None and not self.reasons.get(name):
                raise ValueError(f"replay {name} is None without a reason")

    @classmethod
    def not_run(cls, why: str) -> ReplayComparison:
        """Return the comparison of a replay that could not be run, and why."""
        return cls(None, None, {"r": why, "rmse_deg": why})

    def get(self, key: str, default=None):
        """Return the member ``key`` (``default`` when it has none)."""
        return self.to_json().get(key, default)

    def reason(self, key: str) -> str | None:
        """Return why ``key`` is None, or None if no reason is recorded."""
        return self.reasons.get(key)

    def to_json(self) -> dict:
        """Return the ``replay`` / ``replay_own`` object (members of a replay not run left out)."""
        out = {"plant": self.plant, "r": self.r, "rmse_deg": self.rmse_deg,
               "reasons": dict(self.reasons)}
        ran = {"plant_trial": self.plant_trial, "saturated_fraction": self.saturated_fraction,
               "success": self.success, "message": self.message, "form": self.form,
               "ramp_s": self.ramp_s, "setpoint_before_deg": self.setpoint_before_deg,
               "command_rms_vpp": self.command_rms_vpp}
        out.update({k: v for k, v in ran.items() if v is not None})
        return out

    @classmethod
    def from_json(cls, data: Mapping | None) -> ReplayComparison | None:
        """Read a ``replay`` object (None stays None)."""
        if data is None:
            return None
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise FormatError("analysis.json", None, f"replay: unknown members {sorted(unknown)}")
        return cls(**{k: v for k, v in data.items() if k != "reasons"},
                   reasons=data.get("reasons") or {})


@dataclass(frozen=True)
class Window:
    """The stimulation window of a trial on the log clock.

    Attributes
    ----------
    stim_on_s, stim_off_s : float or None
        Onset and offset of stimulation, seconds (None for a failed trial, see its ``error``).
    onset_source : str or None
        ``"log"`` (first log row with stimulation on) or ``"capture"`` (refined by the first
        measured burst).
    log_period_s : float
        Log sample period, seconds.
    n_samples : int or None
        Log rows of the trial.
    """

    stim_on_s: float | None
    stim_off_s: float | None
    onset_source: str | None
    log_period_s: float
    n_samples: int | None = None


@dataclass(frozen=True)
class Alignment:
    """How the scope capture was aligned to the log (None values: no capture)."""

    offset_s: float | None
    residual_s: float | None
    residual_vpp: float | None

    def to_json(self) -> dict:
        """Return the ``alignment`` object."""
        return {"offset_s": self.offset_s, "residual_s": self.residual_s,
                "residual_vpp": self.residual_vpp}

    @classmethod
    def from_json(cls, data: Mapping | None) -> Alignment | None:
        """Read the ``alignment`` object (None stays None)."""
        return None if data is None else cls(data.get("offset_s"), data.get("residual_s"),
                                              data.get("residual_vpp"))


@dataclass(frozen=True)
class Smoothing:
    """The Kalman/RTS smoother's model and its estimated noise (``pipeline.analysis.smoothing``).

    Attributes
    ----------
    model : str or None
        State model (``"cv"`` constant velocity, ...).
    q, r : float or None
        Process and measurement noise variances used.
    loglik : float or None
        Log-likelihood of the innovations.
    quantisation_deg : float or None
        Goniometer quantisation step added to R, degrees (0 when none was found).
    gaps : tuple of (float, float)
        Intervals without samples, seconds.
    """

    model: str | None
    q: float | None
    r: float | None
    loglik: float | None = None
    quantisation_deg: float | None = None
    gaps: tuple[tuple[float, float], ...] = ()

    def to_json(self) -> dict:
        """Return the ``smoothing`` object."""
        return {"model": self.model, "q": self.q, "r": self.r, "loglik": self.loglik,
                "quantisation_deg": self.quantisation_deg,
                "gaps": [list(g) for g in self.gaps]}

    @classmethod
    def from_json(cls, data: Mapping | None) -> Smoothing | None:
        """Read the ``smoothing`` object (None stays None)."""
        if data is None:
            return None
        return cls(data.get("model"), data.get("q"), data.get("r"), data.get("loglik"),
                   data.get("quantisation_deg"), tuple(tuple(g) for g in data.get("gaps") or ()))


#: The series every trajectory has, then the optional ones (replays, envelope).
_SERIES_REQUIRED = ("t_s", "angle_deg", "smoothed_deg", "command_vpp")
_SERIES_OPTIONAL = ("envelope_vpp", "replay_deg", "replay_own_deg", "recommended_deg")


@dataclass(frozen=True)
class Trajectory:
    """Onset-aligned series of a trial on one grid (``t_s`` seconds from stimulation onset).

    Angles are relative to the trial's baseline, degrees; commands and envelopes Vpp. Series
    hold None where no value exists (a gap, a replay that does not cover the sample). The
    optional series are None when absent (no capture, no replay).
    """

    t_s: tuple[float | None, ...] = ()
    angle_deg: tuple[float | None, ...] = ()
    smoothed_deg: tuple[float | None, ...] = ()
    command_vpp: tuple[float | None, ...] = ()
    envelope_vpp: tuple[float | None, ...] | None = None
    replay_deg: tuple[float | None, ...] | None = None
    replay_own_deg: tuple[float | None, ...] | None = None
    recommended_deg: tuple[float | None, ...] | None = None

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                object.__setattr__(self, f.name, tuple(value))

    def series(self, name: str) -> tuple | None:
        """Return the series ``name`` (None when this trajectory has none)."""
        if name not in _SERIES_REQUIRED + _SERIES_OPTIONAL:
            raise KeyError(f"no trajectory series {name!r}; known: "
                           f"{', '.join(_SERIES_REQUIRED + _SERIES_OPTIONAL)}")
        return getattr(self, name)

    def to_json(self) -> dict:
        """Return the ``trajectory`` object (absent optional series left out)."""
        out = {name: list(getattr(self, name)) for name in _SERIES_REQUIRED}
        out.update({name: list(getattr(self, name)) for name in _SERIES_OPTIONAL
                    if getattr(self, name) is not None})
        return out

    @classmethod
    def from_json(cls, data: Mapping) -> Trajectory:
        """Read the ``trajectory`` object."""
        unknown = set(data) - set(_SERIES_REQUIRED + _SERIES_OPTIONAL)
        if unknown:
            raise FormatError("analysis.json", None, f"trajectory: unknown series {sorted(unknown)}")
        return cls(**{k: v for k, v in data.items()})


#: The trial sections that are a result object's JSON, and their types, in document order.
_SECTIONS = {"controller": Values, "metrics": Values, "first_order": Values, "arx": Values,
             "replay": ReplayComparison, "replay_own": ReplayComparison, "drift": Values,
             "controller_fit": Values}


@dataclass(frozen=True)
class TrialAnalysis:
    """One trial of a session: protocol, window, smoothing, metrics, fits, replays, trajectory.

    Attributes
    ----------
    trial : str
        Trial id (``ol``, ``t01``, ...).
    kind : str
        ``"open_loop"`` or ``"closed_loop"``.
    muscles : str
        Stimulated muscle group code (DESIGN.md section 3).
    target_deg, antagonist_ratio : float or None
        Protocol target angle (closed loop) and antagonist amplitude ratio.
    controller : Values or None
        The recorded controller's spec (``type`` and its gains); None in open loop.
    window : Window
        Stimulation window, log period, sample count.
    metrics : Values
        :class:`~pipeline.analysis.metrics.ResponseMetrics` (every metric, None with a reason).
    first_order, arx : Values or None
        The first-order-plus-delay and ARX fits; None for a failed trial.
    replay, replay_own : ReplayComparison or None
        The recorded controller replayed on the session plant and on the trial's own fit
        (None for a failed trial).
    drift : Values or None
        The trial's own gain and delay with SEs, the other parameters held at the session
        plant's (a :class:`~pipeline.identify.session_plant.DriftResult` row).
    controller_fit : Values or None
        The controller read back from the log
        (:class:`~pipeline.design.readback.ControllerFit`; None for open-loop and failed trials).
    trajectory : Trajectory
        Onset-aligned series (empty for a failed trial).
    alignment : Alignment or None
    smoothing : Smoothing or None
    slips : tuple of dict or None
        Suspected goniometer slips (``t_s``, ``step_deg``, ``score``); None for a failed trial.
    warnings : tuple of str
        Findings a reader must see beside the numbers (a slip during stimulation).
    error : str or None
        Why the trial could not be analysed (then every measured section is empty).
    extra : mapping
        Members of a document read from disk that this version does not know (a newer writer's),
        written back unchanged. The analysis itself never puts anything here: a new member is a
        new field.
    """

    trial: str
    kind: str
    muscles: str
    target_deg: float | None
    antagonist_ratio: float | None
    controller: Values | None
    window: Window
    metrics: Values
    first_order: Values | None = None
    arx: Values | None = None
    replay: ReplayComparison | None = None
    replay_own: ReplayComparison | None = None
    drift: Values | None = None
    controller_fit: Values | None = None
    trajectory: Trajectory = field(default_factory=Trajectory)
    alignment: Alignment | None = None
    smoothing: Smoothing | None = None
    slips: tuple[Mapping, ...] | None = None
    warnings: tuple[str, ...] = ()
    error: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "extra", _owned(self.extra))
        if self.slips is not None:
            object.__setattr__(self, "slips", tuple(_owned(s) for s in self.slips))
        object.__setattr__(self, "warnings", tuple(self.warnings))

    @property
    def stim_on_s(self) -> float | None:
        """Stimulation onset, seconds on the log clock."""
        return self.window.stim_on_s

    @property
    def stim_off_s(self) -> float | None:
        """Stimulation offset, seconds on the log clock."""
        return self.window.stim_off_s

    @property
    def log_period_s(self) -> float:
        """Log sample period, seconds."""
        return self.window.log_period_s

    def reason(self, section: str) -> str:
        """Return why ``section`` (``arx``, ``replay``, ...) of this trial is None or empty."""
        if self.error:
            return self.error
        if section == "controller":
            return "open loop: no controller"
        return f"analysis.json has no {section} for this trial"

    def to_json(self) -> dict:
        """Return the trial's object of ``analysis.json``."""
        w = self.window
        out = {"trial": self.trial, "kind": self.kind, "muscles": self.muscles,
               "target_deg": self.target_deg, "antagonist_ratio": self.antagonist_ratio,
               "log_period_s": w.log_period_s, "stim_on_s": w.stim_on_s,
               "stim_off_s": w.stim_off_s}
        out.update({name: None if getattr(self, name) is None else getattr(self, name).to_json()
                    for name in _SECTIONS})
        out["trajectory"] = self.trajectory.to_json()
        # Members a failed trial (or an older document) does not have stay out, as they were.
        optional = {"n_samples": w.n_samples, "onset_source": w.onset_source,
                    "alignment": None if self.alignment is None else self.alignment.to_json(),
                    "smoothing": None if self.smoothing is None else self.smoothing.to_json(),
                    "slips": None if self.slips is None else to_jsonable(self.slips),
                    "warnings": list(self.warnings) or None, "error": self.error}
        out.update({k: v for k, v in optional.items() if v is not None})
        out.update(to_jsonable(self.extra))
        return out

    @classmethod
    def from_json(cls, data: Mapping) -> TrialAnalysis:
        """Read a trial's object of ``analysis.json``."""
        known = {"trial", "kind", "muscles", "target_deg", "antagonist_ratio", "log_period_s",
                 "stim_on_s", "stim_off_s", "trajectory", "n_samples", "onset_source",
                 "alignment", "smoothing", "slips", "warnings", "error", *_SECTIONS}
        extra = {k: v for k, v in data.items() if k not in known}
        trial_id, kind, muscles, period = _required(
            data, ("trial", "kind", "muscles", "log_period_s"), "analysis.json",
            f"trial {data.get('trial')!r}")
        window = Window(data.get("stim_on_s"), data.get("stim_off_s"), data.get("onset_source"),
                        period, data.get("n_samples"))
        sections = {name: kind.from_json(data.get(name)) for name, kind in _SECTIONS.items()}
        return cls(trial=trial_id, kind=kind, muscles=muscles,
                   target_deg=data.get("target_deg"),
                   antagonist_ratio=data.get("antagonist_ratio"), window=window,
                   trajectory=Trajectory.from_json(data.get("trajectory") or {}),
                   alignment=Alignment.from_json(data.get("alignment")),
                   smoothing=Smoothing.from_json(data.get("smoothing")),
                   slips=data.get("slips"), warnings=tuple(data.get("warnings") or ()),
                   error=data.get("error"), extra=extra, **sections)


#: The session sections that are a result object's JSON, and their types, in document order.
_SESSION_SECTIONS = {"plant": Values, "pi_design": Values, "recommended": Values,
                     "session_plant": Values, "drift": Values}


@dataclass(frozen=True)
class SessionAnalysis:
    """The analysis of one session: ``OUT/analysis/<volunteer>/<session>.json``, typed.

    Attributes
    ----------
    volunteer, session : str
        Identity (the session is the folder name, ``<date>_<side>``).
    joint, side : str
        ``knee``/``elbow`` and ``right``/``left``.
    date, condition : str or None
        From the manifest.
    params : mapping
        Every parameter the analysis used, by section (resolved defaults included).
    plant : Values or None
        The session plant (the open-loop test's first-order fit); None when none was identified.
    pi_design, recommended : Values or None
        The PI design table on that plant and the recommended (Kc, Tc).
    session_plant : Values or None
        The model class chosen by held-back trials, its plant fitted on every trial (parameters
        with SEs) and the cross-validation table
        (:class:`~pipeline.identify.session_plant.SessionPlant`): what the replays run on.
    drift : Values or None
        The gain trend per minute of stimulation with its 95 % CI and the per-trial gains and
        delays (:class:`~pipeline.identify.session_plant.DriftResult`).
    failed_trials : mapping
        Trial id -> why it could not be analysed (those trials are in ``trials`` with ``error``).
    trials : tuple of TrialAnalysis
    version : str or None
        The pipeline version that wrote the document (None only when read from a document
        without one, which does not validate).
    schema : str or None
        ``"fes-analysis/1"`` (as ``version``: never assumed for a document that lacks it).
    extra : mapping
        Top-level members this version does not know, kept as :attr:`TrialAnalysis.extra` is.
    """

    volunteer: str
    session: str
    joint: str
    side: str
    trials: tuple[TrialAnalysis, ...]
    params: Mapping[str, Any] = field(default_factory=dict)
    date: str | None = None
    condition: str | None = None
    plant: Values | None = None
    pi_design: Values | None = None
    recommended: Values | None = None
    session_plant: Values | None = None
    drift: Values | None = None
    failed_trials: Mapping[str, str] = field(default_factory=dict)
    version: str | None = None
    schema: str | None = SCHEMA
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "extra", _owned(self.extra))
        object.__setattr__(self, "trials", tuple(self.trials))
        object.__setattr__(self, "params", _owned(self.params))
        object.__setattr__(self, "failed_trials", MappingProxyType(dict(self.failed_trials)))

    def trial(self, trial_id: str) -> TrialAnalysis:
        """Return the trial ``trial_id`` (KeyError naming the session when there is none)."""
        for t in self.trials:
            if t.trial == trial_id:
                return t
        raise KeyError(f"{self.volunteer}/{self.session} has no trial {trial_id!r}")

    def reason(self, section: str) -> str:
        """Return why the session-level ``section`` (``plant``, ``pi_design``, ...) is None."""
        return f"analysis.json has {section} = null (no reason recorded)"

    def to_json(self, *, check: bool = True) -> dict:
        """Return the ``analysis.json`` document (plain JSON data).

        Parameters
        ----------
        check : bool, default True
            Validate it against ``schemas/analysis.schema.json`` (raises ``FormatError``).
        """
        doc = {"schema": self.schema, "version": self.version, "volunteer": self.volunteer,
               "session": self.session, "date": self.date, "joint": self.joint,
               "side": self.side, "condition": self.condition, "params": to_jsonable(self.params),
               **{name: None if getattr(self, name) is None else getattr(self, name).to_json()
                  for name in _SESSION_SECTIONS},
               "failed_trials": dict(self.failed_trials),
               "trials": [t.to_json() for t in self.trials], **to_jsonable(self.extra)}
        doc = to_jsonable(doc)
        if check:
            validate(doc, source=f"{self.volunteer}/{self.session} analysis")
        return doc

    @classmethod
    def from_json(cls, doc: Mapping, *, check: bool = True,
                  source: str = "analysis.json") -> SessionAnalysis:
        """Read an ``analysis.json`` document.

        Parameters
        ----------
        doc : mapping
            The parsed JSON.
        check : bool, default True
            Validate it against the schema first (raises ``FormatError`` naming ``source``).
        source : str, default "analysis.json"
            The file it came from, for error messages.

        Returns
        -------
        SessionAnalysis
        """
        if isinstance(doc, SessionAnalysis):
            return doc
        if check:
            validate(doc, source=source)
        known = {"schema", "version", "volunteer", "session", "date", "joint", "side",
                 "condition", "params", "failed_trials", "trials", *_SESSION_SECTIONS}
        extra = {k: v for k, v in doc.items() if k not in known}
        volunteer, session, joint, side = _required(
            doc, ("volunteer", "session", "joint", "side"), source)
        return cls(volunteer=volunteer, session=session, joint=joint,
                   side=side, date=doc.get("date"), condition=doc.get("condition"),
                   params=doc.get("params") or {},
                   **{name: kind.from_json(doc.get(name))
                      for name, kind in _SESSION_SECTIONS.items()},
                   failed_trials=doc.get("failed_trials") or {},
                   trials=tuple(TrialAnalysis.from_json(t) for t in doc.get("trials") or ()),
                   version=doc.get("version"), schema=doc.get("schema"), extra=extra)


def _required(data: Mapping, keys: Sequence[str], source: str, where: str = "") -> list:
    """Return the values of ``keys`` in ``data`` (FormatError naming the first one missing)."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise FormatError(source, None, f"{where}{': ' if where else ''}no {missing[0]!r} member")
    return [data[k] for k in keys]


def as_documents(docs: Sequence[Mapping | SessionAnalysis] | Any, *,
                 check: bool = False) -> list[SessionAnalysis]:
    """Return typed documents from analysis.json dicts or typed documents (the readers' entry).

    Parameters
    ----------
    docs : iterable of SessionAnalysis or dict
    check : bool, default False
        Validate each dict against the schema. Off for the cohort readers: the analyze stage
        checked each document when it wrote it, and a report must still render a document
        with a section missing (it says which) rather than refuse the cohort.
    """
    return [SessionAnalysis.from_json(d, check=check) for d in docs]

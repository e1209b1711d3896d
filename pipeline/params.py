"""The analysis parameters: one dataclass per ``--params`` section, every field documented.

A parameter is a number or choice that changes the results; it has a default, a docstring (the
string literal under the field, shown by ``fes run --help`` and :func:`describe`), a type and
a range, checked once when the run starts (:meth:`Params.from_overrides`). A wrong value is a
:class:`ParamsError` naming the file, the key and what was expected, before anything runs.

Conventions (how a result is defined: the PI law written out, the ARX delay convention) are not
parameters: they are fixed text in :data:`CONVENTIONS`, printed in the reports beside the
parameters, and neither overridable nor part of the cache key.

Adding a parameter is one line in its section plus its docstring::

    settling_band: float = param(0.05, gt=0, lt=1)
    '''Settling band, fraction of the target (the source's 5 %).'''

Kept apart from :mod:`pipeline.analyze` so the runner and the CLI can validate the parameters
and compute the analyze stage's cache key without importing the numerical stack.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar


class ParamsError(ValueError):
    """A ``--params`` value that is unknown or of the wrong type or range (usage error, exit 2).

    Parameters
    ----------
    source : str
        The file the value came from (or ``"params"`` for a Python call).
    key : str or None
        ``section.key`` (or the section alone).
    message : str
        What was expected.
    """

    def __init__(self, source: str, key: str | None, message: str):
        self.source, self.key, self.message = source, key, message
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


def param(default, *, gt=None, ge=None, lt=None, le=None, choices=None, length=None,
          check: Callable | None = None):
    """Declare a parameter field: its default and the constraints :meth:`Params.from_overrides` checks.

    Parameters
    ----------
    default : object
        The default value (lists are copied per instance).
    gt, ge, lt, le : float, optional
        Bounds on a number, or on every element of a list.
    choices : tuple of str, optional
        The allowed values of a text parameter.
    length : int, optional
        The required length of a list.
    check : callable(value) -> str or None, optional
        A further check; returns what was expected when the value is wrong.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "length": length,
            "check": check}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def _increasing(value) -> str | None:
    return None if value[0] < value[1] else "an increasing pair [low, high]"


def _non_decreasing(value) -> str | None:
    return None if value[0] <= value[1] else "a pair [low, high] with low <= high"


def _classes(value) -> str | None:
    known = ("first_order", "second_order", "third_order", "arx", "hammerstein", "recruitment")
    ok = value and all(v in known for v in value)
    return None if ok else f"a non-empty list of {', '.join(known)}"


@dataclass(frozen=True)
class MetricsParams:
    """``[metrics]``: response metrics (:func:`pipeline.analysis.metrics.response_metrics`)."""

    settling_band: float = param(0.05, gt=0, lt=1)
    """Settling band half-width, fraction of the target (the source's 5 %)."""
    rise_limits: list[float] = param([0.1, 0.9], ge=0, le=1, length=2, check=_increasing)
    """Rise time from the first to the second fraction of the target (10-90 %)."""
    emd_min_deg: float = param(0.5, ge=0)
    """Smallest angle change that counts as the response onset (EMD), degrees."""
    emd_sigma_mult: float = param(3.0, ge=0)
    """EMD threshold in baseline standard deviations (the larger of this and emd_min_deg)."""
    emd_hold_s: float = param(0.2, ge=0)
    """How long the angle must stay above the EMD threshold, seconds."""
    baseline_s: float = param(0.5, gt=0)
    """Baseline window before stimulation onset, seconds."""
    steady_window_s: float = param(2.0, gt=0)
    """Window before stimulation off over which the steady-state error is averaged, seconds."""
    first_peak_drop: float = param(0.05, gt=0, lt=1)
    """First-peak overshoot (the source's UM): a peak ends once the angle falls this fraction of
    the target below it."""
    settled_hold_s: float = param(5.0, gt=0)
    """A stay in the settling band this long counts as settled, seconds: its start is the held
    settling (the source's TA), a later exit a late oscillation. 5 s is shorter than every stay
    the source calls settled before a late oscillation (7-16 s: tests 2, 3, 4, 40 by Tabelas 26
    and 32; sec. 6.5's "extension held for 4 s" in test 40 would be shorter: docs/metrics.md)."""
    onset_refine_early_periods: float = param(1.0, ge=0)
    """The capture's first burst may move the log's onset this many log periods earlier."""
    onset_refine_late_bursts: float = param(1.0, ge=0)
    """The capture's first burst may move it this many burst periods later (not more: missed bursts)."""
    envelope_silence_periods: float = param(2.5, gt=1)
    """A gap between the capture's bursts longer than this many burst periods is stimulation off:
    the measured envelope is 0 Vpp from this many periods after the last burst, where the
    silence is known (:func:`pipeline.ingest.envelope.held_envelope`), not the last burst held.
    2.5 lets one undetected burst pass as the train going on."""


@dataclass(frozen=True)
class SmoothingParams:
    """``[smoothing]``: the Kalman/RTS angle smoother (:func:`pipeline.smooth_angle`)."""

    model: str = param("cv", choices=("cv", "ca"))
    """State model: constant velocity (cv) or constant acceleration (ca)."""
    method: str = param("auto", choices=("auto", "fast", "reference"))
    """Implementation: auto, fast (steady-state gain) or reference (filterpy, every step)."""


@dataclass(frozen=True)
class IdentifyParams:
    """``[identify]``: first-order fit, delay-true ARX and the session plant (pipeline/identify/)."""

    delay_bounds_s: list[float] = param([0.0, 2.0], ge=0, length=2, check=_non_decreasing)
    """Search range of the first-order fit's dead time, seconds."""
    rise_divisor: float = param(2.2, gt=0)
    """The source's rule Tp = (t90 - t10) / rise_divisor (ln 9 = 2.197 is exact)."""
    kp_variant: str = param("plateau", choices=("plateau", "rise"))
    """Gain of the source's rule read at the plateau or at the end of the rise."""
    arx_na: list[int] = param([1, 2, 3, 4], ge=1, le=20)
    """ARX orders of A(q^-1) searched."""
    arx_nb: list[int] = param([1, 2, 3, 4], ge=1, le=20)
    """ARX orders of B(q^-1) searched."""
    arx_nk: list[int] = param(list(range(1, 42)), ge=1, le=400)
    """ARX total input delays scanned (delay first), samples (MATLAB nk; 2 s at 50 ms rows)."""
    arx_parsimony_pct: float = param(1.0, ge=0)
    """ARX orders: the smallest model within this many points of the best validation fit."""
    session_classes: list[str] = param(["first_order", "second_order", "third_order", "arx",
                                        "hammerstein", "recruitment"], check=_classes)
    """Model classes the session plant is chosen from (leave-one-trial-out simulation fit)."""
    class_margin_pct: float = param(1.0, ge=0)
    """The simplest class within this many fit points of the best becomes the session plant."""
    drift_clock: str = param("trial", choices=("trial", "session"))
    """Clock of the session's gain trend: trial (each trial's own stimulation time: fatigue
    during a trial, recovered in the rests between trials) or session (the session's
    accumulated stimulation time, recovery not modelled)."""
    represent_min_fit_pct: float = param(67.9, lt=100)
    """A trial whose held-back simulation fit of the session plant's class (fitted on the other
    trials) is below this many percent is not represented by the session plant: its replay on
    it and the design on it say little about that trial. 67.9 best separated replay r >= 0.95
    from r < 0.95 on the souza2019 twins at seed 3 (docs/identification.md, "Does the session
    plant represent each trial?")."""


@dataclass(frozen=True)
class DesignParams:
    """``[design]``: PI design by the frequency-response method (:func:`pipeline.design_pi`)."""

    pm_deg: list[float] = param([45.0, 50.0, 55.0, 60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0],
                                gt=0, lt=180)
    """Phase margins of the design grid, degrees."""
    wc_tp: list[float] = param([1.5, 2.0, 2.5, 3.0, 3.5, 4.0], gt=0)
    """Crossover frequencies of the design grid, times the plant's Tp."""
    kc_max: float = param(4.0, gt=0)
    """Cap on the PI gain Kc, Vpp/(deg s)."""
    design_with_delay: bool = param(True)
    """Design on the session plant with its delay; false: the source's delay-free formulas
    (margins still reported on the delayed plant, labelled delay-free)."""


@dataclass(frozen=True)
class SlipsParams:
    """``[slips]``: suspected goniometer slips, flagged never corrected (pipeline/analysis/slips.py)."""

    window_rows: int = param(8, ge=3)
    """Rows fitted on each side of a boundary (at least 3, and more than degree + 1: detect_slips
    refuses fewer)."""
    z_min: float = param(10.0, gt=0)
    """Minimum |step| / sd(step) where the leg moves."""
    z_min_still: float = param(6.0, gt=0)
    """Minimum |step| / sd(step) where the leg is still (both side lines slower than
    still_deg_s)."""
    still_deg_s: float = param(3.0, ge=0)
    """Speed of both side lines below which the leg counts as still, deg/s."""
    min_step_deg: float = param(0.5, ge=0)
    """Minimum |step|, degrees."""
    fit_rms_factor: float = param(2.6, gt=0)
    """Maximum RMS residual of each side's fit, in units of sqrt(r)."""
    r_floor_deg2: float = param(0.005, ge=0)
    """Lower bound on the measurement noise variance r, deg^2."""
    degree: int = param(1, ge=0, le=5)
    """Degree of the polynomial fitted on each side."""
    noise_source: str = param("residual", choices=("residual", "smoother"))
    """Where the measurement noise variance r comes from: residual (a low quantile,
    noise_quantile, of the residual variances of the record's own side fits, scaled to the noise
    variance) or smoother (the smoother's R, from the baseline rows)."""
    noise_quantile: float = param(0.25, gt=0, lt=1)
    """Quantile of the side fits' residual variances that noise_source residual reads."""


@dataclass(frozen=True)
class ReplayParams:
    """``[replay]``: closed-loop replays and the recommended PI (:mod:`pipeline.replay`)."""

    anti_windup: bool = param(False)
    """Clamp the integrator when the stimulator saturates (the source's law has none)."""
    pi_form: str = param("ip", choices=("ip", "error", "isa"))
    """Discrete PI law of a controller whose manifest does not state its form: ip (the source's
    I-P law), error (PI on the error) or isa (the manifest's ``form`` wins)."""
    setpoint_before_onset: str = param("log", choices=("log", "zero", "target"))
    """Setpoint the replayed controller remembers from before its first row: zero (switched on
    with the stimulation, its memory zeroed: the error-based and ISA laws kick by Kp r on the
    first row, as the simulator's stimulator runs them), target (set before the onset: no kick;
    the simulator's I-P law) or log (whichever of the two reproduces the logged command better,
    the recorded controller fed the recorded angle)."""
    start_ramp: str = param("log", choices=("log", "none"))
    """Stimulator start ramp in the replays: log (its duration read from each closed-loop log:
    the logged command over the recorded controller's output on the recorded angle) or none."""
    overshoot_max_deg: float = param(2.0, ge=0)
    """Largest predicted overshoot of a recommended PI, degrees."""
    robust_draws: int = param(200, ge=20)
    """Plant draws (session plant's covariance and the per-trial spread) every candidate is
    replayed on for the robust recommendation."""
    robust_quantile: float = param(0.9, gt=0, lt=1)
    """Share of the draws whose overshoot must stay within overshoot_max_deg."""
    robust_seed: int = param(0, ge=0)
    """Seed of the draws (the analysis is reproducible)."""


@dataclass(frozen=True)
class ReadbackParams:
    """``[readback]``: the controller read back from each log (:mod:`pipeline.design.readback`)."""

    confidence: float = param(0.95, gt=0, lt=1)
    """Confidence level of the intervals on Kc, Tc and b."""
    manifest_rel_tol: float = param(0.02, ge=0)
    """Relative difference below which the manifest agrees whatever the CI (manifests print two
    or three significant digits)."""
    min_rows: int = param(10, ge=3)
    """Fewest usable log rows for a fit."""
    min_r2: float = param(0.99, gt=0, le=1)
    """Least share of the command's variance the law must explain (else: not this controller)."""
    skip_s: float = param(2.0, ge=0)
    """Rows this long after the onset are left out of the fit (the stimulator's start ramp
    scales the output there), seconds."""


CONVENTIONS: dict[str, dict[str, str]] = {
    "identify": {
        "arx_delay_convention": "nk = total input delay in samples (MATLAB)",
        "fit_pct_definition": "100 (1 - ||y - yhat|| / ||y - mean y||), simulation",
    },
    "design": {"pi_form": "C(s) = Kc (Tc s + 1)/s, I-P discrete law (Tustin)"},
}
"""How results are defined: printed with the parameters, never overridden, not in the cache key."""


@dataclass(frozen=True)
class Params:
    """Every analysis parameter, by ``--params`` section."""

    metrics: MetricsParams = field(default_factory=MetricsParams)
    smoothing: SmoothingParams = field(default_factory=SmoothingParams)
    identify: IdentifyParams = field(default_factory=IdentifyParams)
    design: DesignParams = field(default_factory=DesignParams)
    slips: SlipsParams = field(default_factory=SlipsParams)
    replay: ReplayParams = field(default_factory=ReplayParams)
    readback: ReadbackParams = field(default_factory=ReadbackParams)

    SECTIONS: ClassVar[tuple[str, ...]] = ()  # filled below from the fields

    @classmethod
    def from_overrides(cls, overrides: Mapping | None = None, *, source: str = "params"
                       ) -> Params:
        """Return the defaults with ``overrides`` (``{section: {key: value}}``) applied and checked.

        Raises
        ------
        ParamsError
            An unknown section or key, a convention, or a value of the wrong type or range.
        """
        if overrides is not None and not isinstance(overrides, Mapping):
            raise ParamsError(source, None, "expected a table of sections")
        sections = {}
        for name, values in (overrides or {}).items():
            if name not in cls.SECTIONS:
                raise ParamsError(source, str(name), "unknown section; expected one of "
                                  + ", ".join(f"[{s}]" for s in cls.SECTIONS))
            if not isinstance(values, Mapping):
                raise ParamsError(source, name, "expected a table of key = value")
            sections[name] = _section(_section_type(name), name, values, source)
        return cls(**sections)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """``{section: {key: value}}``, plain JSON types (the analyze stage's cache key)."""
        return {name: dataclasses.asdict(getattr(self, name)) for name in self.SECTIONS}


Params.SECTIONS = tuple(f.name for f in dataclasses.fields(Params))


def _section_type(name: str) -> type:
    return typing.get_type_hints(Params)[name]


def _section(kind: type, name: str, values: Mapping, source: str):
    hints = typing.get_type_hints(kind)
    known = {f.name: f for f in dataclasses.fields(kind)}
    checked = {}
    for key, value in values.items():
        where = f"{name}.{key}"
        if key in CONVENTIONS.get(name, {}):
            if value == CONVENTIONS[name][key]:
                continue  # a document's echo of the convention, fed back unchanged
            raise ParamsError(source, where, "is a convention (printed in the reports), not a "
                              "parameter; it cannot be changed")
        if key not in known:
            raise ParamsError(source, where, "unknown parameter; expected one of "
                              + ", ".join(sorted(known)))
        checked[key] = _checked(value, hints[key], known[key].metadata, source, where)
    return kind(**checked)


def _type_name(hint) -> str:
    if typing.get_origin(hint) is list:
        return f"a list of {_type_name(typing.get_args(hint)[0])}s"
    return {float: "number", int: "integer", bool: "true or false", str: "text"}[hint]


def _scalar(value, hint, meta: Mapping) -> tuple[object, str | None]:
    """Return ``(converted value, None)``, or ``(None, what was expected)``."""
    if hint is bool:
        return (value, None) if isinstance(value, bool) else (None, "true or false")
    if hint is str:
        if not isinstance(value, str):
            return None, "text"
        if meta.get("choices") and value not in meta["choices"]:
            return None, "one of " + ", ".join(repr(c) for c in meta["choices"])
        return value, None
    ok = isinstance(value, int) if hint is int else isinstance(value, int | float)
    if isinstance(value, bool) or not ok or not math.isfinite(value):
        return None, "a finite " + _type_name(hint)
    value = hint(value)
    bounds = [(meta.get("gt"), "> ", lambda b: value > b), (meta.get("ge"), ">= ",
                                                            lambda b: value >= b),
              (meta.get("lt"), "< ", lambda b: value < b), (meta.get("le"), "<= ",
                                                           lambda b: value <= b)]
    for bound, text, holds in bounds:
        if bound is not None and not holds(bound):
            return None, f"a {_type_name(hint)} {text}{bound}"
    return value, None


def _checked(value, hint, meta: Mapping, source: str, where: str):
    def fail(expected: str):
        raise ParamsError(source, where, f"expected {expected}, got {value!r}")

    if typing.get_origin(hint) is list:
        item = typing.get_args(hint)[0]
        if not isinstance(value, list | tuple) or not value:
            fail(_type_name(hint))
        if meta.get("length") is not None and len(value) != meta["length"]:
            fail(f"{meta['length']} values")
        out = []
        for v in value:
            converted, expected = _scalar(v, item, meta)
            if expected is not None:
                fail(f"a list of {expected.removeprefix('a ').removeprefix('finite ')}s"
                     if "finite" in expected else f"a list of {expected}")
            out.append(converted)
        value_out = out
    else:
        value_out, expected = _scalar(value, hint, meta)
        if expected is not None:
            fail(expected)
    if meta.get("check") is not None and (expected := meta["check"](value_out)) is not None:
        fail(expected)
    return value_out


@functools.cache
def field_docs(kind: type) -> dict[str, str]:
    """Return the docstring under each field of a params dataclass (read from its source)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(kind)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def describe() -> list[tuple[str, str, object, str]]:
    """``(section, key, default, docstring)`` of every parameter, for help texts and reports."""
    defaults = Params()
    rows = []
    for name in Params.SECTIONS:
        kind = _section_type(name)
        docs = field_docs(kind)
        for f in dataclasses.fields(kind):
            rows.append((name, f.name, getattr(getattr(defaults, name), f.name),
                         docs.get(f.name, "")))
    return rows


def section_summary() -> str:
    """One line per section, ``[name] keys...``: the ``--params`` help text."""
    lines = []
    for name in Params.SECTIONS:
        keys = [f.name for f in dataclasses.fields(_section_type(name))]
        lines.append(f"[{name}] " + ", ".join(keys))
    return "; ".join(lines)


def default_params() -> dict:
    """Every parameter and convention, by section (the form echoed in analysis.json).

    Returns a fresh dict, so callers may modify it.
    """
    return resolve_params(None)


def resolve_params(overrides: Mapping | Params | None = None) -> dict:
    """Return the defaults with ``overrides`` applied, validated, plus the conventions, as a dict.

    Parameters
    ----------
    overrides : dict or Params, optional
        ``{section: {key: value}}``, e.g. ``{"identify": {"delay_bounds_s": [0.0, 6.0]}}``
        (what ``fes run --params FILE.toml`` reads).

    Raises
    ------
    ParamsError
        An unknown section or key, or a value of the wrong type or range (a ``ValueError``).
    """
    params = overrides if isinstance(overrides, Params) else Params.from_overrides(overrides)
    doc = params.to_dict()
    for section, texts in CONVENTIONS.items():
        doc[section].update(texts)
    return doc


#: Defaults of :func:`pipeline.analysis.slips.detect_slips` (documented in :class:`SlipsParams`).
SLIP_DEFAULTS = dataclasses.asdict(SlipsParams())

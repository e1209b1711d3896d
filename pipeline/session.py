"""Session folders: discovery, the ``session.toml`` model and its validation (DESIGN.md section 3).

The JSON Schema ``schemas/session.schema.json`` is the constraint table (scikit-learn style):
:func:`read_manifest` validates the TOML against it, then checks what a schema cannot see (paths
staying inside the session folder, referenced files existing, unique trial ids), and reports
every problem at once, each with its dotted key (``trials[2].scope.format``) and the allowed
values.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import jsonschema

from pipeline._io import to_jsonable
from pipeline._resources import load_schema
from pipeline.constants import DEFAULT_STIMULATOR, MUSCLE_CODES, agonist_channel
from pipeline.controllers import controller_from_spec
from pipeline.errors import ManifestError

__all__ = [
    "DEFAULT_COLUMNS",
    "DEFAULT_STIMULATOR",
    "ScopeRef",
    "SessionManifest",
    "TrialManifest",
    "discover_sessions",
    "read_manifest",
]

MANIFEST_NAME = "session.toml"
VOLUNTEER_NAME = "volunteer.toml"

#: Log column names used when ``[log_format].columns`` omits a key (the simulator writes these).
DEFAULT_COLUMNS = {
    "time": "t_s",
    "angle": "angle_deg",
    "command": "command_vpp",
    "setpoint": "setpoint_deg",
    "antagonist": "antagonist_vpp",
    "stim": "stim",
}
_DEFAULT_LOG_FORMAT = {"sep": None, "decimal": None, "angle_unit": "deg"}


@dataclass(frozen=True)
class ScopeRef:
    """The oscilloscope capture of one trial.

    Attributes
    ----------
    file : Path
        Absolute, resolved path, inside the session folder.
    format : str
        ``"tektronix"`` or ``"rohde_schwarz"``.
    channels : dict of str to str
        Channel name as in the file (``CH1``, ``C2``) -> muscle (``quadriceps``).
    """

    file: Path
    format: str
    channels: dict[str, str]

    def __post_init__(self):
        if not self.file.is_absolute():
            raise ValueError(f"ScopeRef.file must be absolute, got {self.file}")
        if self.format not in ("tektronix", "rohde_schwarz"):
            raise ValueError(f"ScopeRef.format must be 'tektronix' or 'rohde_schwarz', got {self.format!r}")


@dataclass(frozen=True)
class TrialManifest:
    """One ``[[trials]]`` entry.

    Attributes
    ----------
    id : str
        Trial id (``ol``, ``t01``), unique in the session.
    kind : str
        ``"open_loop"`` or ``"closed_loop"``.
    muscles : str
        ``q``, ``q+i``, ``biceps``, ``triceps`` or ``biceps+triceps``.
    log : Path
        Absolute, resolved path of the controller log, inside the session folder.
    scope : ScopeRef or None
        The capture, when the trial has one.
    target_deg : float or None
        Target joint angle, degrees (required for closed-loop trials).
    antagonist_ratio : float
        Antagonist voltage as a fraction of the agonist voltage (0 = agonist only).
    controller : dict or None
        ``{"type": "pi", "kc", "tc"}`` or ``{"type": "rst", "r", "s", "t"}`` (lists of float,
        ascending powers of q^-1).
    start : datetime or None
        Wall-clock start as written (naive; an offset-aware value is converted to UTC and made
        naive). None: the ingest lays trials end to end (see INTERFACES.md).
    """

    id: str
    kind: str
    muscles: str
    log: Path
    scope: ScopeRef | None
    target_deg: float | None
    antagonist_ratio: float = 0.0
    controller: dict | None = None
    start: _dt.datetime | None = None

    def __post_init__(self):
        if self.kind not in ("open_loop", "closed_loop"):
            raise ValueError(f"TrialManifest.kind must be 'open_loop' or 'closed_loop', got {self.kind!r}")
        if self.kind == "closed_loop" and (self.target_deg is None or self.controller is None):
            raise ValueError(f"closed_loop trial {self.id!r} needs target_deg and controller")
        if not self.log.is_absolute():
            raise ValueError(f"TrialManifest.log must be absolute, got {self.log}")
        if self.scope is not None and self.agonist_channel is None:
            raise ValueError(agonist_channel(self.muscles, self.scope.channels)[1])

    @property
    def agonist_channel(self) -> str | None:
        """The scope channel recording the agonist (:func:`pipeline.constants.agonist_channel`);
        None without a capture."""
        return None if self.scope is None else agonist_channel(self.muscles, self.scope.channels)[0]


@dataclass(frozen=True)
class SessionManifest:
    """A validated ``session.toml`` with every default filled in.

    Attributes
    ----------
    path : Path
        The ``session.toml`` file (absolute).
    folder : Path
        The session folder (absolute, resolved).
    name : str
        The session folder's name (``2019-05-03_right``).
    volunteer, side, joint : str
        As in the manifest.
    date : datetime.date
        Session date.
    condition : str or None
        From the manifest, else from ``volunteer.toml``, else None.
    goniometer : dict or None
        ``{"deg_per_count": float, "zero_count": float}``.
    stimulator : dict
        ``{"max_vpp": float, "burst_hz": float, "pulse_us": float}``, defaults filled.
    log_format : dict
        ``{"sep": str | None, "decimal": str | None, "angle_unit": "deg" | "counts",
        "columns": {time, angle, command, setpoint, antagonist, stim}}``, defaults filled.
    trials : tuple of TrialManifest
        In manifest order.
    volunteer_info : dict
        Contents of ``volunteer.toml`` in the parent folder, or ``{}``.
    """

    path: Path
    folder: Path
    name: str
    volunteer: str
    date: _dt.date
    side: str
    joint: str
    condition: str | None
    goniometer: dict | None
    stimulator: dict
    log_format: dict
    trials: tuple[TrialManifest, ...]
    volunteer_info: dict = field(default_factory=dict)

    def __post_init__(self):
        ids = [t.id for t in self.trials]
        if len(set(ids)) != len(ids):
            raise ValueError(f"trial ids must be unique, got {ids}")
        if self.log_format.get("angle_unit") == "counts" and self.goniometer is None:
            raise ValueError("angle_unit 'counts' needs a goniometer calibration")

    def trial(self, trial_id: str) -> TrialManifest:
        """Return the trial with id ``trial_id`` (KeyError naming the known ids otherwise)."""
        for t in self.trials:
            if t.id == trial_id:
                return t
        raise KeyError(f"no trial {trial_id!r} in {self.path}; trials: {[t.id for t in self.trials]}")


def discover_sessions(root: str | os.PathLike) -> list[Path]:
    """Find every session folder (a folder holding ``session.toml``) under ``root``.

    ``root`` itself counts when it holds a manifest. Loose files, folders without a manifest and
    hidden folders (``.git``, ``.venv``) are ignored; symlinked folders are not followed.

    Parameters
    ----------
    root : path-like
        The cohort folder.

    Returns
    -------
    list of Path
        Absolute session folders, sorted.
    """
    root = Path(root)
    if not root.is_dir():
        raise ManifestError(root, None, "session root is not a folder")
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        if MANIFEST_NAME in filenames and (Path(dirpath) / MANIFEST_NAME).is_file():
            found.append(Path(dirpath).resolve())
    return sorted(found)


def read_manifest(folder_or_toml: str | os.PathLike) -> SessionManifest:
    """Read and validate a session manifest.

    Parameters
    ----------
    folder_or_toml : path-like
        A session folder or its ``session.toml``.

    Returns
    -------
    SessionManifest

    Raises
    ------
    ManifestError
        Naming the file, the dotted key and what is allowed. All problems are collected: with
        several, ``key`` is None and the message lists ``key: problem`` items separated by ``; ``.
    """
    path = Path(folder_or_toml)
    if path.is_dir():
        path = path / MANIFEST_NAME
    path = path.absolute()
    doc = _load_toml(path)
    folder = path.parent.resolve()
    _raise_if(path, _schema_problems(doc, "session.schema") + _semantic_problems(doc, folder))

    vol_path = folder.parent / VOLUNTEER_NAME
    volunteer_info = {}
    if vol_path.is_file():
        volunteer_info = _load_toml(vol_path)
        _raise_if(vol_path, _schema_problems(volunteer_info, "volunteer.schema"))
    return _build(path, folder, doc, volunteer_info)


# ----------------------------------------------------------------------------- loading
def _load_toml(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ManifestError(path, None, "file not found") from None
    except OSError as exc:
        raise ManifestError(path, None, f"cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ManifestError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(path, None, f"invalid TOML: {exc}") from None


_FORMATS = jsonschema.FormatChecker(formats=())


@_FORMATS.checks("date", raises=ValueError)
def _is_date(value) -> bool:
    # A TOML date becomes "YYYY-MM-DD"; a date-time (longer) is not a date.
    if not isinstance(value, str):
        return True
    _dt.date.fromisoformat(value)
    return len(value) == 10


@_FORMATS.checks("date-time", raises=ValueError)
def _is_datetime(value) -> bool:
    # A TOML date-time becomes "YYYY-MM-DDTHH:MM:SS[+HH:MM]"; a bare date or time is not one.
    if not isinstance(value, str):
        return True
    _dt.datetime.fromisoformat(value)
    return "T" in value


_FORMAT_HINT = {"date": "a TOML date like 2019-05-03",
                "date-time": "a TOML date-time like 2019-05-03T09:32:00"}
_TYPE_NAMES = {"string": "a string", "number": "a number", "integer": "an integer",
               "object": "a table", "array": "an array", "boolean": "true or false"}


# ----------------------------------------------------------------------------- validation
def _dotted(parts) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _show(value) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return repr(value)


def _schema_problems(doc: dict, schema_name: str) -> list[tuple[str | None, str]]:
    """Validate ``doc`` against a schema; return (dotted key, message) pairs, sorted by key."""
    validator = jsonschema.Draft202012Validator(load_schema(schema_name), format_checker=_FORMATS)
    problems = []
    for err in validator.iter_errors(to_jsonable(doc)):
        problems.extend(_describe(err))
    # One problem per key and message, in document order.
    return sorted(set(problems), key=lambda p: (p[0] or "", p[1]))


def _describe(err: jsonschema.ValidationError) -> list[tuple[str | None, str]]:
    path = list(err.absolute_path)
    key = _dotted(path) or None
    schema = err.schema if isinstance(err.schema, dict) else {}
    why = f" ({schema['description']})" if "description" in schema else ""
    v = err.validator
    if v == "additionalProperties":
        allowed = sorted(schema.get("properties", {}))
        extra = [k for k in err.instance if k not in schema.get("properties", {})]
        hint = f"; allowed keys: {', '.join(allowed)}" if allowed else ""
        return [(_dotted(path + [k]), f"unknown key{hint}") for k in extra]
    if v == "required":
        missing = [k for k in err.validator_value if k not in err.instance]
        return [(_dotted(path + [k]), f"missing required key{why}") for k in missing]
    if v == "enum":
        allowed = ", ".join(repr(a) for a in err.validator_value)
        return [(key, f"{_show(err.instance)} is not allowed; allowed values: {allowed}")]
    if v == "const":
        return [(key, f"{_show(err.instance)} is not allowed; expected {err.validator_value!r}")]
    if v == "type":
        return [(key, f"expected {_TYPE_NAMES.get(err.validator_value, err.validator_value)}, "
                      f"got {_show(err.instance)}")]
    if v == "format":
        return [(key, f"expected {_FORMAT_HINT.get(err.validator_value, err.validator_value)}, "
                      f"got {_show(err.instance)}")]
    if v == "pattern":
        return [(key, f"{_show(err.instance)} is not allowed; it must match {err.validator_value}")]
    if v in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        op = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<"}[v]
        return [(key, f"must be {op} {err.validator_value}, got {_show(err.instance)}")]
    if v in ("minItems", "minProperties", "minLength"):
        return [(key, f"must not be empty{why}")]
    return [(key, err.message)]


def _check_path(value: str, key: str, folder: Path, problems: list) -> None:
    """A manifest path must be relative, free of ``..``, and resolve inside ``folder``."""
    if PurePosixPath(value).is_absolute() or PureWindowsPath(value).is_absolute() \
            or PureWindowsPath(value).drive:
        problems.append((key, f"{value!r} is an absolute path; paths must be relative to the session folder"))
        return
    if ".." in PurePosixPath(value.replace("\\", "/")).parts:
        problems.append((key, f"{value!r} leaves the session folder ('..' is not allowed)"))
        return
    target = (folder / value).resolve()
    if not target.is_relative_to(folder):
        problems.append((key, f"{value!r} resolves to {target}, outside the session folder "
                              "(symlink escape)"))
    elif not target.is_file():
        problems.append((key, f"file {value!r} not found in the session folder"))


def _semantic_problems(doc: dict, folder: Path) -> list[tuple[str | None, str]]:
    """What the schema cannot check: files, paths, unique ids, dialect consistency.

    Runs on a document that may also have schema problems, so it skips values of the wrong type
    (the schema reports those) and still reports the path problems next to them.
    """
    problems: list[tuple[str | None, str]] = []
    log_format = doc.get("log_format")
    if isinstance(log_format, dict) and log_format.get("sep") == "," \
            and log_format.get("decimal") == ",":
        problems.append(("log_format.decimal",
                         "',' cannot be the decimal mark when sep is ','; use sep ';' or tab"))
    trials = doc.get("trials")
    seen: dict[str, int] = {}
    for i, trial in enumerate(trials if isinstance(trials, list) else []):
        if not isinstance(trial, dict):
            continue
        tid = trial.get("id")
        if isinstance(tid, str):
            if tid in seen:
                problems.append((f"trials[{i}].id",
                                 f"duplicate trial id {tid!r} (also trials[{seen[tid]}])"))
            seen.setdefault(tid, i)
        if isinstance(trial.get("log"), str):
            _check_path(trial["log"], f"trials[{i}].log", folder, problems)
        scope = trial.get("scope")
        if isinstance(scope, dict) and isinstance(scope.get("file"), str):
            _check_path(scope["file"], f"trials[{i}].scope.file", folder, problems)
        if isinstance(scope, dict) and isinstance(scope.get("channels"), dict) and scope["channels"] \
                and trial.get("muscles") in MUSCLE_CODES:
            channel, reason = agonist_channel(trial["muscles"], scope["channels"])
            if channel is None:
                problems.append((f"trials[{i}].scope.channels", f"{reason}; the capture is aligned "
                                 "on the agonist's channel, so one channel must name it"))
        for name in ("target_deg", "antagonist_ratio"):
            value = trial.get(name)
            if isinstance(value, float) and not math.isfinite(value):
                problems.append((f"trials[{i}].{name}", f"must be a finite number, got {value}"))
    return problems


def _raise_if(path: Path, problems: list[tuple[str | None, str]]) -> None:
    if not problems:
        return
    if len(problems) == 1:
        raise ManifestError(path, *problems[0])
    items = "; ".join(f"{k}: {m}" if k else m for k, m in problems)
    raise ManifestError(path, None, f"{len(problems)} problems: {items}")


# ----------------------------------------------------------------------------- model
def _as_datetime(value) -> _dt.datetime | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = _dt.datetime.fromisoformat(value)
    if value.tzinfo is not None:
        value = value.astimezone(_dt.UTC).replace(tzinfo=None)
    return value


def _as_date(value) -> _dt.date:
    return _dt.date.fromisoformat(value) if isinstance(value, str) else value


def _controller(spec: dict | None) -> dict | None:
    """Return the manifest's controller normalised by its law (:mod:`pipeline.controllers`)."""
    if spec is None:
        return None
    return controller_from_spec(spec).to_spec()


def _build(path: Path, folder: Path, doc: dict, volunteer_info: dict) -> SessionManifest:
    log_format = {**_DEFAULT_LOG_FORMAT, **doc.get("log_format", {})}
    log_format["columns"] = {**DEFAULT_COLUMNS, **doc.get("log_format", {}).get("columns", {})}
    stimulator = {k: float(v) for k, v in {**DEFAULT_STIMULATOR, **doc.get("stimulator", {})}.items()}
    goniometer = doc.get("goniometer")
    if goniometer is not None:
        goniometer = {k: float(v) for k, v in goniometer.items()}
    trials = []
    for t in doc["trials"]:
        scope = None
        if "scope" in t:
            s = t["scope"]
            scope = ScopeRef(file=(folder / s["file"]).resolve(), format=s["format"],
                             channels=dict(s["channels"]))
        trials.append(TrialManifest(
            id=t["id"], kind=t["kind"], muscles=t["muscles"], log=(folder / t["log"]).resolve(),
            scope=scope,
            target_deg=float(t["target_deg"]) if "target_deg" in t else None,
            antagonist_ratio=float(t.get("antagonist_ratio", 0.0)),
            controller=_controller(t.get("controller")),
            start=_as_datetime(t.get("start")),
        ))
    return SessionManifest(
        path=path, folder=folder, name=folder.name, volunteer=doc["volunteer"],
        date=_as_date(doc["date"]), side=doc["side"], joint=doc["joint"],
        condition=doc.get("condition", volunteer_info.get("condition")),
        goniometer=goniometer, stimulator=stimulator, log_format=log_format,
        trials=tuple(trials), volunteer_info=dict(volunteer_info),
    )

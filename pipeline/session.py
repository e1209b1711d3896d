"""Session folders: discovery, the ``session.toml`` model and its validation (DESIGN.md section 3).

The JSON Schema ``schemas/session.schema.json`` is the constraint table (scikit-learn style):
:func:`read_manifest` validates the TOML against it, then checks what a schema cannot see (paths
staying inside the session folder, referenced files existing, unique trial ids), and reports
every problem at once, each with its dotted key (``trials[2].scope.format``) and the allowed
values.
"""

from __future__ import annotations

import codecs
import copy
import datetime as _dt
import functools
import json
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import jsonschema

from pipeline._resources import load_schema
from pipeline.constants import DEFAULT_COLUMNS, DEFAULT_STIMULATOR, MUSCLE_CODES, agonist_channel
from pipeline.controllers import controller_from_spec
from pipeline.errors import ManifestError
from pipeline.ingest.scope import scope_format_names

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
#: Largest manifest read, bytes (a manifest is a few kB; a larger file is not one).
MAX_MANIFEST_BYTES = 1 << 20
#: Largest magnitude of any number in a manifest (beyond it a value is a typo, and a float
#: conversion or the MCAP clock would overflow); fields have tighter bounds in the schema.
MAX_NUMBER = 1e15
#: Session dates and trial starts lie in [EARLIEST_DATE, LATEST_DATE]: every MCAP time is then a
#: positive int64 of nanoseconds, with room for a day of trials.
EARLIEST_DATE = _dt.date(1980, 1, 1)
LATEST_DATE = _dt.date(2199, 12, 31)
#: What a volunteer id, a session folder name or a trial id may look like: they name output
#: folders and files, on every file system (letters and digits of any script, "_", "-", ".", and
#: inner spaces).
NAME_PATTERN = re.compile(r"\w(?:[\w .-]*\w)?")
#: Longest such name in UTF-8 bytes (with suffixes and temporary names it stays under the
#: 255-byte limit of a file name).
MAX_NAME_BYTES = 64

_DEFAULT_LOG_FORMAT = {"sep": None, "decimal": None, "angle_unit": "deg", "encoding": "auto"}


@dataclass(frozen=True)
class ScopeRef:
    """The oscilloscope capture of one trial.

    Attributes
    ----------
    file : Path
        Absolute, resolved path, inside the session folder.
    format : str
        A registered scope format (:data:`pipeline.ingest.scope.SCOPE_FORMATS`).
    channels : dict of str to str
        Channel name as in the file (``CH1``, ``C2``) -> muscle (``quadriceps``).
    """

    file: Path
    format: str
    channels: dict[str, str]

    def __post_init__(self):
        if not self.file.is_absolute():
            raise ValueError(f"ScopeRef.file must be absolute, got {self.file}")
        if self.format not in scope_format_names():
            raise ValueError(f"ScopeRef.format must be one of {scope_format_names()}, "
                             f"got {self.format!r}")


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
        """Scope channel recording the agonist (:func:`pipeline.constants.agonist_channel`).

        None without a capture.
        """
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


@dataclass(frozen=True)
class SessionScan:
    """What :func:`scan_sessions` found under a cohort folder.

    Attributes
    ----------
    folders : tuple of Path
        Absolute session folders (holding ``session.toml``), sorted.
    unreadable : tuple of (Path, str)
        Folders that could not be listed, with the operating system's reason. A session may hide
        in any of them, so the runner reports each as a failed entry instead of skipping it.
    """

    folders: tuple
    unreadable: tuple


def scan_sessions(root: str | os.PathLike) -> SessionScan:
    """Find every session folder under ``root``, and every folder that could not be listed.

    ``root`` itself counts when it holds a manifest. Loose files, folders without a manifest and
    hidden folders (``.git``, ``.venv``) are ignored; symlinked folders are not followed.

    Parameters
    ----------
    root : path-like
        The cohort folder.

    Returns
    -------
    SessionScan
    """
    root = Path(root)
    if not root.is_dir():
        raise ManifestError(root, None, "session root is not a folder")
    found = []
    unreadable = []

    def _unreadable(err: OSError):
        # os.walk skips a folder it cannot list unless told: a session there would vanish
        unreadable.append((Path(err.filename).resolve(), err.strerror or str(err)))

    for dirpath, dirnames, filenames in os.walk(root, onerror=_unreadable):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        if MANIFEST_NAME in filenames and (Path(dirpath) / MANIFEST_NAME).is_file():
            found.append(Path(dirpath).resolve())
    return SessionScan(tuple(sorted(found)), tuple(sorted(unreadable)))


def discover_sessions(root: str | os.PathLike) -> list[Path]:
    """Find every session folder (a folder holding ``session.toml``) under ``root``.

    The folders of :func:`scan_sessions` (which also lists the folders it could not read).

    Parameters
    ----------
    root : path-like
        The cohort folder.

    Returns
    -------
    list of Path
        Absolute session folders, sorted.
    """
    return list(scan_sessions(root).folders)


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
    _raise_if(path, _one_per_key(_schema_problems(doc, _session_schema(tuple(scope_format_names())))
                                 + _semantic_problems(doc, folder)))

    vol_path = folder.parent / VOLUNTEER_NAME
    volunteer_info = {}
    if vol_path.is_file():
        volunteer_info = _load_toml(vol_path)
        _raise_if(vol_path, _schema_problems(volunteer_info, load_schema("volunteer.schema")))
    return _build(path, folder, doc, volunteer_info)


# ----------------------------------------------------------------------------- loading
def _load_toml(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ManifestError(path, None, "file not found") from None
    except OSError as exc:
        raise ManifestError(path, None, f"cannot read: {exc.strerror}") from None
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ManifestError(path, None, f"{len(raw)} bytes; a manifest holds at most "
                                        f"{MAX_MANIFEST_BYTES} bytes")
    try:
        text = raw.decode("utf-16") if raw.startswith((b"\xff\xfe", b"\xfe\xff")) \
            else raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ManifestError(path, None, f"line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x}); "
                                        "save the manifest as UTF-8") from None
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        where = "" if " line " in str(exc) else f" (line {text.count(chr(10)) + 1}, the last)"
        raise ManifestError(path, None, f"invalid TOML: {exc}{where}") from None
    except (ValueError, RecursionError) as exc:  # a 5000-digit integer, arrays nested too deep
        raise ManifestError(path, None, f"invalid TOML: {str(exc)[:120]}") from None


class _TomlTime(str):
    """A TOML date, time or date-time, handed to the validator as its ISO text.

    It is a ``str`` so that the ``date``/``date-time`` formats can check it, but not a string as
    far as the schema's ``type`` goes: ``log = 2019-05-03T09:00:00`` (unquoted) is an error.
    """

    kind: str

    def __new__(cls, value):
        """Wrap a TOML date, time or date-time."""
        self = super().__new__(cls, value.isoformat())
        self.kind = ("date-time" if isinstance(value, _dt.datetime) else
                     "date" if isinstance(value, _dt.date) else "time")
        return self


def _for_validator(value):
    """Return the TOML document as the validator sees it (dates/times as :class:`_TomlTime`)."""
    if isinstance(value, dict):
        return {k: _for_validator(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_for_validator(v) for v in value]
    if isinstance(value, (_dt.date, _dt.time)):  # datetime is a date subclass
        return _TomlTime(value)
    return value


_FORMATS = jsonschema.FormatChecker(formats=())


def _in_range(moment: _dt.datetime) -> bool:
    return _dt.datetime.combine(EARLIEST_DATE, _dt.time()) <= moment \
        < _dt.datetime.combine(LATEST_DATE, _dt.time()) + _dt.timedelta(days=1)


@_FORMATS.checks("date", raises=(ValueError, OverflowError))
def _is_date(value) -> bool:
    # A TOML date becomes "YYYY-MM-DD"; a date-time (longer) is not a date.
    if not isinstance(value, str):
        return True
    if isinstance(value, _TomlTime) and value.kind != "date":
        return False
    return len(value) == 10 and _in_range(_dt.datetime.fromisoformat(value))


@_FORMATS.checks("date-time", raises=(ValueError, OverflowError))
def _is_datetime(value) -> bool:
    # A TOML date-time becomes "YYYY-MM-DDTHH:MM:SS[+HH:MM]"; a bare date or time is not one.
    if not isinstance(value, str):
        return True
    if isinstance(value, _TomlTime) and value.kind != "date-time":
        return False
    moment = _as_datetime(value)
    return "T" in value and _in_range(moment)


def _finite(_checker, instance) -> bool:
    return not isinstance(instance, bool) and (
        (isinstance(instance, int) and abs(instance) <= MAX_NUMBER)
        or (isinstance(instance, float) and abs(instance) <= MAX_NUMBER))  # False for nan


def _finite_integer(_checker, instance) -> bool:
    return _finite(_checker, instance) and (isinstance(instance, int) or instance.is_integer())


def _plain_string(_checker, instance) -> bool:
    return isinstance(instance, str) and not isinstance(instance, _TomlTime)


def _type(validator, types, instance, schema):
    """``type``, except that a TOML date/time is a string only where a date format is asked."""
    if isinstance(instance, _TomlTime) and "string" in jsonschema._utils.ensure_list(types) \
            and schema.get("format") in ("date", "date-time"):
        return
    yield from jsonschema._keywords.type(validator, types, instance, schema)


_Validator = jsonschema.validators.extend(
    jsonschema.Draft202012Validator, validators={"type": _type},
    type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine_many(
        {"number": _finite, "integer": _finite_integer, "string": _plain_string}))

_FORMAT_HINT = {"date": f"a TOML date like 2019-05-03, from {EARLIEST_DATE} to {LATEST_DATE}",
                "date-time": "a TOML date-time like 2019-05-03T09:32:00, from "
                             f"{EARLIEST_DATE} to {LATEST_DATE}"}
_TYPE_NAMES = {"string": "a string", "number": "a number",
               "integer": "an integer", "object": "a table", "array": "an array",
               "boolean": "true or false"}


def session_schema() -> dict:
    """Return the manifest's JSON Schema with what registries define filled in (a copy).

    ``scope.format`` is one of :data:`pipeline.ingest.scope.SCOPE_FORMATS`, ``muscles`` one of
    :data:`pipeline.constants.MUSCLE_CODES`, and the ``[stimulator]`` and
    ``[log_format].columns`` defaults are those of :mod:`pipeline.constants`.
    """
    return copy.deepcopy(_session_schema(tuple(scope_format_names())))


@functools.lru_cache(maxsize=4)
def _session_schema(formats: tuple[str, ...]) -> dict:
    # Cached per registry content: the registry may grow at run time (a test's fake format).
    schema = copy.deepcopy(load_schema("session.schema"))
    trial = schema["$defs"]["trial"]["properties"]
    trial["scope"]["properties"]["format"]["enum"] = list(formats)
    trial["muscles"]["enum"] = list(MUSCLE_CODES)
    for section, defaults in (("stimulator", DEFAULT_STIMULATOR), ("log_format", _DEFAULT_LOG_FORMAT)):
        for key, value in defaults.items():
            if value is not None:
                schema["properties"][section]["properties"][key]["default"] = value
    columns = schema["properties"]["log_format"]["properties"]["columns"]["properties"]
    for key, value in DEFAULT_COLUMNS.items():
        columns[key]["default"] = value
    return schema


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
    if isinstance(value, _TomlTime):
        return f"the TOML {value.kind} {value} (unquoted; quote it to make it a string)"
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_NUMBER:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:60]}... ({len(text)} characters)"


@functools.lru_cache(maxsize=8)
def _validator(schema_json: str) -> jsonschema.protocols.Validator:
    """Build a validator per schema (keyed by its JSON text: building costs more than a check)."""
    return _Validator(json.loads(schema_json), format_checker=_FORMATS)


def _schema_problems(doc: dict, schema: dict) -> list[tuple[str | None, str]]:
    """Validate ``doc`` against a schema; return (dotted key, message) pairs, sorted by key."""
    validator = _validator(json.dumps(schema, sort_keys=True))
    problems = []
    for err in validator.iter_errors(_for_validator(doc)):
        rank = 0 if err.validator in ("type", "format") else 1
        problems.extend((rank, key, message) for key, message in _describe(err, validator.schema))
    # Sorted by key, a wrong type before what follows from it (a date is not an allowed value).
    return [(key, message) for _, key, message in
            sorted(set(problems), key=lambda p: (p[1] or "", p[0], p[2]))]


def _describe(err: jsonschema.ValidationError, root: dict) -> list[tuple[str | None, str]]:
    path = list(err.absolute_path)
    key = _dotted(path) or None
    schema = err.schema if isinstance(err.schema, dict) else {}
    # The root schema's description is about the whole file, not about one missing key.
    why = f" ({schema['description']})" if "description" in schema and schema is not root else ""
    v = err.validator
    if v == "additionalProperties":
        allowed = sorted(schema.get("properties", {}))
        extra = [k for k in err.instance if k not in schema.get("properties", {})]
        hint = f"; allowed keys: {', '.join(allowed)}" if allowed else ""
        return [(_dotted(path + [_show_key(k)]), f"unknown key{hint}") for k in extra]
    if v == "required":
        missing = [k for k in err.validator_value if k not in err.instance]
        return [(_dotted(path + [k]), f"missing required key{why}") for k in missing]
    if v == "enum":
        allowed = ", ".join(repr(a) for a in err.validator_value)
        return [(key, f"{_show(err.instance)} is not allowed; allowed values: {allowed}")]
    if v == "const":
        return [(key, f"{_show(err.instance)} is not allowed; expected {err.validator_value!r}")]
    if v == "type":
        expected = _TYPE_NAMES.get(err.validator_value, err.validator_value)
        if isinstance(err.instance, int | float) and not isinstance(err.instance, bool):
            expected = f"a finite number of at most {MAX_NUMBER:g} in magnitude"
        return [(key, f"expected {expected}, got {_show(err.instance)}")]
    if v == "format":
        return [(key, f"expected {_FORMAT_HINT.get(err.validator_value, err.validator_value)}, "
                      f"got {_show(err.instance)}")]
    if v == "pattern":
        return [(key, f"{_show(err.instance)} is not allowed{why or ''}; it must match "
                      f"{err.validator_value}")]
    if v in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        op = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<"}[v]
        return [(key, f"must be {op} {err.validator_value}, got {_show(err.instance)}")]
    if v in ("minItems", "minProperties", "minLength"):
        return [(key, f"must not be empty{why}")]
    if v in ("maxItems", "maxProperties", "maxLength"):
        return [(key, f"{_show(err.instance)} is too long; at most {err.validator_value} "
                      f"{'characters' if v == 'maxLength' else 'entries'}")]
    return [(key, err.message[:200])]


def _show_key(key: str) -> str:
    """Return a key as it may appear in a message (an unknown key is file content)."""
    return key if len(key) <= 40 and key.isprintable() else repr(key[:40])


def _name_problem(value: str) -> str | None:
    """Why ``value`` cannot name a folder or file of the outputs (None when it can).

    Volunteer ids, session folder names and trial ids become path parts of OUT: letters, digits,
    ``_``, ``-``, ``.`` and inner spaces, at most :data:`MAX_NAME_BYTES` bytes in UTF-8.
    """
    if not NAME_PATTERN.fullmatch(value):
        return (f"{_show(value)} cannot be used as a folder name: expected letters, digits, "
                "'_', '-', '.' or inner spaces, starting and ending with a letter or digit")
    size = len(value.encode("utf-8", "surrogatepass"))
    if size > MAX_NAME_BYTES:
        return (f"{_show(value)} cannot be used as a folder name: it is {size} bytes long "
                f"(at most {MAX_NAME_BYTES})")
    return None


def _check_path(value: str, key: str, folder: Path, problems: list) -> Path | None:
    """Check that a manifest path is relative, free of ``..``, and resolves inside ``folder``.

    Returns the resolved file when it is one, else None (and the problem is in ``problems``).
    """
    if PurePosixPath(value).is_absolute() or PureWindowsPath(value).is_absolute() \
            or PureWindowsPath(value).drive:
        problems.append((key, f"{_show(value)} is an absolute path; paths must be relative to the "
                              "session folder"))
        return None
    parts = PurePosixPath(value.replace("\\", "/")).parts
    if ".." in parts:
        problems.append((key, f"{_show(value)} leaves the session folder ('..' is not allowed)"))
        return None
    if any(len(p.encode("utf-8")) > 255 for p in parts):
        problems.append((key, f"{_show(value)} has a part longer than 255 bytes"))
        return None
    try:
        target = (folder / value).resolve()
        is_file = target.is_file()
    except (OSError, ValueError) as exc:  # NUL bytes, names the file system refuses
        problems.append((key, f"{_show(value)} is not a usable path ({exc.__class__.__name__})"))
        return None
    if not target.is_relative_to(folder):
        problems.append((key, f"{_show(value)} resolves to {target}, outside the session folder "
                              "(symlink escape)"))
    elif not is_file:
        problems.append((key, f"file {_show(value)} not found in the session folder"))
    else:
        return target
    return None


def _semantic_problems(doc: dict, folder: Path) -> list[tuple[str | None, str]]:
    """Check what the schema cannot: names, files, paths, unique ids, dialect consistency.

    Runs on a document that may also have schema problems, so it skips values of the wrong type
    (the schema reports those) and still reports the path problems next to them.
    """
    problems: list[tuple[str | None, str]] = []
    why = _name_problem(folder.name)
    if why:
        problems.append((None, f"session folder name: {why}"))
    if isinstance(doc.get("volunteer"), str):
        why = _name_problem(doc["volunteer"])
        if why:
            problems.append(("volunteer", why))
    problems += _log_format_problems(doc.get("log_format"))
    trials = doc.get("trials")
    seen: dict[str, int] = {}
    logs: dict[Path, int] = {}
    for i, trial in enumerate(trials if isinstance(trials, list) else []):
        if not isinstance(trial, dict):
            continue
        tid = trial.get("id")
        if isinstance(tid, str):
            why = _name_problem(tid)
            if why:
                problems.append((f"trials[{i}].id", why))
            if tid in seen:
                problems.append((f"trials[{i}].id",
                                 f"duplicate trial id {_show(tid)} (also trials[{seen[tid]}])"))
            seen.setdefault(tid, i)
        if isinstance(trial.get("log"), str):
            log = _check_path(trial["log"], f"trials[{i}].log", folder, problems)
            if log is not None and log in logs:
                problems.append((f"trials[{i}].log", f"{_show(trial['log'])} is also the log of "
                                 f"trials[{logs[log]}]; every trial needs its own log"))
            elif log is not None:
                logs[log] = i
        problems += _scope_problems(trial, i, folder)
    return problems


def _log_format_problems(log_format) -> list[tuple[str | None, str]]:
    if not isinstance(log_format, dict):
        return []
    problems = []
    if log_format.get("sep") == "," and log_format.get("decimal") == ",":
        problems.append(("log_format.decimal",
                         "',' cannot be the decimal mark when sep is ','; use sep ';' or tab"))
    encoding = log_format.get("encoding")
    if isinstance(encoding, str) and encoding != "auto":
        try:
            codecs.lookup(encoding)
        except LookupError:
            problems.append(("log_format.encoding", f"unknown encoding {_show(encoding)}; expected "
                             "'auto' or a Python codec name ('cp1252', 'latin-1', 'utf-16')"))
    columns = log_format.get("columns")
    if isinstance(columns, dict):
        names = [v for v in columns.values() if isinstance(v, str)]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            problems.append(("log_format.columns", f"{_show(twice[0])} names two columns; every "
                             "role needs its own column"))
    return problems


def _scope_problems(trial: dict, i: int, folder: Path) -> list[tuple[str | None, str]]:
    scope = trial.get("scope")
    if not isinstance(scope, dict):
        return []
    problems: list[tuple[str | None, str]] = []
    if isinstance(scope.get("file"), str):
        _check_path(scope["file"], f"trials[{i}].scope.file", folder, problems)
    channels = scope.get("channels")
    if isinstance(channels, dict) and channels and trial.get("muscles") in MUSCLE_CODES \
            and all(isinstance(m, str) for m in channels.values()):
        channel, reason = agonist_channel(trial["muscles"], channels)
        if channel is None:
            problems.append((f"trials[{i}].scope.channels", f"{reason}; the capture is aligned "
                             "on the agonist's channel, so one channel must name it"))
    return problems


def _one_per_key(problems: list[tuple[str | None, str]]) -> list[tuple[str | None, str]]:
    """Keep the first problem of each key (the schema's first, its type errors before others).

    File-level problems (key None) are all kept.
    """
    kept: dict = {}
    for key, message in problems:
        kept.setdefault(key if key is not None else (None, message), (key, message))
    return list(kept.values())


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


def _trial(folder: Path, t: dict) -> TrialManifest:
    scope = None
    if "scope" in t:
        s = t["scope"]
        scope = ScopeRef(file=(folder / s["file"]).resolve(), format=s["format"],
                         channels=dict(s["channels"]))
    return TrialManifest(
        id=t["id"], kind=t["kind"], muscles=t["muscles"], log=(folder / t["log"]).resolve(),
        scope=scope,
        target_deg=float(t["target_deg"]) if "target_deg" in t else None,
        antagonist_ratio=float(t.get("antagonist_ratio", 0.0)),
        controller=_controller(t.get("controller")),
        start=_as_datetime(t.get("start")),
    )


def _build(path: Path, folder: Path, doc: dict, volunteer_info: dict) -> SessionManifest:
    log_format = {**_DEFAULT_LOG_FORMAT, **doc.get("log_format", {})}
    log_format["columns"] = {**DEFAULT_COLUMNS, **doc.get("log_format", {}).get("columns", {})}
    stimulator = {k: float(v) for k, v in {**DEFAULT_STIMULATOR, **doc.get("stimulator", {})}.items()}
    goniometer = doc.get("goniometer")
    if goniometer is not None:
        goniometer = {k: float(v) for k, v in goniometer.items()}
    trials = []
    for i, t in enumerate(doc["trials"]):
        # The schema and the checks above admit only values these constructors accept; a
        # ValueError here is still reported against the trial, never as a traceback.
        try:
            trials.append(_trial(folder, t))
        except ValueError as exc:
            raise ManifestError(path, f"trials[{i}]", str(exc)) from None
    return SessionManifest(
        path=path, folder=folder, name=folder.name, volunteer=doc["volunteer"],
        date=_as_date(doc["date"]), side=doc["side"], joint=doc["joint"],
        condition=doc.get("condition", volunteer_info.get("condition")),
        goniometer=goniometer, stimulator=stimulator, log_format=log_format,
        trials=tuple(trials), volunteer_info=dict(volunteer_info),
    )

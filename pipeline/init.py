"""``fes init``: a commented ``session.toml`` draft from the files of a session folder.

A new lab has a folder of controller logs and oscilloscope captures and no manifest. This module
reads what the files themselves say and writes it down, marking every guess:

- the logs' dialect (separator, decimal mark, encoding) and which header names the time, angle,
  command, setpoint, antagonist and stimulation columns (English and Portuguese names, with or
  without accents), and whether the angle is in degrees or ADC counts;
- per log, open or closed loop (a setpoint that is non-zero while the stimulation is on) and the
  target (that setpoint); the antagonist channel decides ``q`` or ``q+i``;
- the captures, by trying every registered scope reader, and their channel names;
- trials by file-name prefix (``t01_log.csv`` + ``t01_scope.csv`` are trial ``t01``);
- the controller of each closed-loop trial read back from its own log
  (:func:`pipeline.design.readback.fit_controller`), marked "read from the log";
- the volunteer from ``../volunteer.toml`` or the parent folder's name; date and side from the
  folder name (``2019-05-03_right``).

:func:`draft_manifest` computes the text; the CLI writes it (never over an existing manifest).
The draft is meant to pass ``fes validate`` as written.
"""

from __future__ import annotations

import datetime as _dt
import re
import tomllib
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.constants import DEFAULT_BURST_HZ, DEFAULT_MAX_VPP, DEFAULT_PULSE_US
from pipeline.errors import FormatError
from pipeline.ingest._delimited import TextFile, sniff_dialect, split_fields
from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.scope import SCOPE_FORMATS
from pipeline.session import MANIFEST_NAME, VOLUNTEER_NAME

__all__ = ["Draft", "draft_manifest"]

#: Header words (lower case, accents removed) that name each log column's role, most specific
#: first. A header cell matches a role when one of the words is a whole token of it.
COLUMN_WORDS = {
    "time": ("t_s", "tempo", "time", "t"),
    "angle": ("angle_deg", "angulo", "angle", "goniometro", "goniometer", "theta"),
    "setpoint": ("setpoint_deg", "alvo", "setpoint", "referencia", "reference", "target"),
    "antagonist": ("antagonist_vpp", "isquiotibiais", "hamstrings", "antagonista", "antagonist",
                   "triceps"),
    "command": ("command_vpp", "quadriceps", "comando", "command", "tensao", "voltage", "biceps"),
    "stim": ("stim", "estimulo", "stimulation", "estimulacao"),
}
#: Header words that say the angle column holds ADC counts, not degrees.
COUNT_WORDS = ("adc", "counts", "count", "contagem")
#: A 10-bit converter over the goniometer's 270 degree span: the usual electrogoniometer scale,
#: written into the draft for logs in counts and marked to be checked against the calibration.
DEFAULT_DEG_PER_COUNT = 270.0 / 1024.0
#: Muscles the first and second scope channels most likely record, per joint.
CHANNEL_MUSCLES = {"knee": ("quadriceps", "hamstrings"), "elbow": ("biceps", "triceps")}
_FOLDER_NAME = re.compile(r"(?P<date>\d{4}-\d{2}-\d{2})(?:[_-](?P<side>right|left))?", re.I)
_SCOPE_SUFFIXES = (".csv", ".txt")


@dataclass(frozen=True)
class Draft:
    """A drafted manifest.

    Attributes
    ----------
    text : str
        The ``session.toml`` text, commented.
    trials : tuple of dict
        Per trial: ``id``, ``kind``, ``muscles``, ``log``, and where found ``target_deg``,
        ``controller`` (``{"type": "pi", "kc", "tc"}``) and ``scope``.
    notes : tuple of str
        What was guessed or could not be read (also written as comments in ``text``).
    """

    text: str
    trials: tuple[dict, ...]
    notes: tuple[str, ...] = field(default=())


def _words(name: str) -> list[str]:
    plain = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode().lower()
    return [w for w in re.split(r"[^a-z0-9]+", plain) if w] + [plain.strip()]


def column_roles(names: list[str]) -> dict[str, str]:
    """Map log header names to column roles (``time``, ``angle``, ``command``, ...).

    Parameters
    ----------
    names : list of str
        The header cells as written.

    Returns
    -------
    dict of str to str
        Role -> header name, for the roles recognised (each name used once).
    """
    roles: dict[str, str] = {}
    for role, words in COLUMN_WORDS.items():
        for name in names:
            if name in roles.values():
                continue
            tokens = _words(name)
            if any(w in tokens for w in words):
                roles[role] = name
                break
    return roles


@dataclass
class _Log:
    path: Path
    sep: str
    decimal: str
    columns: dict[str, str]
    counts: bool
    t_s: np.ndarray = None
    angle: np.ndarray = None
    command: np.ndarray = None
    setpoint: np.ndarray | None = None
    antagonist: np.ndarray | None = None
    stim: np.ndarray | None = None


def _sniff_log(path: Path) -> _Log | None:
    """Read the file as a controller log; None when its header names no time and angle column."""
    try:
        src = TextFile.open(path)
        content = src.content_lines(0, 1)
        if not content:
            return None
        dialect = sniff_dialect(src, content[0])
    except (FormatError, OSError, UnicodeError, ValueError):
        return None
    names = [n for n in split_fields(src.line(content[0]), dialect.sep) if n]
    roles = column_roles(names)
    if not {"time", "angle", "command"} <= set(roles):
        return None
    counts = any(w in _words(roles["angle"]) for w in COUNT_WORDS)
    log = _Log(path, dialect.sep, dialect.decimal, roles, counts)
    goniometer = {"deg_per_count": 1.0, "zero_count": 0.0} if counts else None
    parsed = read_controller_log(path, {"sep": dialect.sep, "decimal": dialect.decimal,
                                        "angle_unit": "counts" if counts else "deg",
                                        "columns": roles}, goniometer)
    log.t_s, log.angle, log.command = parsed.t_s, parsed.angle_deg, parsed.command_vpp
    log.setpoint, log.antagonist, log.stim = (parsed.setpoint_deg, parsed.antagonist_vpp,
                                              parsed.stim)
    return log


def _sniff_scope(path: Path) -> tuple[str, list[str]] | None:
    """``(format, channel names)`` of the first registered reader that parses the file."""
    for name, fmt in SCOPE_FORMATS.items():
        try:
            capture = fmt.read(path)
        except (FormatError, OSError, UnicodeError, ValueError):
            continue
        return name, list(capture.channels)
    return None


def _trial_id(path: Path) -> str:
    stem = path.stem
    return re.split(r"[_\s]", stem, maxsplit=1)[0] or stem


def _stim_rows(log: _Log) -> np.ndarray:
    if log.stim is not None:
        return log.stim
    return log.command > 0


def _target(log: _Log) -> float | None:
    """Return the setpoint while stimulating when non-zero (a closed-loop trial's target)."""
    if log.setpoint is None:
        return None
    on = _stim_rows(log)
    values = log.setpoint[on] if on.any() else log.setpoint
    target = float(np.median(values)) if values.size else 0.0
    return round(target, 2) if abs(target) > 1e-9 else None


def _controller(log: _Log, dt_s: float, deg_per_count: float) -> tuple[dict | None, str]:
    from pipeline.design.readback import fit_controller

    # the law is read on the angle in degrees; the zero count cancels (it is relative to onset)
    angle = log.angle * deg_per_count
    fit = fit_controller(log.t_s, log.command, angle, log.setpoint, stim=_stim_rows(log),
                         max_vpp=DEFAULT_MAX_VPP)
    if fit.kc is None or fit.tc is None:
        why = "; ".join(sorted(set(fit.reasons.values()))) or "no reason given"
        return None, f"{log.path.name}: the controller could not be read back from the log ({why})"
    return ({"type": "pi", "kc": round(float(fit.kc), 3), "tc": round(float(fit.tc), 3)},
            f"{log.path.name}: controller read back from the log ({fit.form} law, "
            f"Kc {fit.kc:.3f} Vpp/(deg s), Tc {fit.tc:.3f} s, dt {dt_s:g} s): check against your notes")


def _volunteer(folder: Path, notes: list[str]) -> tuple[str, str | None]:
    vfile = folder.parent / VOLUNTEER_NAME
    if vfile.is_file():
        try:
            info = tomllib.loads(vfile.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeError) as exc:
            raise FormatError(vfile, None, f"not valid TOML ({exc})") from None
        if isinstance(info.get("id"), str):
            return info["id"], info.get("condition")
    notes.append(f"volunteer taken from the parent folder's name {folder.parent.name!r}")
    return folder.parent.name, None


def _date_side(folder: Path, logs: list[_Log], notes: list[str]) -> tuple[str, str]:
    m = _FOLDER_NAME.search(folder.name)
    date = m.group("date") if m else None
    side = (m.group("side") or "").lower() if m else ""
    if date is None:
        stamp = min(p.path.stat().st_mtime for p in logs)
        date = _dt.date.fromtimestamp(stamp).isoformat()
        notes.append(f"date: not in the folder name; the logs' modification date {date}: check it")
    if side not in ("right", "left"):
        side = "right"
        notes.append("side: not in the folder name (e.g. 2019-05-03_right); 'right' written: check it")
    return date, side


def _q(value: str) -> str:
    """Quote as a TOML basic string."""
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\t", "\\t") + '"'


def _inline(mapping: dict) -> str:
    return "{ " + ", ".join(f"{k} = {_q(v)}" for k, v in mapping.items()) + " }"


def _files(folder: Path) -> list[Path]:
    skip = {MANIFEST_NAME, VOLUNTEER_NAME, "truth.json"}
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                  and p.name not in skip and p.suffix.lower() in _SCOPE_SUFFIXES)


def draft_manifest(folder: str | Path) -> Draft:
    """Draft the ``session.toml`` of a session folder from its files.

    Parameters
    ----------
    folder : path-like
        The session folder (logs and captures directly inside it).

    Returns
    -------
    Draft

    Raises
    ------
    FormatError
        When the folder holds no controller log (naming the folder and what was looked for).
    """
    folder = Path(folder)
    notes: list[str] = []
    logs, scopes = [], {}
    for path in _files(folder):
        log = _sniff_log(path)
        if log is not None:
            logs.append(log)
            continue
        found = _sniff_scope(path)
        if found is not None:
            scopes[_trial_id(path)] = (path, *found)
        else:
            notes.append(f"{path.name}: neither a controller log nor a capture any reader knows")
    if not logs:
        raise FormatError(folder, None, "no controller log found: expected CSV files whose header "
                                        "names a time, an angle and a command column")
    first = logs[0]
    for log in logs[1:]:
        if (log.sep, log.decimal, log.columns, log.counts) != (first.sep, first.decimal,
                                                               first.columns, first.counts):
            notes.append(f"{log.path.name}: dialect or columns differ from {first.path.name}; "
                         "one [log_format] serves every log of a session")
    joint = "elbow" if any("biceps" in _words(n) for n in first.columns.values()) else "knee"
    volunteer, condition = _volunteer(folder, notes)
    date, side = _date_side(folder, logs, notes)
    zero = 0.0
    if first.counts:
        rest = np.concatenate([lg.angle[~_stim_rows(lg)][:20] for lg in logs])
        zero = float(np.round(np.median(rest))) if rest.size else 0.0
    trials = []
    for log in sorted(logs, key=lambda lg: lg.path.name):
        tid = _trial_id(log.path)
        target = _target(log)
        trial = {"id": tid, "kind": "closed_loop" if target is not None else "open_loop",
                 "muscles": ("biceps+triceps" if joint == "elbow" else "q+i")
                 if log.antagonist is not None and np.any(log.antagonist > 0)
                 else ("biceps" if joint == "elbow" else "q"),
                 "log": log.path.name}
        if target is not None:
            dt = float(np.median(np.diff(log.t_s)))
            trial["target_deg"] = target
            controller, note = _controller(log, dt, DEFAULT_DEG_PER_COUNT if log.counts else 1.0)
            notes.append(note)
            if controller is not None:
                trial["controller"] = controller
        if tid in scopes:
            path, fmt, channels = scopes.pop(tid)
            muscles = CHANNEL_MUSCLES[joint]
            trial["scope"] = {"file": path.name, "format": fmt,
                              "channels": {c: muscles[min(i, 1)] for i, c in enumerate(channels)}}
        trials.append(trial)
    for tid, (path, _fmt, _ch) in scopes.items():
        notes.append(f"{path.name}: a capture with no log of the same prefix ({tid!r}); not used")
    text = _render(folder, volunteer, condition, date, side, joint, first, zero, trials, notes)
    return Draft(text=text, trials=tuple(trials), notes=tuple(notes))


def _render(folder, volunteer, condition, date, side, joint, log, zero, trials, notes) -> str:
    sep = {"\t": "\\t"}.get(log.sep, log.sep)
    lines = [f"# Draft written by `fes init` from the files in {folder.name}/.",
             "# Every value below was read from the files or guessed; the guesses say so.",
             "# Check it, then `fes validate` and `fes run`.",
             *(f"# note: {n}" for n in notes), "",
             'schema = "fes-session/1"',
             f"volunteer = {_q(volunteer)}",
             f"date = {date}",
             f"side = {_q(side)}",
             f"joint = {_q(joint)}               # from the log's column names"]
    if condition:
        lines.append(f"condition = {_q(condition)}")
    if log.counts:
        lines += ["", "[goniometer]                     # the angle column holds ADC counts",
                  f"deg_per_count = {DEFAULT_DEG_PER_COUNT!r}   # 10 bits over 270 deg: "
                  "check against your calibration",
                  f"zero_count = {zero:g}   # the median count at rest taken as 0 deg: set your goniometer's zero"]
    lines += ["", "[stimulator]                     # the defaults: check against your device",
              f"max_vpp = {DEFAULT_MAX_VPP!r}", f"burst_hz = {DEFAULT_BURST_HZ!r}",
              f"pulse_us = {DEFAULT_PULSE_US!r}", "",
              "[log_format]                     # sniffed from the logs",
              f"sep = {_q(sep)}", f"decimal = {_q(log.decimal)}",
              f"angle_unit = {_q('counts' if log.counts else 'deg')}",
              f"columns = {_inline(log.columns)}"]
    for trial in trials:
        lines += ["", "[[trials]]", f"id = {_q(trial['id'])}", f"kind = {_q(trial['kind'])}",
                  f"muscles = {_q(trial['muscles'])}"]
        if "target_deg" in trial:
            lines.append(f"target_deg = {trial['target_deg']!r}   # the log's setpoint while stimulating")
        if "controller" in trial:
            c = trial["controller"]
            lines.append(f'controller = {{ type = "pi", kc = {c["kc"]!r}, tc = {c["tc"]!r} }}'
                         "   # read from the log: check against your notes")
        elif trial["kind"] == "closed_loop":
            lines.append('controller = { type = "pi", kc = 1.0, tc = 1.0 }   # NOT read from the log: '
                         "set the trial's Kc and Tc")
        if "scope" in trial:
            s = trial["scope"]
            lines.append(f"scope = {{ file = {_q(s['file'])}, format = {_q(s['format'])}, "
                         f"channels = {_inline(s['channels'])} }}   # muscles guessed by channel order")
        lines.append(f"log = {_q(trial['log'])}")
    return "\n".join(lines) + "\n"

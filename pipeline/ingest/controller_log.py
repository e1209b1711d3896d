"""Controller logs: one delimited row per control period (DESIGN.md section 3)."""

from __future__ import annotations

import numpy as np

from pipeline.constants import ANGLE_LIMIT_DEG, DEFAULT_COLUMNS, TRIAL_LIMIT_S, VOLTAGE_LIMIT_V
from pipeline.errors import FormatError
from pipeline.ingest._delimited import (
    TextFile,
    excerpt,
    read_block,
    sep_name,
    sniff_dialect,
    split_fields,
)
from pipeline.ingest.model import ControllerLog

__all__ = ["read_controller_log"]

_REQUIRED = ("time", "angle", "command")
_OPTIONAL = ("setpoint", "antagonist", "stim")
#: Largest ADC count a log in counts may hold (a 30-bit converter); with the schema's bound on
#: deg_per_count the angle then stays far from float overflow.
_COUNT_LIMIT = 1e9
#: Largest magnitude and unit per role (pipeline.constants); stim is checked to be 0 or 1.
_LIMITS = {"time": (TRIAL_LIMIT_S, "s"), "angle": (ANGLE_LIMIT_DEG, "deg"),
           "setpoint": (ANGLE_LIMIT_DEG, "deg"), "command": (VOLTAGE_LIMIT_V, "Vpp"),
           "antagonist": (VOLTAGE_LIMIT_V, "Vpp"), "counts": (_COUNT_LIMIT, "counts")}


def read_controller_log(path, log_format: dict | None = None,
                        goniometer: dict | None = None) -> ControllerLog:
    r"""Read a controller log; every data row is kept, in file order.

    The first line that is neither blank nor a ``#`` comment is the header; it must name the
    ``time``, ``angle`` and ``command`` columns (optionally ``setpoint``, ``antagonist``,
    ``stim``) under the names of ``log_format["columns"]`` (defaults
    :data:`pipeline.constants.DEFAULT_COLUMNS`). Other columns are ignored, and so are trailing
    empty columns. Time must increase strictly from row to row.

    Parameters
    ----------
    path : path-like
        The log file.
    log_format : dict or None
        The manifest's ``[log_format]``: ``sep`` (``","``, ``";"``, ``"\\t"`` or None to sniff),
        ``decimal`` (``"."``, ``","`` or None to sniff), ``angle_unit`` (``"deg"`` or
        ``"counts"``), ``columns`` (role -> header name). Missing keys take their defaults.
    goniometer : dict or None
        ``{"deg_per_count", "zero_count"}``; required when ``angle_unit == "counts"``, then
        ``angle_deg = (count - zero_count) * deg_per_count`` and the count is kept as
        ``angle_raw``.

    Returns
    -------
    ControllerLog

    Raises
    ------
    FormatError
        Naming the file and 1-based line (comment lines and the header count): missing column,
        non-numeric or empty cell, truncated row, stim not 0/1, time not increasing, no rows.
    """
    log_format = log_format or {}
    unit = log_format.get("angle_unit") or "deg"
    if unit not in ("deg", "counts"):
        raise ValueError(f"angle_unit must be 'deg' or 'counts', got {unit!r}")
    if unit == "counts" and goniometer is None:
        raise ValueError("angle_unit 'counts' needs goniometer={'deg_per_count', 'zero_count'}")
    columns = {**DEFAULT_COLUMNS, **(log_format.get("columns") or {})}

    src = TextFile.open(path, log_format.get("encoding") or "auto")
    header = src.header_lines(1)[0]
    dialect = sniff_dialect(src, header, sep=log_format.get("sep"), decimal=log_format.get("decimal"))
    names = _field_names(src, header, dialect.sep)
    found = {role: columns[role] for role in _REQUIRED + _OPTIONAL if columns[role] in names}
    missing = [role for role in _REQUIRED if role not in found]
    if missing:
        raise FormatError(
            src.path, header + 1,
            "missing column " + ", ".join(f"{columns[r]!r} ({r}, [log_format].columns.{r})" for r in missing)
            + f"; header has {_names(names)}"
            + f" (separator {sep_name(dialect.sep)}, {dialect.origin})")
    expect = dialect.sep.join(n for n in names if not n.startswith("_empty"))
    limits = {found[role]: _LIMITS["counts" if role == "angle" and unit == "counts" else role]
              for role in found if role in _LIMITS}
    block = read_block(src, header + 1, names, dialect, numeric=list(dict.fromkeys(found.values())),
                       with_lines=True, expect=expect, limits=limits)
    if block.n_rows == 0:
        raise FormatError(src.path, header + 2, "no data rows after the header")
    col = {role: block.columns[name] for role, name in found.items()}
    line = block.line

    t_s = col["time"]
    back = np.flatnonzero(np.diff(t_s) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise FormatError(src.path, int(line[i]), f"time {float(t_s[i])!r} s does not increase from "
                                                  f"the previous row ({float(t_s[i - 1])!r} s at line "
                                                  f"{line[i - 1]})")
    stim = None
    if "stim" in col:
        bad = np.flatnonzero((col["stim"] != 0) & (col["stim"] != 1))
        if bad.size:
            i = int(bad[0])
            raise FormatError(src.path, int(line[i]), f"column {columns['stim']!r}: expected 0 or 1, "
                                                      f"got {float(col['stim'][i])!r}")
        stim = col["stim"] == 1
    angle_raw = None
    angle_deg = col["angle"]
    if unit == "counts":
        angle_raw = angle_deg
        angle_deg = (angle_raw - float(goniometer["zero_count"])) * float(goniometer["deg_per_count"])
    return ControllerLog(
        path=src.path, notes=src.notes, t_s=t_s, angle_deg=angle_deg, angle_raw=angle_raw,
        command_vpp=col["command"], antagonist_vpp=col.get("antagonist"),
        setpoint_deg=col.get("setpoint"), stim=stim, line=line,
        sep=dialect.sep, decimal=dialect.decimal,
    )


def _names(names: list[str], most: int = 12) -> str:
    """Return the header's names for a message (placeholders left out, at most ``most``)."""
    shown = [n for n in names if not n.startswith("_empty")]
    text = ", ".join(excerpt(n, 40) for n in shown[:most])
    return text + (f", ... ({len(shown)} columns)" if len(shown) > most else "")


def _field_names(src: TextFile, header: int, sep: str) -> list[str]:
    """Header fields, made unique; empty fields (trailing separators) get placeholder names.

    When the data rows carry more (empty) trailing fields than the header, placeholders are
    added so that every row has one name per field.
    """
    fields = split_fields(src.line(header), sep)
    if any(f and all(c in "0123456789+-.,eE " for c in f) for f in fields[:1]):
        raise FormatError(src.path, header + 1, f"expected a header row naming the columns, got "
                                                f"numbers: {excerpt(src.line(header))}")
    data = src.content_lines(header + 1, 1)
    if data:
        row = split_fields(src.line(data[0]), sep)
        if len(row) > len(fields) and not any(row[len(fields):]):
            fields += [""] * (len(row) - len(fields))
    seen = set()
    names = []
    for i, f in enumerate(fields):
        if f == "":
            f = f"_empty{i}"
        elif f in seen:
            raise FormatError(src.path, header + 1, f"column {excerpt(f)} appears twice in the header")
        seen.add(f)
        names.append(f)
    return names

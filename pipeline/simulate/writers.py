"""Writers for the real file formats of a session folder (layouts: ``datasets/README.md``).

Each writer gets one path, writes the whole file under a temporary name in the same folder and
renames it into place, so a crash never leaves a half-written file under its final name.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import numpy as np

from pipeline._io import atomic_write_text, to_jsonable
from pipeline.constants import DEFAULT_COLUMNS

__all__ = ["DEFAULT_COLUMNS", "write_controller_log", "write_tektronix_csv",
           "write_rohde_schwarz_csv", "write_session_toml", "write_volunteer_toml", "write_json",
           "toml_text"]



def _fmt(values, spec: str, decimal: str) -> np.ndarray:
    out = np.char.mod(spec, np.asarray(values))
    return np.char.replace(out, ".", ",") if decimal == "," else out


def write_controller_log(path, *, t_s, angle, command_vpp, setpoint_deg=None, antagonist_vpp=None,
                         stim=None, columns: dict | None = None, sep: str = ";",
                         decimal: str = ",", angle_unit: str = "deg",
                         comments: tuple[str, ...] = ()) -> Path:
    """Write a controller log: header row, then one row per control period.

    Parameters
    ----------
    path : path-like
        File to write.
    t_s : ndarray of shape (n_rows,)
        Time from trial start, s (written with 3 decimals).
    angle : ndarray of shape (n_rows,)
        Degrees (4 decimals) or, with ``angle_unit="counts"``, integer ADC counts.
    command_vpp, antagonist_vpp : ndarray of shape (n_rows,)
        Amplitudes, Vpp (2 decimals); ``antagonist_vpp`` optional.
    setpoint_deg : ndarray of shape (n_rows,), optional
        Degrees (2 decimals).
    stim : ndarray of bool or int, shape (n_rows,), optional
        Written 0/1.
    columns : dict, optional
        Role -> header name (``[log_format].columns``); defaults :data:`DEFAULT_COLUMNS`.
    sep, decimal : str
        ``";"`` with ``","`` (pt-BR spreadsheet locale, the default) or ``","`` with ``"."``.
    comments : tuple of str
        ``#`` lines written before the header.
    """
    if sep == decimal:
        raise ValueError(f"sep and decimal must differ, got {sep!r} for both")
    names = {**DEFAULT_COLUMNS, **(columns or {})}
    cols = [(names["time"], _fmt(t_s, "%.3f", decimal))]
    if angle_unit == "counts":
        cols.append((names["angle"], np.char.mod("%d", np.asarray(angle, np.int64))))
    elif angle_unit == "deg":
        cols.append((names["angle"], _fmt(angle, "%.4f", decimal)))
    else:
        raise ValueError(f"angle_unit must be 'deg' or 'counts', got {angle_unit!r}")
    cols.append((names["command"], _fmt(command_vpp, "%.2f", decimal)))
    if setpoint_deg is not None:
        cols.append((names["setpoint"], _fmt(setpoint_deg, "%.2f", decimal)))
    if antagonist_vpp is not None:
        cols.append((names["antagonist"], _fmt(antagonist_vpp, "%.2f", decimal)))
    if stim is not None:
        cols.append((names["stim"], np.char.mod("%d", np.asarray(stim, np.int64))))
    body = cols[0][1]
    for _, c in cols[1:]:
        body = np.char.add(np.char.add(body, sep), c)
    lines = [f"# {c}" for c in comments] + [sep.join(name for name, _ in cols)] + body.tolist()
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _tek_time(t: np.ndarray, header_rows: int) -> list[str]:
    # Instrument quirk: header rows print the time space-padded, data rows zero-padded with the
    # sign in the padding ("-00.002064000000", "00.000002000000").
    head = [f"{v:>17.12f}" for v in t[:header_rows]]
    neg = np.char.mod("%016.12f", t[header_rows:])
    pos = np.char.mod("%015.12f", t[header_rows:])
    body = np.where(np.signbit(t[header_rows:]), neg, pos)
    return head + body.tolist()


def write_tektronix_csv(path, *, samples, sample_interval_s: float, trigger_point: int,
                        source: str = "CH1", vertical_scale_v: float = 50.0,
                        vertical_offset_v: float = 0.0, horizontal_scale_s: float = 1.0,
                        pt_fmt: str = "ENV", probe_atten: float = 10.0,
                        model: str = "TBS1062", serial: str = "C010234",
                        firmware: str = "FV:v26.01") -> Path:
    """Tektronix TDS/TBS1000 legacy per-channel CSV (CRLF, 6 fields, trailing comma).

    Rows 1-18 carry the header key/value pairs in columns 0-1; every row carries time and value
    in columns 3-4. Time is ``(i - trigger_point) * sample_interval_s``. With ``pt_fmt="ENV"``
    (peak detect) ``samples`` alternates min and max.
    """
    v = np.asarray(samples, float)
    n = v.shape[0]
    t = (np.arange(n) - trigger_point) * sample_interval_s
    header = [
        ("Record Length", f"{n:.6e}"), ("Sample Interval", f"{sample_interval_s:.6e}"),
        ("Trigger Point", f"{float(trigger_point):.12e}"), ("", ""), ("", ""), ("", ""),
        ("Source", source), ("Vertical Units", "V"), ("Vertical Scale", f"{vertical_scale_v:.6e}"),
        ("Vertical Offset", f"{vertical_offset_v:.6e}"), ("Horizontal Units", "s"),
        ("Horizontal Scale", f"{horizontal_scale_s:.6e}"), ("Pt Fmt", pt_fmt),
        ("Yzero", f"{0.0:.6e}"), ("Probe Atten", f"{probe_atten:.6e}"), ("Model Number", model),
        ("Serial Number", serial), ("Firmware Version", firmware),
    ]
    times = _tek_time(t, len(header))
    values = np.char.mod("%10.5f", v).tolist()
    lines = []
    for i in range(n):
        key, val = header[i] if i < len(header) else ("", "")
        lines.append(f"{key},{val},,{times[i]},{values[i]},")
    return atomic_write_text(path, "\r\n".join(lines) + "\r\n")


def write_rohde_schwarz_csv(path, *, t_s, channels: dict, max_first) -> Path:
    """Rohde & Schwarz RTB/RTM CSV in peak-detect mode: two rows per timestamp.

    Parameters
    ----------
    t_s : ndarray of shape (n_times,)
        Time from the trigger, s (written with 6 significant digits, as the instrument does).
    channels : dict of str to (vmin, vmax)
        Channel name (``C1``) -> two arrays of shape (n_times,), volts.
    max_first : ndarray of bool, shape (n_times,)
        Whether the max row comes first at each timestamp (the order is not guaranteed).
    """
    t = np.asarray(t_s, float)
    n = t.shape[0]
    first = np.asarray(max_first, bool)
    names = list(channels)
    t_txt = np.char.mod("%.5E", t)
    row_a = t_txt
    row_b = t_txt
    for name in names:
        vmin, vmax = (np.asarray(a, float) for a in channels[name])
        a = np.where(first, vmax, vmin)
        b = np.where(first, vmin, vmax)
        row_a = np.char.add(np.char.add(row_a, ","), np.char.mod("%.5E", a))
        row_b = np.char.add(np.char.add(row_b, ","), np.char.mod("%.5E", b))
    rows = np.empty(2 * n, dtype=row_a.dtype)
    rows[0::2] = row_a
    rows[1::2] = row_b
    header = ",".join(["in s"] + [f"{c} in V" for c in names])
    return atomic_write_text(path, header + "\n" + "\n".join(rows.tolist()) + "\n")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dt.datetime):
        return v.isoformat()
    if isinstance(v, dt.date):
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def toml_text(doc: dict, comments: tuple[str, ...] = ()) -> str:
    """TOML for a manifest: top-level scalars, then tables, then arrays of tables.

    Nested dicts inside a table or an array-of-tables item are written inline.
    """
    lines = [f"# {c}" for c in comments]
    scalars = {k: v for k, v in doc.items() if not isinstance(v, dict)
               and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    tables = {k: v for k, v in doc.items() if isinstance(v, dict)}
    arrays = {k: v for k, v in doc.items() if isinstance(v, list) and v and isinstance(v[0], dict)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, table in tables.items():
        lines += ["", f"[{_toml_key(k)}]"] + [f"{_toml_key(a)} = {_toml_value(b)}"
                                               for a, b in table.items()]
    for k, items in arrays.items():
        for item in items:
            lines += ["", f"[[{_toml_key(k)}]]"] + [f"{_toml_key(a)} = {_toml_value(b)}"
                                                     for a, b in item.items()]
    return "\n".join(lines) + "\n"


def write_session_toml(path, manifest: dict, *, comments: tuple[str, ...] = ()) -> Path:
    """``session.toml`` (schema ``fes-session/1``) from a dict in manifest key order."""
    return atomic_write_text(path, toml_text(manifest, comments))


def write_volunteer_toml(path, info: dict) -> Path:
    """Write the optional ``volunteer.toml`` (id, condition, notes)."""
    return atomic_write_text(path, toml_text(info))


def write_json(path, doc: dict) -> Path:
    """JSON with floats at 6 significant digits and NaN written as null (deterministic)."""
    text = json.dumps(to_jsonable(doc, significant_digits=6), indent=1, ensure_ascii=False)
    return atomic_write_text(path, text + "\n")

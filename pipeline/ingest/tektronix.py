"""Tektronix oscilloscope CSV exports (ecosystem.md section 3.1 and 3.2).

Three layouts, told apart by their first cells:

``legacy`` (TDS1000/TDS2000/TBS1000, one file per channel)
    An 18-row key/value header in columns 0-1 beside the data in columns 3-4, every row ending
    with a comma. The time column is rounded, so time is rebuilt from the header:
    ``t_i = (i - Trigger Point) * Sample Interval`` (Trigger Point is the sample index of t = 0).
``resaved`` (the legacy file after a spreadsheet round trip)
    An extra first line ``,,,x,y``, numbers rewritten (``2.50E+03``), no trailing comma.
``new`` (MSO/DPO3000 style, all channels in one file)
    A key/value header block, then a ``TIME,CH1,CH2`` row and the data.

Peak-detect captures (``Pt Fmt`` / ``Point Format`` = ``ENV``) alternate min and max samples:
they give ``peak_detect=True`` with one (vmin, vmax) pair per timestamp.
"""

from __future__ import annotations

import re
import warnings

import numpy as np

from pipeline.constants import TRIAL_LIMIT_S, VOLTAGE_LIMIT_V
from pipeline.errors import FormatError, PipelineWarning
from pipeline.ingest._delimited import (
    TextFile,
    excerpt,
    header_fields,
    is_number,
    padded_names,
    read_block,
    scope_channel,
    split_fields,
)
from pipeline.ingest.model import ScopeCapture, ScopeSample

__all__ = ["read_tektronix_csv", "tektronix_legacy_sample", "tektronix_new_sample"]

_LEGACY_HEADER_ROWS = 18
_LEGACY_REQUIRED = ("Record Length", "Sample Interval", "Trigger Point", "Source")
#: Largest magnitude of a numeric header value (a record length, a trigger index).
_HEADER_LIMIT = 1e12
_VALUE_LIMIT = (VOLTAGE_LIMIT_V, "V")
_TIME_LIMIT = (TRIAL_LIMIT_S, "s")


def read_tektronix_csv(path) -> ScopeCapture:
    """Read a Tektronix CSV export (legacy, spreadsheet re-saved, or new style).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    ScopeCapture
        ``format`` is ``tektronix_legacy``, ``tektronix_resaved`` or ``tektronix_new``. Channel
        names come from ``Source`` (legacy) or the column header (new); samples are the values
        exactly as written; ``header`` holds the key/value block as text.

    Raises
    ------
    FormatError
        Naming the file and 1-based line: unknown layout, missing or non-numeric header value,
        truncated row, non-numeric cell, record length not matching the rows.
    """
    src = TextFile.open(path)
    content = src.header_lines(2)
    first = [_first_cell(src.line(i)) for i in content]
    if first[0] == "Record Length":
        return _read_legacy(src, content[0], "tektronix_legacy")
    if first[0] == "" and first[1:] == ["Record Length"]:
        return _read_legacy(src, content[1], "tektronix_resaved")
    if first[0] == "Model":
        return _read_new(src)
    raise FormatError(src.path, content[0] + 1,
                      "not a Tektronix CSV: expected the first cell to be 'Record Length' (TDS/TBS "
                      f"legacy), ',,,x,y' then 'Record Length' (re-saved) or 'Model' (new style), got "
                      f"{excerpt(src.line(content[0]))}")


def _first_cell(line: str) -> str:
    """First cell under any separator: a spreadsheet re-save may use ';' instead of ','."""
    return re.split(r"[,;\t]", line, maxsplit=1)[0].strip().strip('"')


def _number(src: TextFile, header: dict, lines: dict, key: str, decimal: str) -> float:
    text = header[key]
    if not is_number(text, decimal):
        raise FormatError(src.path, lines[key], f"header {key!r}: expected a number, got {excerpt(text)}")
    value = float(text.replace(decimal, "."))
    if not abs(value) <= _HEADER_LIMIT:
        raise FormatError(src.path, lines[key], f"header {key!r}: {excerpt(text)} is outside "
                                                f"+-{_HEADER_LIMIT:g}; expected a plausible value")
    return value


def _check_time_base(src: TextFile, line: int, key: str, t0_s: float, dt_s: float,
                     n_times: int) -> None:
    """Require the capture to lie within +-TRIAL_LIMIT_S of its trigger.

    A header typo would put its samples centuries away and overflow the MCAP clock.
    """
    span = (t0_s, t0_s + dt_s * max(n_times - 1, 0))
    if not (dt_s > 0 and all(abs(t) <= TRIAL_LIMIT_S for t in span)):
        raise FormatError(src.path, line, f"header {key!r} puts the capture at {span[0]:g} to "
                                          f"{span[1]:g} s from the trigger; expected a sample "
                                          f"interval > 0 and times within +-{TRIAL_LIMIT_S:g} s")


def _pair_dt(t_file: np.ndarray, interval_s: float) -> float:
    """Interval between timestamps of an ENV capture (two rows per timestamp).

    Files may advance the time column per row or per pair; the ratio of the time column's span
    to the number of pairs tells which, as a whole multiple of the sample interval.
    """
    n_times = t_file.size // 2
    if n_times < 2:
        return 2 * interval_s
    step = (t_file[2 * (n_times - 1)] - t_file[0]) / (n_times - 1)
    return interval_s * max(1, round(step / interval_s))


def _read_legacy(src: TextFile, start: int, fmt: str) -> ScopeCapture:
    dialect, row, n_fields = header_fields(src, start)
    if len(row) != 5:
        raise FormatError(src.path, start + 1, "expected 5 fields 'key,value,,time,value' (legacy "
                                               f"Tektronix), got {len(row)}")
    names = padded_names(["key", "value", "_blank", "time_s", "value_v"], n_fields)
    block = read_block(src, start, names, dialect, numeric=["time_s", "value_v"],
                       text=("key", "value"), expect="key,value,,time,value",
                       limits={"time_s": _TIME_LIMIT, "value_v": _VALUE_LIMIT})
    keys, values = block.columns["key"], block.columns["value"]
    header, lines = {}, {}
    for i in np.flatnonzero(keys != ""):
        if i >= _LEGACY_HEADER_ROWS:
            raise FormatError(src.path, block.row_line(int(i)), f"unexpected header key "
                              f"{excerpt(keys[i])}: the legacy header holds {_LEGACY_HEADER_ROWS} rows")
        header[str(keys[i])] = str(values[i])
        lines[str(keys[i])] = block.row_line(int(i))
    missing = [k for k in _LEGACY_REQUIRED if k not in header]
    if missing:
        raise FormatError(src.path, start + 1, f"legacy Tektronix header lacks {', '.join(map(repr, missing))} "
                                               f"(expected key/value pairs in columns 0-1 of the first {_LEGACY_HEADER_ROWS} rows)")
    n_record = _number(src, header, lines, "Record Length", dialect.decimal)
    interval_s = _number(src, header, lines, "Sample Interval", dialect.decimal)
    trigger = _number(src, header, lines, "Trigger Point", dialect.decimal)
    if not interval_s > 0:
        raise FormatError(src.path, lines["Sample Interval"], f"Sample Interval must be > 0 s, got {interval_s}")
    _check_time_base(src, lines["Sample Interval"], "Sample Interval", -trigger * interval_s,
                     interval_s, block.n_rows)
    _check_record_length(src, block, n_record)
    t_file = block.columns["time_s"]
    samples = block.columns["value_v"]
    peak = header.get("Pt Fmt", "Y").upper() == "ENV"
    rebuilt = (np.arange(block.n_rows) - trigger) * interval_s
    warns = []
    if peak:
        _check_even(src, block)
        dt_s = _pair_dt(t_file, interval_s)
    else:
        dt_s = interval_s
        worst = int(np.argmax(np.abs(t_file - rebuilt)))
        if abs(t_file[worst] - rebuilt[worst]) > interval_s / 2:
            warns.append(f"{src.path}:{block.row_line(worst)}: time column {float(t_file[worst])!r} s differs "
                         f"from (i - Trigger Point) * Sample Interval = {float(rebuilt[worst])!r} s by more than "
                         "half a sample; using the header")
    name = header["Source"]
    unit = header.get("Vertical Units", "V")
    channel = scope_channel(name, unit, samples, peak)
    return _capture(src, fmt, float(rebuilt[0]), dt_s, channel.vmin.size, peak, {name: channel},
                    header, warns)


def _read_new(src: TextFile) -> ScopeCapture:
    header, lines = {}, {}
    table_line = None
    for i in src.content_lines(0, 200):
        line = src.line(i)
        # Header rows are 'key,value[,]'; a spreadsheet re-save may use ';' or tab instead.
        fields = split_fields(line, next((s for s in ("\t", ";") if s in line), ","))
        if fields[0].upper() == "TIME":
            table_line = i
            break
        if fields[0]:
            header[fields[0]] = fields[1] if len(fields) > 1 else ""
            lines[fields[0]] = i + 1
    if table_line is None:
        raise FormatError(src.path, 1, "Tektronix new-style CSV (first cell 'Model') without a "
                                       "'TIME,CH1,...' row in its first 200 lines")
    dialect, named, n_fields = header_fields(src, table_line)
    channels_named = named[1:]
    if not channels_named or any(not c for c in channels_named):
        raise FormatError(src.path, table_line + 1, "expected 'TIME' then one name per channel "
                                                    f"(CH1, CH2...), got {excerpt(src.line(table_line))}")
    names = padded_names(["TIME"] + channels_named, n_fields)
    block = read_block(src, table_line + 1, names, dialect, numeric=["TIME"] + channels_named,
                       expect=",".join(["TIME"] + channels_named),
                       limits={"TIME": _TIME_LIMIT} | dict.fromkeys(channels_named, _VALUE_LIMIT))
    if block.n_rows < 2:
        raise FormatError(src.path, table_line + 2, "expected at least two data rows")
    t_file = block.columns["TIME"]
    if "Record Length" in header:
        _check_record_length(src, block, _number(src, header, lines, "Record Length", dialect.decimal))
    peak = header.get("Point Format", "Y").upper() == "ENV"
    interval_s = None
    if "Sample Interval" in header:
        interval_s = _number(src, header, lines, "Sample Interval", dialect.decimal)
    if peak:
        _check_even(src, block)
        n_times = block.n_rows // 2
        dt_s = (_pair_dt(t_file, interval_s) if interval_s
                else (t_file[2 * (n_times - 1)] - t_file[0]) / max(n_times - 1, 1))
    else:
        dt_s = interval_s or (t_file[-1] - t_file[0]) / (block.n_rows - 1)
    if not dt_s > 0:
        raise FormatError(src.path, table_line + 2, f"time does not increase (sample interval {float(dt_s)!r} s)")
    _check_time_base(src, lines.get("Sample Interval", table_line + 2), "Sample Interval",
                     float(t_file[0]), float(dt_s), block.n_rows)
    unit = header.get("Vertical Units", "V")
    channels = {c: scope_channel(c, unit, block.columns[c], peak) for c in channels_named}
    n_times = next(iter(channels.values())).vmin.size
    return _capture(src, "tektronix_new", float(t_file[0]), float(dt_s), n_times, peak, channels,
                    header, [])


def _check_record_length(src: TextFile, block, n_record: float) -> None:
    if n_record != block.n_rows:
        raise FormatError(src.path, block.row_line(block.n_rows - 1),
                          f"header Record Length is {n_record:g} but the file has {block.n_rows} data rows "
                          "(truncated file?)")


def _check_even(src: TextFile, block) -> None:
    if block.n_rows % 2:
        raise FormatError(src.path, block.row_line(block.n_rows - 1),
                          "peak-detect (ENV) capture with an odd number of samples: expected "
                          "alternating min and max values, the last one is unpaired")


def _capture(src, fmt, t0_s, dt_s, n_times, peak, channels, header, warns) -> ScopeCapture:
    for w in warns:
        warnings.warn(w, PipelineWarning, stacklevel=3)
    return ScopeCapture(path=src.path, format=fmt, t0_s=float(t0_s), dt_s=float(dt_s),
                        n_times=int(n_times), peak_detect=peak, channels=channels,
                        header=dict(header), warnings=tuple(warns), notes=src.notes)


# ----------------------------------------------------------------------------- samples
def _sample_values(n: int, seed: int) -> list[float]:
    """Electrode-like values on the instrument's 0.04 V grid, deterministic."""
    return [round(((i * 7 + seed) % 13 - 6) * 0.04, 2) for i in range(n)]


def tektronix_legacy_sample(sep: str = ",", decimal: str = ".") -> ScopeSample:
    """Render a 40-sample TDS/TBS legacy export laid out as the real TDS1012B file (18-row header)."""
    n, interval, trigger = 40, 2e-6, 10
    values = _sample_values(n, 0)
    header = [("Record Length", f"{n:.6e}"), ("Sample Interval", f"{interval:.6e}"),
              ("Trigger Point", f"{trigger:.12e}"), ("", ""), ("", ""), ("", ""),
              ("Source", "CH1"), ("Vertical Units", "V"), ("Vertical Scale", "1.000000e+00"),
              ("Vertical Offset", "0.000000e+00"), ("Horizontal Units", "s"),
              ("Horizontal Scale", "2.500000e-05"), ("Pt Fmt", "Y"), ("Yzero", "0.000000e+00"),
              ("Probe Atten", "1.000000e+01"), ("Model Number", "TBS1052B"),
              ("Serial Number", "C010101"), ("Firmware Version", "FV:v4.00")]
    lines = []
    for i, v in enumerate(values):
        key, val = header[i] if i < len(header) else ("", "")
        cells = [key, val.replace(".", decimal), "", f"{(i - trigger) * interval:16.12f}",
                 f"{v:9.5f}", ""]
        lines.append(sep.join(c.replace(".", decimal) if j >= 3 else c
                              for j, c in enumerate(cells)))
    return ScopeSample(tuple(lines), {"CH1": tuple(float(f"{v:9.5f}") for v in values)}, "V",
                       -trigger * interval, interval, 1, 4, sep)


def tektronix_new_sample(sep: str = ",", decimal: str = ".") -> ScopeSample:
    """Render a 30-row two-channel MSO/DPO new-style export (``Model`` block, ``TIME,CH1,CH2``)."""
    n, interval = 30, 4e-8
    head = ["Model,MSO3012", "Firmware Version,2.40", "", "Waveform Type,ANALOG,",
            "Point Format,Y,", f"Sample Interval,{interval:g},", f"Record Length,{n},",
            "Vertical Units,V,", "Label,,"]
    head = [h.replace(",", sep).replace(".", decimal) if h.startswith(("Sample", "Record"))
            else h.replace(",", sep) for h in head]
    ch1, ch2 = _sample_values(n, 1), _sample_values(n, 5)
    times = [(i - n // 2) * interval for i in range(n)]
    lines = head + [sep.join(["TIME", "CH1", "CH2"])] + [
        sep.join(f"{x:.8e}".replace(".", decimal) for x in (t, a, b))
        for t, a, b in zip(times, ch1, ch2, strict=True)]
    return ScopeSample(tuple(lines), {"CH1": tuple(float(f"{v:.8e}") for v in ch1),
                                      "CH2": tuple(float(f"{v:.8e}") for v in ch2)},
                       "V", float(f"{times[0]:.8e}"), interval, len(head) + 2, 1, sep)

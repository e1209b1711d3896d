"""Rohde & Schwarz RTB/RTM oscilloscope CSV exports (ecosystem.md section 3.3).

One header line naming the unit of each column (``in s,C1 in V,C2 in V``), then numeric rows;
no metadata block. Peak-detect (envelope) acquisitions write two rows per timestamp, min and
max in either order. Times are printed with about six significant digits, so the interval is
rebuilt from the first and last time, ``dt = (t_last - t_first) / (n_times - 1)``, never from
rounded differences.
"""

from __future__ import annotations

import re

import numpy as np

from pipeline.errors import FormatError
from pipeline.ingest._delimited import (
    Block,
    TextFile,
    header_fields,
    padded_names,
    read_block,
    scope_channel,
)
from pipeline.ingest.model import ScopeCapture

__all__ = ["read_rohde_schwarz_csv"]

_TIME = re.compile(r"^in s$")
_CHANNEL = re.compile(r"^(\S+) in (\S+)$")
# A file in which at least this share of the n/2 possible pairs of neighbours share their time
# is a peak-detect file (a broken pairing is then reported where it breaks); below it, equal
# neighbours are rounding collisions of a normal capture printed with six digits.
_PAIRED_SHARE = 0.9


def read_rohde_schwarz_csv(path) -> ScopeCapture:
    """Read a Rohde & Schwarz RTB/RTM CSV export.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    ScopeCapture
        ``format="rohde_schwarz"``; one channel per ``<name> in <unit>`` column. For peak-detect
        files (every timestamp written twice) ``peak_detect=True``, ``samples`` keeps both rows
        per timestamp in file order and ``vmin``/``vmax`` hold each pair's min and max.

    Raises
    ------
    FormatError
        Naming the file and 1-based line: wrong header, truncated row, non-numeric cell, time
        going backwards, an unpaired row in a peak-detect file, fewer than two timestamps.
    """
    src = TextFile.open(path)
    header = src.content_lines(0, 1)[0]
    dialect, named, n_fields = header_fields(src, header)
    matches = [_CHANNEL.match(f) for f in named[1:]]
    if not named or not _TIME.match(named[0]) or len(named) < 2 or not all(matches):
        raise FormatError(src.path, header + 1, "expected the Rohde & Schwarz header 'in s,C1 in V"
                                                f"[,C2 in V...]', got {src.line(header)[:80]!r}")
    channels = [m.group(1) for m in matches]
    units = [m.group(2) for m in matches]
    if len(set(channels)) != len(channels):
        raise FormatError(src.path, header + 1, f"channel names repeat in the header: {channels}")
    names = padded_names(["t_s"] + channels, n_fields)
    first = header + 1
    block = read_block(src, first, names, dialect, numeric=["t_s"] + channels,
                       expect=dialect.sep.join(named))
    t = block.columns["t_s"]
    n = block.n_rows
    if n < 2:
        raise FormatError(src.path, first + 1, f"expected at least two data rows, got {n}")

    peak = _is_peak_detect(src, block, t)
    times = t[0::2] if peak else t
    back = np.flatnonzero(np.diff(times) < 0)
    if back.size:
        row = (int(back[0]) + 1) * (2 if peak else 1)
        raise FormatError(src.path, block.row_line(row), f"time {float(t[row])!r} s is earlier "
                                                               f"than the previous row's {float(t[row - 1])!r} s")
    n_times = times.size
    if n_times < 2 or times[-1] == times[0]:
        raise FormatError(src.path, first + 1, "expected at least two distinct timestamps")
    dt_s = (float(times[-1]) - float(times[0])) / (n_times - 1)
    out = {name: scope_channel(name, unit, block.columns[name], peak)
           for name, unit in zip(channels, units, strict=True)}
    return ScopeCapture(path=src.path, format="rohde_schwarz", t0_s=float(times[0]), dt_s=dt_s,
                        n_times=int(n_times), peak_detect=peak, channels=out)


def _is_peak_detect(src: TextFile, block: Block, t: np.ndarray) -> bool:
    """True when every timestamp is written twice; raise where a peak-detect file breaks."""
    m = t.size // 2
    if np.count_nonzero(t[1:] == t[:-1]) < _PAIRED_SHARE * m:
        return False
    same = t[0: 2 * m: 2] == t[1: 2 * m: 2]
    if t.size % 2 == 0 and same.all():
        return True
    row = 2 * int(np.flatnonzero(~same)[0]) if not same.all() else t.size - 1
    raise FormatError(src.path, block.row_line(row),
                      f"peak-detect capture (two rows per timestamp): time {float(t[row])!r} s "
                      "appears only once (row lost or file truncated?)")

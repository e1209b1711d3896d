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

from pipeline.constants import TRIAL_LIMIT_S, VOLTAGE_LIMIT_V
from pipeline.errors import FormatError
from pipeline.ingest._delimited import (
    Block,
    TextFile,
    excerpt,
    header_fields,
    padded_names,
    read_block,
    scope_channel,
)
from pipeline.ingest.model import ScopeCapture, ScopeSample

__all__ = ["read_rohde_schwarz_csv", "rohde_schwarz_sample"]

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
    header = src.header_lines(1)[0]
    dialect, named, n_fields = header_fields(src, header)
    matches = [_CHANNEL.match(f) for f in named[1:]]
    if not named or not _TIME.match(named[0]) or len(named) < 2 or not all(matches):
        raise FormatError(src.path, header + 1, "expected the Rohde & Schwarz header 'in s,C1 in V"
                                                f"[,C2 in V...]', got {excerpt(src.line(header), 80)}")
    channels = [m.group(1) for m in matches]
    units = [m.group(2) for m in matches]
    if len(set(channels)) != len(channels):
        raise FormatError(src.path, header + 1, f"channel names repeat in the header: {channels}")
    names = padded_names(["t_s"] + channels, n_fields)
    first = header + 1
    block = read_block(src, first, names, dialect, numeric=["t_s"] + channels,
                       expect=dialect.sep.join(named),
                       limits={"t_s": (TRIAL_LIMIT_S, "s")} | dict.fromkeys(channels, (VOLTAGE_LIMIT_V, "V")))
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
                        n_times=int(n_times), peak_detect=peak, channels=out, notes=src.notes)


def _is_peak_detect(src: TextFile, block: Block, t: np.ndarray) -> bool:
    """Tell whether every timestamp is written twice; raise where a peak-detect file breaks."""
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


def rohde_schwarz_sample(sep: str = ",", decimal: str = ".") -> ScopeSample:
    """Render a 40-timestamp two-channel RTB export, times printed with six digits as the RTB does."""
    n, dt, t0 = 40, 1e-4, -0.6
    t = [t0 + dt * i for i in range(n)]
    c1 = [round(((i * 7) % 13 - 6) * 0.5, 2) for i in range(n)]
    c2 = [round(((i * 5) % 11 - 5) * 0.01, 3) for i in range(n)]
    lines = [sep.join(["in s", "C1 in V", "C2 in V"])] + [
        sep.join(f"{x:.5E}".replace(".", decimal) for x in row) for row in zip(t, c1, c2, strict=True)]
    first, last = float(f"{t[0]:.5E}"), float(f"{t[-1]:.5E}")
    return ScopeSample(tuple(lines), {"C1": tuple(float(f"{v:.5E}") for v in c1),
                                      "C2": tuple(float(f"{v:.5E}") for v in c2)},
                       "V", first, (last - first) / (n - 1), 2, 1, sep)

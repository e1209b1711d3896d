"""Cohort tables built from analysis.json documents (DESIGN.md section 5).

``trials_table`` flattens every trial of every document into one row, one column per entry of
:data:`pipeline.columns.COLUMNS` (a new column is a row there, not a change here);
``correlation_table`` correlates the onset-aligned smoothed trajectories of every pair of
trials. Both are pure and take typed documents (:class:`pipeline.document.SessionAnalysis`) or
their JSON. :func:`write_csv` is the one writer of ``OUT/tables/*.csv``: floats rounded to their
column's digits, formula-like text neutralised, written atomically.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np
import pandas as pd

from pipeline import columns as _columns
from pipeline.document import as_documents

#: The contract columns of ``OUT/tables/trials.csv``, in order (DESIGN.md section 5).
TRIALS_COLUMNS = tuple(c.key for c in _columns.COLUMNS if c.contract)

#: Extra columns after the contract ones.
TRIALS_EXTRA_COLUMNS = tuple(c.key for c in _columns.COLUMNS if not c.contract)

#: The contract columns of ``OUT/tables/correlations.csv``, then the extras.
CORRELATION_COLUMNS = tuple(c.key for c in _columns.CORRELATION_COLUMNS if c.contract)
CORRELATION_EXTRA_COLUMNS = tuple(c.key for c in _columns.CORRELATION_COLUMNS if not c.contract)


def _typed(frame: pd.DataFrame, spec) -> pd.DataFrame:
    """Give every column of ``spec`` its dtype: string, nullable Int64 or float64."""
    for col in spec:
        name = col.key
        if col.kind == "text":
            frame[name] = frame[name].astype("string")
        elif col.kind == "int":
            frame[name] = pd.array(
                [None if v is None or (isinstance(v, float) and math.isnan(v)) else int(v)
                 for v in frame[name]],
                dtype="Int64",
            )
        else:
            frame[name] = pd.to_numeric(frame[name], errors="coerce").astype("float64")
    return frame


def trials_table(analysis_docs: Iterable[Mapping]) -> pd.DataFrame:
    """One row per trial of every analysis document, cohort-wide.

    Parameters
    ----------
    analysis_docs : iterable of SessionAnalysis or dict
        ``fes-analysis/1`` documents (one per session), in the order the rows should appear.

    Returns
    -------
    DataFrame
        One column per :data:`pipeline.columns.COLUMNS` entry, in its order:
        :data:`TRIALS_COLUMNS`, then :data:`TRIALS_EXTRA_COLUMNS`.
        Units are in the names (``emd_s`` seconds, ``overshoot_deg`` degrees, ``delta_v_vpp``
        volts peak-to-peak, ``kp_deg_per_v`` degrees per Vpp). A value that was not measured is
        missing (NaN / NA, an empty cell in CSV); its reason stays in analysis.json. ``kc`` and
        ``tc`` are set only for PI controllers; open-loop rows carry only ``emd_s`` and the fits.
    """
    spec = _columns.COLUMNS
    rows = [{c.key: c.value(doc, trial) for c in spec}
            for doc in as_documents(analysis_docs) for trial in doc.trials]
    frame = pd.DataFrame.from_records(rows, columns=[c.key for c in spec])
    return _typed(frame, spec)


def _trajectory(trial, signal: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Finite (t_s, value) samples of one trajectory series, or None when absent."""
    t, y = trial.trajectory.t_s, trial.trajectory.series(signal)
    if not t or not y or len(t) != len(y):
        return None
    t_arr = np.array([math.nan if v is None else v for v in t], dtype=float)
    y_arr = np.array([math.nan if v is None else v for v in y], dtype=float)
    keep = np.isfinite(t_arr) & np.isfinite(y_arr)
    if keep.sum() < 2:
        return None
    return t_arr[keep], y_arr[keep]


def correlation_table(
    analysis_docs: Iterable[Mapping],
    *,
    signal: str = "smoothed_deg",
    kinds: tuple[str, ...] = ("closed_loop",),
    dt_s: float | None = None,
) -> pd.DataFrame:
    """Pairwise correlation of onset-aligned trajectories across all trials (each pair once).

    Parameters
    ----------
    analysis_docs : iterable of SessionAnalysis or dict
        ``fes-analysis/1`` documents.
    signal : str, default "smoothed_deg"
        Trajectory series to correlate: the Kalman-smoothed angle relative to baseline, on
        the time grid ``trajectory.t_s`` (seconds from stimulation onset).
    kinds : tuple of str, default ("closed_loop",)
        Trial kinds included (the source correlates closed-loop tests, Tables 5, 8, 10, 17, 19).
    dt_s : float, optional
        Common resampling step, seconds. Default: the largest log period over the included
        trials, so that every pair is compared on the same grid.

    Returns
    -------
    DataFrame
        Columns :data:`CORRELATION_COLUMNS` (``r`` Pearson correlation factor of
        :func:`pipeline.analysis.correlation.trial_correlation`, ``n`` the number of common grid
        points), then ``session_a``, ``session_b``, ``reason`` (why ``r`` is missing); one row
        per unordered pair, ``a`` before ``b`` in document and trial order.
    """
    from pipeline.analysis import correlation

    entries = []
    for doc in as_documents(analysis_docs):
        for trial in doc.trials:
            if trial.kind not in kinds:
                continue
            series = _trajectory(trial, signal)
            if series is not None:
                entries.append(((doc.volunteer, doc.session, trial.trial), series))
    if dt_s is None and entries:
        dt_s = max(float(np.median(np.diff(t))) for _, (t, _) in entries)
    matrix = _matrix(correlation, entries, dt_s)
    rows = []
    for i, (key_a, (t_a, y_a)) in enumerate(entries):
        for j in range(i + 1, len(entries)):
            key_b, (t_b, y_b) = entries[j]
            if matrix is not None:
                r, n = matrix[0][i, j], int(matrix[1][i, j])
                reason = None if math.isfinite(r) else "undefined: fewer than 3 common grid " \
                    "points or a constant trajectory"
            else:
                r, n, reason = _pair(correlation.trial_correlation, t_a, y_a, t_b, y_b, dt_s)
            rows.append({
                "volunteer_a": key_a[0], "trial_a": key_a[2], "volunteer_b": key_b[0],
                "trial_b": key_b[2], "r": r, "n": n, "session_a": key_a[1],
                "session_b": key_b[1], "reason": reason,
            })
    spec = _columns.CORRELATION_COLUMNS
    frame = pd.DataFrame.from_records(rows, columns=[c.key for c in spec])
    for col in spec:
        if col.kind == "text":
            frame[col.key] = frame[col.key].astype("string")
    frame["r"] = frame["r"].astype("float64")
    frame["n"] = frame["n"].astype("int64")
    return frame


def _matrix(correlation, entries, dt_s):
    """All pairs at once via ``correlation_matrix`` (vectorised), or None to go pair by pair."""
    func = getattr(correlation, "correlation_matrix", None)
    if func is None or len(entries) < 2:
        return None
    try:
        _, r, n = func({i: series for i, (_, series) in enumerate(entries)}, dt_s=dt_s)
    except ValueError:
        return None  # one unusable trajectory: the pairwise path records which pairs fail
    return r, n


def _pair(trial_correlation, t_a, y_a, t_b, y_b, dt_s) -> tuple[float, int, str | None]:
    try:
        res = trial_correlation(t_a, y_a, t_b, y_b, dt_s=dt_s)
    except ValueError as exc:
        return math.nan, 0, str(exc)
    r = getattr(res, "r", None)
    if r is None:
        return math.nan, int(res.n), getattr(res, "reason", None) or "undefined"
    return float(r), int(res.n), None


def pair_lookup(corr_df: pd.DataFrame) -> dict[tuple, tuple[float, int, str | None]]:
    """Map both orders of every pair ``((volunteer, session, trial), (...))`` to ``(r, n, reason)``."""
    out: dict[tuple, tuple[float, int, str | None]] = {}
    has_reason = "reason" in corr_df.columns
    for row in corr_df.itertuples(index=False):
        a = (row.volunteer_a, row.session_a, row.trial_a)
        b = (row.volunteer_b, row.session_b, row.trial_b)
        reason = row.reason if has_reason and not pd.isna(row.reason) else None
        out[(a, b)] = out[(b, a)] = (float(row.r), int(row.n), reason)
    return out


#: First characters that make a spreadsheet read a cell as a formula (OWASP "CSV Injection":
#: ``=``, ``+``, ``-``, ``@``, tab and carriage return).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def neutralise_formula(text: str) -> str:
    """Return ``text`` prefixed with ``'`` when a spreadsheet would run it as a formula.

    A volunteer id, trial id or error message is data; ``=HYPERLINK(...)`` in one would be run
    by the spreadsheet a reader opens trials.csv in. OWASP's remedy: prefix such cells with a
    single quote, which spreadsheets show as text.
    """
    return "'" + text if text.startswith(_FORMULA_START) else text


def _text_cell(value):
    """Return a text cell as written: formulas neutralised, line ends inside it made LF.

    Python's csv writer (under pandas) quotes a field with a line feed in it but not one with a
    bare carriage return, which readers then take for the end of the row.
    """
    if not isinstance(value, str):
        return value
    return neutralise_formula(value).replace("\r\n", "\n").replace("\r", "\n")


def _csv_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` as written: floats rounded to their column's digits, text cells neutralised."""
    spec = {c.key: c for c in (*_columns.COLUMNS, *_columns.CORRELATION_COLUMNS)}
    out = frame.copy()
    for name in out.columns:
        col = spec.get(name)
        if col is not None and col.digits is not None:
            out[name] = out[name].round(col.digits)
        elif pd.api.types.is_string_dtype(out[name]) or out[name].dtype == object:
            out[name] = out[name].map(_text_cell)
    return out


def csv_text(frame: pd.DataFrame) -> str:
    """Return the CSV text of a cohort table, as ``OUT/tables/*.csv`` hold it.

    Parameters
    ----------
    frame : DataFrame
        :func:`trials_table` or :func:`correlation_table`.

    Returns
    -------
    str
        Header and one line per row, newline line ends, missing values as empty cells. Floats
        are rounded to their column's ``digits`` (:data:`pipeline.columns.COLUMNS`; the frame
        keeps full precision), and text cells a spreadsheet would read as a formula are
        prefixed with ``'`` (:func:`neutralise_formula`).
    """
    return _csv_frame(frame).to_csv(index=False, lineterminator="\n")


def write_csv(frame: pd.DataFrame, path) -> None:
    """Write :func:`csv_text` of ``frame`` to ``path`` (the one place cohort CSVs are written).

    Through a temporary name (:func:`pipeline._io.atomic_write_text`): ``path`` is never
    half-written.
    """
    from pipeline._io import atomic_write_text

    atomic_write_text(path, csv_text(frame))

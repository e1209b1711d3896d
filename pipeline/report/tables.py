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
    """Pairwise correlation of trajectories across all trials (each pair once), docs/statistics.md.

    Each pair is compared on its common stimulation window (onset to the shorter of the two
    stimulation ends), onset-aligned, on the log grid
    (:data:`pipeline.analysis.correlation.CORRELATION_RULE`).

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
        points), then ``session_a``, ``session_b``, ``reason`` (why ``r`` is missing),
        ``window_s``, ``r_shape``, ``n_eff``, ``p_eff``; one row per unordered pair, ``a``
        before ``b`` in document and trial order.
    """
    from pipeline.analysis import correlation

    entries = []
    for doc in as_documents(analysis_docs):
        for trial in doc.trials:
            if trial.kind not in kinds:
                continue
            series = _trajectory(trial, signal)
            if series is None:
                continue
            window = (None if trial.stim_on_s is None or trial.stim_off_s is None
                      else trial.stim_off_s - trial.stim_on_s)
            entries.append(((doc.volunteer, doc.session, trial.trial), series, window,
                            trial.target_deg))
    if dt_s is None and entries:
        dt_s = max(float(np.median(np.diff(e[1][0]))) for e in entries)
    matrix = _matrix(correlation, entries, dt_s)
    rows = []
    for i, (key_a, _, _, _) in enumerate(entries):
        for j in range(i + 1, len(entries)):
            key_b = entries[j][0]
            if matrix is not None:
                values = {k: float(getattr(matrix, k)[i, j])
                          for k in ("r", "window_s", "r_shape", "n_eff", "p_eff")}
                values["n"] = int(matrix.n[i, j])
                values["reason"] = None if math.isfinite(values["r"]) else \
                    "undefined: fewer than 3 common grid points or a constant trajectory"
            else:
                values = _pair(correlation.trial_correlation, entries[i], entries[j], dt_s)
            rows.append({
                "volunteer_a": key_a[0], "trial_a": key_a[2], "volunteer_b": key_b[0],
                "trial_b": key_b[2], "session_a": key_a[1], "session_b": key_b[1], **values,
            })
    spec = _columns.CORRELATION_COLUMNS
    frame = pd.DataFrame.from_records(rows, columns=[c.key for c in spec])
    for col in spec:
        if col.kind == "text":
            frame[col.key] = frame[col.key].astype("string")
        elif col.kind == "float":
            frame[col.key] = pd.to_numeric(frame[col.key]).astype("float64")
    frame["n"] = frame["n"].astype("int64")
    return frame


def _matrix(correlation, entries, dt_s):
    """All pairs at once via ``pairwise_correlations`` (vectorised), or None to go pair by pair."""
    func = getattr(correlation, "pairwise_correlations", None)
    if func is None or len(entries) < 2:
        return None
    try:
        return func({i: e[1] for i, e in enumerate(entries)}, dt_s=dt_s,
                    windows_s={i: e[2] for i, e in enumerate(entries)},
                    targets_deg={i: e[3] for i, e in enumerate(entries)})
    except ValueError:
        return None  # one unusable trajectory: the pairwise path records which pairs fail


def _pair(trial_correlation, entry_a, entry_b, dt_s) -> dict:
    """Return one pair's ``r``, ``n``, ``reason``, ``window_s``, ``r_shape``, ``n_eff``, ``p_eff``.

    An unusable trajectory gives NaN values and its error as the reason.
    """
    (_, (t_a, y_a), w_a, g_a), (_, (t_b, y_b), w_b, g_b) = entry_a, entry_b
    empty = {"r": math.nan, "n": 0, "window_s": math.nan, "r_shape": math.nan,
             "n_eff": math.nan, "p_eff": math.nan}
    targets = (g_a, g_b) if g_a is not None and g_b is not None else (None, None)
    try:
        res = trial_correlation(t_a, y_a, t_b, y_b, dt_s=dt_s, window_a_s=w_a, window_b_s=w_b,
                                target_a_deg=targets[0], target_b_deg=targets[1])
    except ValueError as exc:
        return {**empty, "reason": str(exc)}
    values = {k: math.nan if getattr(res, k) is None else float(getattr(res, k))
              for k in ("r", "window_s", "r_shape", "n_eff", "p_eff")}
    values["n"] = int(res.n)
    values["reason"] = None if res.r is not None else (res.reason or "undefined")
    return values


def pair_details(corr_df: pd.DataFrame) -> dict[tuple, dict]:
    """Map both orders of every pair to its ``window_s``, ``n_eff`` and ``r_shape`` (NaN if absent)."""
    out: dict[tuple, dict] = {}
    for row in corr_df.to_dict("records"):
        a = (row["volunteer_a"], row["session_a"], row["trial_a"])
        b = (row["volunteer_b"], row["session_b"], row["trial_b"])
        out[(a, b)] = out[(b, a)] = {k: row.get(k, math.nan)
                                     for k in ("window_s", "n_eff", "r_shape")}
    return out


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

"""Cohort tables built from analysis.json documents (DESIGN.md section 5).

``trials_table`` flattens every trial of every document into one row; ``correlation_table``
correlates the onset-aligned smoothed trajectories of every pair of trials. Both are pure: the
runner writes them to ``OUT/tables/``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np
import pandas as pd

from pipeline.controllers import table_gains

#: The contract columns of ``OUT/tables/trials.csv``, in order (DESIGN.md section 5).
TRIALS_COLUMNS = (
    "volunteer", "session", "trial", "kind", "side", "joint", "muscles", "kc", "tc",
    "target_deg", "antagonist_ratio", "emd_s", "ppm_s", "overshoot_deg", "settling_s",
    "delta_v_vpp", "delta_v_measured_vpp", "rise_time_s", "steady_error_deg", "kp_deg_per_v",
    "tp_s", "delay_s", "fo_fit_pct", "kp_rule_deg_per_v", "tp_rule_s", "arx_na", "arx_nb",
    "arx_nk", "arx_fit_pct", "replay_r", "replay_rmse_deg",
)

#: Extra columns after the contract ones.
TRIALS_EXTRA_COLUMNS = (
    "condition", "controller_type", "overshoot_pct", "delta_v_source", "fo_rule_fit_pct",
    "arx_fit_pred_pct", "arx_validation_trial", "arx_validation_fit_pct", "replay_plant",
    "replay_own_r", "replay_own_rmse_deg", "log_period_s", "stim_on_s", "stim_off_s", "version",
    "n_slips",
)

#: The contract columns of ``OUT/tables/correlations.csv``, then the extras.
CORRELATION_COLUMNS = ("volunteer_a", "trial_a", "volunteer_b", "trial_b", "r", "n")
CORRELATION_EXTRA_COLUMNS = ("session_a", "session_b", "reason")

_STRING_COLUMNS = {
    "volunteer", "session", "trial", "kind", "side", "joint", "muscles", "condition",
    "controller_type", "delta_v_source", "arx_validation_trial", "replay_plant", "version",
}
_INT_COLUMNS = {"arx_na", "arx_nb", "arx_nk", "n_slips"}
_METRIC_KEYS = (
    "emd_s", "ppm_s", "overshoot_deg", "settling_s", "delta_v_vpp", "delta_v_measured_vpp",
    "rise_time_s", "steady_error_deg", "overshoot_pct", "delta_v_source",
)


def _section(mapping: Mapping | None, key: str) -> Mapping:
    """``mapping[key]`` when it is a mapping, else an empty one (missing and null sections)."""
    value = (mapping or {}).get(key)
    return value if isinstance(value, Mapping) else {}


def _trial_row(doc: Mapping, trial: Mapping) -> dict:
    controller = _section(trial, "controller")
    metrics = _section(trial, "metrics")
    fo = _section(trial, "first_order")
    arx = _section(trial, "arx")
    replay = _section(trial, "replay")
    row = {
        "volunteer": doc.get("volunteer"),
        "session": doc.get("session"),
        "trial": trial.get("trial"),
        "kind": trial.get("kind"),
        "side": doc.get("side"),
        "joint": doc.get("joint"),
        "muscles": trial.get("muscles"),
        **table_gains(controller)[0],
        "target_deg": trial.get("target_deg"),
        "antagonist_ratio": trial.get("antagonist_ratio"),
        "kp_deg_per_v": fo.get("kp_deg_per_v"),
        "tp_s": fo.get("tp_s"),
        "delay_s": fo.get("delay_s"),
        "fo_fit_pct": fo.get("fit_pct"),
        "kp_rule_deg_per_v": fo.get("kp_rule_deg_per_v"),
        "tp_rule_s": fo.get("tp_rule_s"),
        "fo_rule_fit_pct": fo.get("rule_fit_pct"),
        "arx_na": arx.get("na"),
        "arx_nb": arx.get("nb"),
        "arx_nk": arx.get("nk"),
        "arx_fit_pct": arx.get("fit_pct"),
        "arx_fit_pred_pct": arx.get("fit_pred_pct"),
        "arx_validation_trial": _section(arx, "validation").get("trial"),
        "arx_validation_fit_pct": _section(arx, "validation").get("fit_pct"),
        "replay_r": replay.get("r"),
        "replay_rmse_deg": replay.get("rmse_deg"),
        "replay_plant": replay.get("plant"),
        "replay_own_r": _section(trial, "replay_own").get("r"),
        "replay_own_rmse_deg": _section(trial, "replay_own").get("rmse_deg"),
        "condition": doc.get("condition"),
        "controller_type": controller.get("type"),
        "log_period_s": trial.get("log_period_s"),
        "stim_on_s": trial.get("stim_on_s"),
        "stim_off_s": trial.get("stim_off_s"),
        "version": doc.get("version"),
        # Failed trials and documents written before slip detection carry no slips list.
        "n_slips": len(trial["slips"]) if isinstance(trial.get("slips"), list) else None,
    }
    row.update({key: metrics.get(key) for key in _METRIC_KEYS})
    return row


def trials_table(analysis_docs: Iterable[Mapping]) -> pd.DataFrame:
    """One row per trial of every analysis document, cohort-wide.

    Parameters
    ----------
    analysis_docs : iterable of dict
        ``fes-analysis/1`` documents (one per session), in the order the rows should appear.

    Returns
    -------
    DataFrame
        Columns :data:`TRIALS_COLUMNS` in that order, then :data:`TRIALS_EXTRA_COLUMNS`.
        Units are in the names (``emd_s`` seconds, ``overshoot_deg`` degrees, ``delta_v_vpp``
        volts peak-to-peak, ``kp_deg_per_v`` degrees per Vpp). A value that was not measured is
        missing (NaN / NA, an empty cell in CSV); its reason stays in analysis.json. ``kc`` and
        ``tc`` are set only for PI controllers; open-loop rows carry only ``emd_s`` and the fits.
    """
    rows = [_trial_row(doc, trial) for doc in analysis_docs for trial in doc.get("trials") or ()]
    columns = TRIALS_COLUMNS + TRIALS_EXTRA_COLUMNS
    frame = pd.DataFrame.from_records(rows, columns=list(columns))
    for name in columns:
        if name in _STRING_COLUMNS:
            frame[name] = frame[name].astype("string")
        elif name in _INT_COLUMNS:
            frame[name] = pd.array(
                [None if v is None or (isinstance(v, float) and math.isnan(v)) else int(v)
                 for v in frame[name]],
                dtype="Int64",
            )
        else:
            frame[name] = pd.to_numeric(frame[name], errors="coerce").astype("float64")
    return frame


def _trajectory(trial: Mapping, signal: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Finite (t_s, value) samples of one trajectory series, or None when absent."""
    traj = _section(trial, "trajectory")
    t, y = traj.get("t_s"), traj.get(signal)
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
    analysis_docs : iterable of dict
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
    for doc in analysis_docs:
        for trial in doc.get("trials") or ():
            if trial.get("kind") not in kinds:
                continue
            series = _trajectory(trial, signal)
            if series is not None:
                entries.append(((doc.get("volunteer"), doc.get("session"), trial.get("trial")), series))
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
    columns = list(CORRELATION_COLUMNS + CORRELATION_EXTRA_COLUMNS)
    frame = pd.DataFrame.from_records(rows, columns=columns)
    for name in ("volunteer_a", "trial_a", "volunteer_b", "trial_b", "session_a", "session_b",
                 "reason"):
        frame[name] = frame[name].astype("string")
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


def csv_text(frame: pd.DataFrame) -> str:
    """Return the CSV text of a cohort table, as ``OUT/tables/*.csv`` hold it.

    Parameters
    ----------
    frame : DataFrame
        :func:`trials_table` or :func:`correlation_table`.

    Returns
    -------
    str
        Header and one line per row, newline line ends, missing values as empty cells.
    """
    return frame.to_csv(index=False, lineterminator="\n")


def write_csv(frame: pd.DataFrame, path) -> None:
    """Write :func:`csv_text` of ``frame`` to ``path`` (the one place cohort CSVs are written)."""
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(csv_text(frame))

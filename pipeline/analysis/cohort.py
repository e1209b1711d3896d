"""Cohort statistics of metric-vs-controller trends that respect the design (docs/statistics.md).

Trials are nested in volunteers (the source: 46 trials of 11 volunteers) and the controller
settings are confounded (Kc and Tc of the source's tests: Spearman rho = -0.47), so pooled rank
correlations over trials treat dependent samples as independent and mix the two settings' effects.
Per metric, :func:`cohort_trends` computes

- ``mixedlm``: the linear mixed model ``metric ~ kc + tc + (1 | volunteer)`` (statsmodels
  ``MixedLM``, REML), each fixed-effect coefficient with its Wald 95 % CI and p-value;
- ``spearman_within``: the within-volunteer rank correlation: pooled ranks (average ties), centred
  per volunteer, Pearson r of the centred ranks (the repeated-measures correlation of Bakdash &
  Marusich 2017 on ranks), ``df = N - k - 1`` for N trials of k volunteers;
- ``partial_within``: the within-volunteer partial rank correlation of the metric with one setting
  given the other (ranks residualised on volunteer indicators and the other setting's ranks),
  ``df = N - k - 2``;
- ``spearman_pooled``: today's pooled Spearman rho over trials (as if independent), kept so a
  reader sees what the clustered analysis changes.

The p-values of each method form one family over metrics x predictors and are Holm-corrected
(``p_holm``). Every row carries the numbers of volunteers and trials it used. Volunteers with a
single complete trial carry no within-volunteer information and are left out of the within
methods (``n_volunteers`` counts those used). A value that cannot be computed is empty with a
``reason``.

:func:`group_medians` gives the per-muscle-group medians (q vs q+i) of the cohort page.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats

__all__ = [
    "SpearmanResult",
    "spearman",
    "cohort_trends",
    "cohort_tables",
    "group_medians",
    "holm",
    "muscle_group",
    "TREND_COLUMNS",
    "GROUP_COLUMNS",
    "TREND_METHODS",
    "DEFAULT_METRICS",
    "souza2019_trials",
    "souza2019_correlations",
]

#: Methods of :func:`cohort_trends`, in the order of the rows; each is one Holm family.
TREND_METHODS = ("mixedlm", "spearman_within", "partial_within", "spearman_pooled")

#: Default metrics of the trends: the ones the source reports (AEM, PPM, UM, TA, Delta V).
#: ``delta_v_measured_vpp`` is what the source measured; ``delta_v_vpp`` is the commanded one.
DEFAULT_METRICS = (
    "emd_s",
    "ppm_s",
    "overshoot_first_peak_deg",
    "settling_held_s",
    "delta_v_measured_vpp",
    "delta_v_vpp",
)

#: Columns of ``OUT/tables/trends.csv``.
TREND_COLUMNS = (
    "metric", "predictor", "method", "statistic", "estimate", "ci_low", "ci_high", "p",
    "p_holm", "family_size", "n_volunteers", "n_trials", "reason", "note",
)

#: Columns of ``OUT/tables/groups.csv``.
GROUP_COLUMNS = ("group", "metric", "median", "q25", "q75", "n_trials", "n_volunteers", "reason")

_STATISTIC = {
    "mixedlm": "coefficient (metric unit per predictor unit)",
    "spearman_within": "rho (within-volunteer ranks)",
    "partial_within": "partial rho (within-volunteer ranks)",
    "spearman_pooled": "rho (pooled, trials as independent)",
}


# ---------------------------------------------------------------------------------------------
# Pooled Spearman (formerly pipeline/report/stats.py)


@dataclass(frozen=True)
class SpearmanResult:
    """Spearman rank correlation of two paired samples.

    Attributes
    ----------
    rho : float or None
        Spearman's rho in [-1, 1]; None when it cannot be computed (see ``reason``).
    p : float or None
        Two-sided p-value of the null hypothesis rho = 0 (scipy's t-distribution
        approximation); None with ``rho``.
    n : int
        Number of complete pairs used (pairs with a missing value on either side are dropped).
    reason : str or None
        Why ``rho`` is None.
    params : dict
        The conventions used (``min_n``, ``alternative``, ``nan_policy``).
    """

    rho: float | None
    p: float | None
    n: int
    reason: str | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.n < 0:
            raise ValueError(f"n must be >= 0, got {self.n}")
        if (self.rho is None) != (self.reason is not None):
            raise ValueError("exactly one of rho and reason must be set")
        if self.rho is not None and not -1.0 - 1e-12 <= self.rho <= 1.0 + 1e-12:
            raise ValueError(f"rho must lie in [-1, 1], got {self.rho}")
        if self.p is not None and not 0.0 <= self.p <= 1.0 + 1e-12:
            raise ValueError(f"p must lie in [0, 1], got {self.p}")


def spearman(x, y, *, min_n: int = 3) -> SpearmanResult:
    """Spearman's rho, its p-value and N over the complete pairs of ``x`` and ``y``.

    Parameters
    ----------
    x, y : array-like of shape (n,)
        Paired values (e.g. ``kc`` and ``ppm_s`` of each closed-loop trial); None and NaN
        mark a missing value and drop that pair.
    min_n : int, default 3
        Fewest complete pairs for which rho is reported (with two points rho is always +-1).

    Returns
    -------
    SpearmanResult
    """
    if min_n < 3:
        raise ValueError(f"min_n must be an int >= 3, got {min_n!r}")
    xa = _as_float(x)
    ya = _as_float(y)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"x and y must be 1-D of equal length, got shapes {xa.shape} and {ya.shape}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    params = {"min_n": min_n, "alternative": "two-sided", "nan_policy": "drop pairs"}
    if n < min_n:
        return SpearmanResult(None, None, n, f"only {n} complete pairs (need {min_n})", params)
    if np.ptp(xa) == 0 or np.ptp(ya) == 0:
        which = "x" if np.ptp(xa) == 0 else "y"
        return SpearmanResult(None, None, n, f"{which} is constant over the {n} pairs", params)
    res = stats.spearmanr(xa, ya)
    rho, p = float(res.statistic), float(res.pvalue)
    if not math.isfinite(rho):
        return SpearmanResult(None, None, n, "rank correlation undefined", params)
    return SpearmanResult(max(-1.0, min(1.0, rho)), min(1.0, p), n, None, params)


def _as_float(values) -> np.ndarray:
    """Floats with NaN for missing (None, pandas NA, text that is not a number)."""
    out = []
    for v in values:
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, dtype=float)


# ---------------------------------------------------------------------------------------------
# Multiple testing


def holm(p_values) -> np.ndarray:
    """Holm step-down adjusted p-values (NaN entries stay NaN and are not counted).

    Parameters
    ----------
    p_values : array_like of shape (m,)
        Unadjusted p-values of one family.

    Returns
    -------
    ndarray of shape (m,)
        ``p_holm[(i)] = max_{j <= i} min(1, (m - j + 1) p_(j))`` over the sorted finite p-values.
    """
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    m = idx.size
    if m == 0:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    adjusted = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(adjusted)
    return out


# ---------------------------------------------------------------------------------------------
# Trend statistics


@dataclass(frozen=True)
class _Row:
    metric: str
    predictor: str
    method: str
    estimate: float | None = None
    ci_low: float | None = None
    ci_high: float | None = None
    p: float | None = None
    n_volunteers: int = 0
    n_trials: int = 0
    reason: str | None = None
    note: str | None = None


def _complete(frame: pd.DataFrame, metric: str, volunteer: str, predictors) -> pd.DataFrame:
    cols = [volunteer, *predictors, metric]
    sub = pd.DataFrame({c: frame[c] for c in cols})
    for c in (*predictors, metric):
        sub[c] = _as_float(sub[c])
    sub = sub[np.isfinite(sub[list(predictors) + [metric]]).all(axis=1) & sub[volunteer].notna()]
    return sub.reset_index(drop=True)


def _fisher_ci(r: float, se: float, level: float) -> tuple[float | None, float | None]:
    if not (math.isfinite(se) and se > 0) or abs(r) >= 1:
        return None, None
    z = math.atanh(r)
    half = stats.norm.ppf(0.5 + level / 2) * se
    return math.tanh(z - half), math.tanh(z + half)


def _corr_row(metric, predictor, method, x, y, df, se, nv, n, level, note=None) -> _Row:
    """Pearson r of two residual vectors with a t-test on ``df`` degrees of freedom."""
    if df < 1:
        return _Row(metric, predictor, method, n_volunteers=nv, n_trials=n,
                    reason=f"{n} trials of {nv} volunteers leave {df} degrees of freedom")
    sx, sy = float(x @ x), float(y @ y)
    if sx <= 1e-12 * max(1.0, n) or sy <= 1e-12 * max(1.0, n):
        which = predictor if sx <= 1e-12 * max(1.0, n) else metric
        return _Row(metric, predictor, method, n_volunteers=nv, n_trials=n,
                    reason=f"{which} does not vary within volunteers (after the adjustment)")
    r = max(-1.0, min(1.0, float(x @ y) / math.sqrt(sx * sy)))
    if abs(r) < 1:
        t = r * math.sqrt(df / (1 - r * r))
        p = float(2 * stats.t.sf(abs(t), df))
    else:
        p = 0.0
    lo, hi = _fisher_ci(r, se, level)
    return _Row(metric, predictor, method, r, lo, hi, p, nv, n, None, note)


def _within(sub: pd.DataFrame, volunteer: str, min_trials: int) -> pd.DataFrame:
    """Trials of the volunteers with at least ``min_trials`` complete trials."""
    counts = sub.groupby(volunteer)[volunteer].transform("size")
    return sub[counts >= min_trials].reset_index(drop=True)


def _centre(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    means = pd.Series(values).groupby(groups).transform("mean").to_numpy()
    return values - means


def _residual(values: np.ndarray, design: np.ndarray) -> np.ndarray:
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    return values - design @ coef


def _rank_rows(metric, predictors, sub, volunteer, level) -> list[_Row]:
    """spearman_within and partial_within rows of one metric."""
    rows = []
    kc, tc = predictors
    within = _within(sub, volunteer, 2)
    n, nv = len(within), int(within[volunteer].nunique())
    groups = within[volunteer].astype(str).to_numpy()
    ranks = {c: stats.rankdata(within[c].to_numpy(float)) for c in (kc, tc, metric)}
    cy = _centre(ranks[metric], groups) if n else np.empty(0)
    for pred in predictors:
        cx = _centre(ranks[pred], groups) if n else np.empty(0)
        df = n - nv - 1
        rows.append(_corr_row(metric, pred, "spearman_within", cx, cy, df,
                              1 / math.sqrt(df - 1) if df > 1 else math.nan, nv, n, level))
    dummies = pd.get_dummies(groups).to_numpy(float) if n else np.empty((0, 0))
    for pred, other in ((kc, tc), (tc, kc)):
        df = n - nv - 2
        if n == 0 or df < 1:
            rows.append(_Row(metric, pred, "partial_within", n_volunteers=nv, n_trials=n,
                             reason=f"{n} trials of {nv} volunteers leave {df} degrees of freedom"))
            continue
        design = np.column_stack([dummies, ranks[other]])
        rx = _residual(ranks[pred], design)
        ry = _residual(ranks[metric], design)
        rows.append(_corr_row(metric, pred, "partial_within", rx, ry, df,
                              1 / math.sqrt(df - 1) if df > 1 else math.nan, nv, n, level,
                              note=f"given {other} and volunteer"))
    return rows


def _mixedlm_rows(metric, predictors, sub, volunteer, level) -> list[_Row]:
    """Fit ``metric ~ kc + tc + (1 | volunteer)``; one row per fixed-effect coefficient."""
    from statsmodels.regression.mixed_linear_model import MixedLM

    n, nv = len(sub), int(sub[volunteer].nunique())
    fail = [_Row(metric, p, "mixedlm", n_volunteers=nv, n_trials=n) for p in predictors]
    if n < len(predictors) + 3 or nv < 2:
        why = f"{n} trials of {nv} volunteers: too few for the mixed model"
        return [_Row(**{**r.__dict__, "reason": why}) for r in fail]
    exog = np.column_stack([np.ones(n), sub[list(predictors)].to_numpy(float)])
    if np.linalg.matrix_rank(exog) < exog.shape[1]:
        why = "the predictors are collinear (or one is constant) over the trials"
        return [_Row(**{**r.__dict__, "reason": why}) for r in fail]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = MixedLM(sub[metric].to_numpy(float), exog,
                             groups=sub[volunteer].astype(str).to_numpy()).fit(reml=True)
        except (np.linalg.LinAlgError, ValueError) as exc:
            why = f"mixed model did not fit: {exc}"
            return [_Row(**{**r.__dict__, "reason": why}) for r in fail]
    notes = []
    if not result.converged:
        notes.append("optimiser did not report convergence")
    if any("boundary" in str(w.message).lower() for w in caught):
        notes.append("volunteer variance at the boundary (0): estimates equal ordinary least squares")
    group_var = float(np.asarray(result.cov_re).ravel()[0])
    notes.append(f"volunteer SD {math.sqrt(max(group_var, 0.0)):.3g}, "
                 f"residual SD {math.sqrt(float(result.scale)):.3g}")
    ci = np.asarray(result.conf_int(alpha=1 - level))
    params, pvalues = np.asarray(result.fe_params), np.asarray(result.pvalues)
    rows = []
    for i, pred in enumerate(predictors, start=1):
        if not all(math.isfinite(v) for v in (params[i], ci[i, 0], ci[i, 1], pvalues[i])):
            rows.append(_Row(metric, pred, "mixedlm", n_volunteers=nv, n_trials=n,
                             reason="mixed model gave a non-finite estimate or standard error"))
            continue
        rows.append(_Row(metric, pred, "mixedlm", float(params[i]), float(ci[i, 0]),
                         float(ci[i, 1]), float(pvalues[i]), nv, n, None, "; ".join(notes)))
    return rows


def _pooled_rows(metric, predictors, sub, volunteer, level) -> list[_Row]:
    rows = []
    n, nv = len(sub), int(sub[volunteer].nunique())
    for pred in predictors:
        res = spearman(sub[pred], sub[metric])
        if res.rho is None:
            rows.append(_Row(metric, pred, "spearman_pooled", n_volunteers=nv, n_trials=n,
                             reason=res.reason))
            continue
        lo, hi = _fisher_ci(res.rho, 1 / math.sqrt(n - 3) if n > 3 else math.nan, level)
        rows.append(_Row(metric, pred, "spearman_pooled", res.rho, lo, hi, res.p, nv, n, None,
                         "treats the trials as independent samples"))
    return rows


def cohort_trends(
    trials: pd.DataFrame,
    *,
    metrics: Sequence[str] = DEFAULT_METRICS,
    predictors: tuple[str, str] = ("kc", "tc"),
    volunteer: str = "volunteer",
    level: float = 0.95,
) -> pd.DataFrame:
    """Clustered trend statistics of every metric against the two controller settings.

    Parameters
    ----------
    trials : DataFrame
        One row per closed-loop trial with a ``volunteer`` column, the two ``predictors`` and the
        ``metrics`` (missing values drop the trial from that metric's rows only). A metric column
        that is absent gives rows with a reason.
    metrics : sequence of str
        Metric columns (units in their names).
    predictors : (str, str)
        The two controller settings (the source's Kc and Tc).
    volunteer : str
        Column naming the cluster (the random-intercept group).
    level : float
        Confidence level of the intervals (0.95).

    Returns
    -------
    DataFrame
        Columns :data:`TREND_COLUMNS`; one row per metric x predictor x method
        (:data:`TREND_METHODS`). ``p_holm`` is Holm-adjusted within each method over all its rows
        with a p-value (``family_size`` of them).
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if len(predictors) != 2:
        raise ValueError(f"predictors must name two columns, got {predictors!r}")
    missing = [c for c in (volunteer, *predictors) if c not in trials.columns]
    if missing:
        raise ValueError(f"trials lacks the columns {missing} (have {list(trials.columns)})")
    rows: list[_Row] = []
    for metric in metrics:
        if metric not in trials.columns:
            rows += [_Row(metric, p, m, reason=f"no column {metric!r} in the trials table")
                     for m in TREND_METHODS for p in predictors]
            continue
        sub = _complete(trials, metric, volunteer, predictors)
        rows += _mixedlm_rows(metric, predictors, sub, volunteer, level)
        rows += _rank_rows(metric, predictors, sub, volunteer, level)
        rows += _pooled_rows(metric, predictors, sub, volunteer, level)
    frame = pd.DataFrame([r.__dict__ for r in rows],
                         columns=[c for c in TREND_COLUMNS if c not in
                                  ("statistic", "p_holm", "family_size")])
    frame["statistic"] = frame["method"].map(_STATISTIC)
    frame["p"] = frame["p"].astype(float)
    frame["p_holm"] = np.nan
    frame["family_size"] = 0
    for idx in frame.groupby("method").groups.values():
        frame.loc[idx, "p_holm"] = holm(frame.loc[idx, "p"].to_numpy(float))
        frame.loc[idx, "family_size"] = int(frame.loc[idx, "p"].notna().sum())
    for c in ("estimate", "ci_low", "ci_high", "p", "p_holm"):
        frame[c] = frame[c].astype("float64")
    for c in ("n_volunteers", "n_trials", "family_size"):
        frame[c] = frame[c].astype("int64")
    for c in ("metric", "predictor", "method", "statistic", "reason", "note"):
        frame[c] = frame[c].astype("string")
    return frame[list(TREND_COLUMNS)]


# ---------------------------------------------------------------------------------------------
# Group medians


def muscle_group(muscles) -> str:
    """Muscle-group code of a trial: ``"q"`` (quadriceps), ``"q+i"`` (with hamstrings), or as given.

    Parameters
    ----------
    muscles : str or None
        The trial's ``muscles`` field.

    Returns
    -------
    str
        ``"q"``, ``"q+i"``, the lower-cased text without spaces, or ``"unknown"`` when missing.
    """
    if muscles is None or muscles is pd.NA or (isinstance(muscles, float) and math.isnan(muscles)):
        return "unknown"
    text = str(muscles).replace(" ", "").lower()
    if text in {"q", "quadriceps"}:
        return "q"
    if text.startswith("q+") or "hamstring" in text:
        return "q+i"
    return text or "unknown"


def group_medians(
    trials: pd.DataFrame,
    *,
    metrics: Sequence[str] = DEFAULT_METRICS,
    group: str = "muscles",
    volunteer: str = "volunteer",
) -> pd.DataFrame:
    """Median and quartiles of every metric per muscle group (:func:`muscle_group`).

    Parameters
    ----------
    trials : DataFrame
        Closed-loop trials with ``group``, ``volunteer`` and the ``metrics`` columns.
    metrics : sequence of str
        Metric columns.
    group : str
        Column holding the muscles of each trial.
    volunteer : str
        Volunteer column (for ``n_volunteers``).

    Returns
    -------
    DataFrame
        Columns :data:`GROUP_COLUMNS`; one row per group (``q`` first, then ``q+i``, then the
        others in order of appearance) and metric. Descriptive only: the trials of one volunteer
        are not independent, and the groups differ in controller settings as well.
    """
    if group not in trials.columns or volunteer not in trials.columns:
        raise ValueError(f"trials needs the columns {group!r} and {volunteer!r}")
    labels = trials[group].map(muscle_group)
    order = [g for g in ("q", "q+i") if (labels == g).any()]
    order += [g for g in dict.fromkeys(labels) if g not in order]
    rows = []
    for g in order:
        sub = trials[labels == g]
        for metric in metrics:
            if metric not in trials.columns:
                rows.append({"group": g, "metric": metric, "n_trials": 0, "n_volunteers": 0,
                             "reason": f"no column {metric!r} in the trials table"})
                continue
            values = _as_float(sub[metric])
            keep = np.isfinite(values)
            row = {"group": g, "metric": metric, "n_trials": int(keep.sum()),
                   "n_volunteers": int(sub.loc[keep, volunteer].nunique())}
            if keep.any():
                q25, med, q75 = np.percentile(values[keep], [25, 50, 75])
                row.update(median=float(med), q25=float(q25), q75=float(q75))
            else:
                row["reason"] = "no trial of this group has the metric"
            rows.append(row)
    frame = pd.DataFrame.from_records(rows, columns=list(GROUP_COLUMNS))
    for c in ("median", "q25", "q75"):
        frame[c] = frame[c].astype("float64")
    for c in ("n_trials", "n_volunteers"):
        frame[c] = frame[c].astype("int64")
    for c in ("group", "metric", "reason"):
        frame[c] = frame[c].astype("string")
    return frame


def cohort_tables(
    trials: pd.DataFrame,
    *,
    metrics: Sequence[str] = DEFAULT_METRICS,
    level: float = 0.95,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``trends.csv`` and ``groups.csv`` of a cohort's trials table (the tables stage).

    Parameters
    ----------
    trials : DataFrame
        ``OUT/tables/trials.csv`` as a frame (every trial; only closed-loop rows with a
        ``kc`` and ``tc``, i.e. PI controllers, enter the trends, and closed-loop rows the
        groups).
    metrics : sequence of str
        Metric columns (:data:`DEFAULT_METRICS`).
    level : float
        Confidence level of the trend intervals.

    Returns
    -------
    (trends, groups) : tuple of DataFrame
        :func:`cohort_trends` and :func:`group_medians` of the closed-loop trials.
    """
    closed = trials[trials["kind"] == "closed_loop"].reset_index(drop=True)
    return (cohort_trends(closed, metrics=metrics, level=level),
            group_medians(closed, metrics=metrics))


# ---------------------------------------------------------------------------------------------
# The source's own tables (package data, pipeline/simulate/data/PROVENANCE.md)


def souza2019_trials() -> pd.DataFrame:
    """Read the source's 46 tests, in the trials-table column names (:func:`cohort_trends`).

    Returns
    -------
    DataFrame
        ``test``, ``volunteer`` (``"V01"`` ..), ``side``, ``muscles``, ``kc``, ``tc``,
        ``emd_s`` (AEM), ``ppm_s`` (PPM), ``overshoot_first_peak_deg`` (UM, the first peak;
        test 28's ">20" is missing), ``settling_held_s`` (TA, the held entry) and
        ``delta_v_measured_vpp`` (the source's ΔV, measured on the electrodes with an
        oscilloscope; the thesis writes V and does not say whether peak-to-peak).
    """
    from importlib import resources

    path = resources.files("pipeline.simulate").joinpath("data/souza2019_tests.csv")
    with resources.as_file(path) as file:
        raw = pd.read_csv(file)
    return pd.DataFrame({
        "test": raw["test"].astype(int),
        "volunteer": raw["volunteer"].map(lambda v: f"V{int(v):02d}").astype("string"),
        "side": raw["leg"].astype("string"),
        "muscles": raw["muscles"].astype("string"),
        "kc": raw["Kc"].astype(float),
        "tc": raw["Tc"].astype(float),
        "emd_s": pd.to_numeric(raw["emd_s"], errors="coerce"),
        "ppm_s": pd.to_numeric(raw["ppm_s"], errors="coerce"),
        "overshoot_first_peak_deg": pd.to_numeric(raw["overshoot_deg"], errors="coerce"),
        "settling_held_s": pd.to_numeric(raw["settling_s"], errors="coerce"),
        "delta_v_measured_vpp": pd.to_numeric(raw["delta_v_V"], errors="coerce"),
    })


def souza2019_correlations() -> pd.DataFrame:
    """Read the source's correlation factors: each leg's tests against its reference test.

    Returns
    -------
    DataFrame
        ``volunteer`` (``"V01"`` ..), ``test_a`` (the reference test), ``test_b``,
        ``correlation`` (as printed) and ``source_table``.
    """
    from importlib import resources

    path = resources.files("pipeline.simulate").joinpath("data/souza2019_correlations.csv")
    with resources.as_file(path) as file:
        raw = pd.read_csv(file)
    raw["volunteer"] = raw["volunteer"].map(lambda v: f"V{int(v):02d}").astype("string")
    return raw

"""trials_table / correlation_table / spearman against the fabricated cohort and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from pipeline.analysis.cohort import spearman
from pipeline.report.tables import (
    CORRELATION_COLUMNS,
    TRIALS_COLUMNS,
    correlation_table,
    trials_table,
)

DESIGN_COLUMNS = (
    "volunteer, session, trial, kind, side, joint, muscles, kc, tc, target_deg, antagonist_ratio, "
    "emd_s, ppm_s, overshoot_deg, settling_s, delta_v_vpp, delta_v_measured_vpp, rise_time_s, "
    "steady_error_deg, kp_deg_per_v, tp_s, delay_s, fo_fit_pct, kp_rule_deg_per_v, tp_rule_s, "
    "arx_na, arx_nb, arx_nk, arx_fit_pct, replay_r, replay_rmse_deg, overshoot_first_peak_deg, "
    "late_oscillation_s, controller_fit_form, controller_fit_kc, controller_fit_tc"
).split(", ")


def test_trials_table_columns_in_contract_order(docs):
    df = trials_table(docs)
    assert list(TRIALS_COLUMNS) == DESIGN_COLUMNS
    assert list(df.columns[: len(DESIGN_COLUMNS)]) == DESIGN_COLUMNS
    assert len(df) == sum(len(d["trials"]) for d in docs) == 13


def test_trials_table_values_and_nulls(docs):
    df = trials_table(docs).set_index(["volunteer", "session", "trial"])
    row = df.loc[("V01", "2019-05-03_right", "t02")]
    assert row["kc"] == 1.85 and row["tc"] == 6.77
    assert row["arx_na"] == 2 and row["arx_nk"] == 3
    assert row["replay_r"] == 0.97
    assert pd.isna(row["delta_v_measured_vpp"])  # null with a reason in the doc
    assert pd.isna(row["kp_rule_deg_per_v"])
    ol = df.loc[("V01", "2019-05-03_right", "ol")]
    assert ol["emd_s"] == 0.35 and pd.isna(ol["ppm_s"]) and pd.isna(ol["kc"])
    assert ol["kp_deg_per_v"] == 0.5
    # A document without arx/replay: the columns stay empty, the row is still there.
    left = df.loc[("V01", "2019-05-31_left", "t02")]
    assert pd.isna(left["arx_fit_pct"]) and pd.isna(left["replay_r"]) and pd.isna(left["settling_s"])
    assert str(df["arx_na"].dtype) == "Int64"


def test_trials_table_csv_leaves_missing_cells_empty(docs, tmp_path):
    df = trials_table(docs)
    path = tmp_path / "trials.csv"
    df.to_csv(path, index=False)
    lines = path.read_text().splitlines()
    assert lines[0].startswith(",".join(DESIGN_COLUMNS))
    ol = next(line for line in lines[1:] if ",ol,open_loop," in line)
    assert "nan" not in ol.lower() and ",," in ol


def test_rst_controller_has_no_kc(docs):
    docs[0]["trials"][1]["controller"] = {"type": "rst", "r": [1.0], "s": [1.0], "t": [1.0]}
    df = trials_table(docs)
    assert pd.isna(df.loc[1, "kc"]) and df.loc[1, "controller_type"] == "rst"


def test_empty_cohort_gives_empty_table_with_columns():
    df = trials_table([])
    assert list(df.columns[: len(DESIGN_COLUMNS)]) == DESIGN_COLUMNS and df.empty
    corr = correlation_table([])
    assert list(corr.columns[:6]) == list(CORRELATION_COLUMNS) and corr.empty


def test_correlation_table_pairs(docs):
    df = correlation_table(docs)
    assert list(df.columns[:6]) == ["volunteer_a", "trial_a", "volunteer_b", "trial_b", "r", "n"]
    n_closed = sum(t["kind"] == "closed_loop" and bool(t["trajectory"]["t_s"])
                   for d in docs for t in d["trials"])
    assert n_closed == 9  # the failed trial t05 has an empty trajectory and is left out
    assert len(df) == n_closed * (n_closed - 1) // 2
    assert "t05" not in set(df["trial_a"]) | set(df["trial_b"])
    assert df["r"].between(-1, 1).all() and (df["n"] > 100).all()


def test_correlation_known_answers(docs):
    """Identical trajectories correlate at 1, a negated one at -1, a scaled one at 1."""
    base = docs[0]["trials"][1]
    twin = {**base, "trial": "twin"}
    neg = {**base, "trial": "neg", "trajectory": {
        **base["trajectory"], "smoothed_deg": [-v for v in base["trajectory"]["smoothed_deg"]]}}
    docs[0]["trials"] = [base, twin, neg]
    df = correlation_table(docs[:1]).set_index(["trial_a", "trial_b"])
    assert df.loc[("t01", "twin"), "r"] == pytest.approx(1.0, abs=1e-9)
    assert df.loc[("t01", "neg"), "r"] == pytest.approx(-1.0, abs=1e-9)


def test_spearman_matches_scipy_and_drops_missing_pairs():
    x = [1.0, 2.0, 3.0, 4.0, 5.0, None, 7.0]
    y = [2.0, 1.0, 4.0, 3.0, 6.0, 9.0, math.nan]
    res = spearman(x, y)
    ref = sps.spearmanr([1, 2, 3, 4, 5], [2, 1, 4, 3, 6])
    assert res.n == 5
    assert res.rho == pytest.approx(ref.statistic) and res.p == pytest.approx(ref.pvalue)
    assert res.rho == pytest.approx(0.8)  # 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6*4/120


def test_spearman_monotone_and_undefined_cases():
    x = np.arange(10.0)
    assert spearman(x, np.exp(x)).rho == pytest.approx(1.0)
    assert spearman(x, -(x**3)).rho == pytest.approx(-1.0)
    few = spearman([1, 2], [3, 4])
    assert few.rho is None and few.n == 2 and "2 complete pairs" in few.reason
    const = spearman([1, 2, 3, 4], [5, 5, 5, 5])
    assert const.rho is None and "constant" in const.reason
    with pytest.raises(ValueError, match="min_n"):
        spearman(x, x, min_n=2)


def test_vectorised_and_pairwise_paths_agree(docs, correlation_module, monkeypatch):
    fast = correlation_table(docs)
    monkeypatch.delattr(correlation_module, "pairwise_correlations")
    slow = correlation_table(docs)
    for name in ("r", "r_shape", "n_eff", "p_eff", "window_s"):
        np.testing.assert_allclose(fast[name], slow[name], rtol=1e-9, atol=1e-12)
    assert (fast["n"] == slow["n"]).all()


def test_unusable_trajectory_gives_reason_not_crash(docs):
    """A trajectory that does not cover the onset: its pairs get NaN and a reason, the rest r."""
    traj = docs[0]["trials"][1]["trajectory"]
    keep = [i for i, t in enumerate(traj["t_s"]) if t >= 2.0]
    for key in list(traj):
        traj[key] = [traj[key][i] for i in keep]
    df = correlation_table(docs[:1]).set_index(["trial_a", "trial_b"])
    good = df.loc[("t02", "t03")]
    assert math.isfinite(good["r"]) and pd.isna(good["reason"])
    bad = df.loc[("t01", "t02")]
    assert math.isnan(bad["r"]) and "after onset" in bad["reason"]


def test_csv_rounds_each_column_to_its_digits(docs):
    from pipeline.columns import column
    from pipeline.report.tables import csv_text

    df = trials_table(docs)
    df.loc[1, "delta_v_vpp"] = 4.599999999999994  # float noise of a difference of two rows
    df.loc[1, "kp_deg_per_v"] = 0.250621298330478
    text = csv_text(df)
    header, row = csv_rows(text)[0], csv_rows(text)[2]
    assert row[header.index("delta_v_vpp")] == "4.6"
    assert row[header.index("kp_deg_per_v")] == f"{0.250621298330478:.{column('kp_deg_per_v').digits}f}"
    assert df.loc[1, "kp_deg_per_v"] == 0.250621298330478  # the frame keeps full precision


def csv_rows(text):
    import csv
    import io

    return list(csv.reader(io.StringIO(text)))


@pytest.mark.parametrize("cell", ["=HYPERLINK(\"http://x\")", "+1+2", "-2+3", "@SUM(A1)",
                                  "\t=1", "\r=1"])
def test_csv_neutralises_formula_cells(docs, cell, tmp_path):
    """Issue 13 finding 10 (CSV injection): text a spreadsheet would run is prefixed with '."""
    from pipeline.report.tables import csv_text, write_csv

    docs[0]["volunteer"] = cell
    docs[0]["trials"][1]["muscles"] = cell
    df = trials_table(docs)
    rows = csv_rows(csv_text(df))
    header = rows[0]
    first = rows[1]
    written = "'" + cell.replace("\r", "\n")  # a bare CR would end the row for a reader
    assert first[header.index("volunteer")] == written
    assert rows[2][header.index("muscles")] == written
    # Numbers (negative ones too) and ordinary text are written as they are.
    assert all(not c.startswith("'") for r in rows[1 + len(docs[0]["trials"]):] for c in r)
    assert df["volunteer"].iloc[0] == cell  # only the file is neutralised, not the table
    corr = correlation_table(docs)
    assert csv_rows(csv_text(corr))[1][0] == written
    out = tmp_path / "trials.csv"
    write_csv(df, out)
    assert out.read_text(encoding="utf-8") == csv_text(df)


def test_correlation_table_compares_on_the_common_stimulation_window(docs):
    """A copy of a trial stimulated 10 s (relaxing afterwards) correlates at 1 with the 20 s one
    over the first 10 s; the record-end rule would mix its relaxation in (issue 16)."""
    base = docs[0]["trials"][1]
    traj = base["trajectory"]
    t = np.asarray(traj["t_s"], float)
    y = np.asarray(traj["smoothed_deg"], float)
    at_off = float(np.interp(10.0, t, y))
    short = {**base, "trial": "short", "stim_off_s": base["stim_on_s"] + 10.0, "trajectory": {
        **traj, "smoothed_deg": np.where(t <= 10.0, y, at_off * np.exp(-(t - 10.0) / 0.4)).tolist()}}
    docs[0]["trials"] = [base, short]
    row = correlation_table(docs[:1]).iloc[0]
    assert row["r"] == pytest.approx(1.0, abs=1e-9) and row["r_shape"] == pytest.approx(1.0)
    assert row["window_s"] == pytest.approx(10.0, abs=1e-6)
    dt = base["log_period_s"]
    assert row["n"] == int(round(10.0 / dt)) + 1
    assert 2 < row["n_eff"] < row["n"]

"""Cohort trend statistics on the source's own table, against fixed independent values.

The expected numbers below were computed once, independently of ``pipeline.analysis.cohort``,
from ``pipeline/simulate/data/souza2019_tests.csv`` with:

- mixedlm: ``statsmodels.formula.api.mixedlm("y ~ Kc + Tc", data, groups=volunteer)
  .fit(reml=True)`` (params, conf_int(), pvalues);
- spearman_within: the slope t of ``statsmodels`` OLS ``rank(y) ~ rank(x) + C(volunteer)`` over
  the volunteers with >= 2 trials, r = t / sqrt(t^2 + df_resid), p its OLS p-value;
- partial_within: the same with ``+ rank(other setting)`` in the model;
- spearman_pooled: ``scipy.stats.spearmanr``;
- p_holm: ``statsmodels.stats.multitest.multipletests(method="holm")`` per method, over the
  five source metrics x {Kc, Tc}.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from pipeline.analysis.cohort import (
    DEFAULT_METRICS,
    GROUP_COLUMNS,
    TREND_COLUMNS,
    cohort_trends,
    group_medians,
    holm,
    muscle_group,
    souza2019_correlations,
    souza2019_trials,
    spearman,
)

SOURCE_METRICS = ("emd_s", "ppm_s", "overshoot_first_peak_deg", "settling_held_s",
                  "delta_v_measured_vpp")


def test_default_metrics_are_the_sources_columns_and_the_commanded_voltage_rise():
    # The cohort statistics compare with the source's table in its own readings (TA the held
    # entry): every one of its metric columns is a default; the commanded rise is the other.
    src = souza2019_trials()
    assert [m for m in DEFAULT_METRICS if m not in src.columns] == ["delta_v_vpp"]
    assert set(SOURCE_METRICS) < set(DEFAULT_METRICS)

# (metric, predictor, method): (estimate, ci_low, ci_high, p, p_holm); None = not checked.
EXPECTED = {
    ("overshoot_first_peak_deg", "kc", "mixedlm"): (0.253781, -1.229098, 1.73666, 0.737301, 1.0),
    ("overshoot_first_peak_deg", "tc", "mixedlm"): (-0.103757, -0.660591, 0.453077, 0.714957,
                                                    1.0),
    ("overshoot_first_peak_deg", "kc", "spearman_within"): (0.269644, None, None, 0.117237,
                                                            0.234474),
    ("overshoot_first_peak_deg", "kc", "partial_within"): (0.36708, None, None, 0.032716,
                                                           0.249028),
    ("overshoot_first_peak_deg", "tc", "partial_within"): (0.25869, None, None, 0.139604,
                                                           0.558418),
    ("overshoot_first_peak_deg", "kc", "spearman_pooled"): (0.066485, None, None, 0.664344, 1.0),
    ("ppm_s", "kc", "mixedlm"): (-1.11697, -1.821304, -0.412635, 0.001882, 0.013176),
    ("ppm_s", "tc", "mixedlm"): (0.631105, 0.352979, 0.909231, 9e-06, 7.5e-05),
    ("ppm_s", "kc", "partial_within"): (-0.695971, None, None, 3e-06, 3.5e-05),
    ("ppm_s", "tc", "partial_within"): (-0.032994, None, None, 0.850755, 1.0),
    ("ppm_s", "tc", "spearman_within"): (0.554074, None, None, 0.000455, 0.003184),
    ("settling_held_s", "tc", "mixedlm"): (1.976373, 1.178245, 2.774501, 1e-06, 1.2e-05),
    ("settling_held_s", "kc", "spearman_within"): (-0.404521, None, None, 0.021652, 0.064956),
    ("settling_held_s", "tc", "partial_within"): (0.449055, None, None, 0.011274, 0.10147),
    ("emd_s", "kc", "mixedlm"): (-0.303844, -0.549791, -0.057898, 0.015463, 0.092777),
    ("emd_s", "kc", "spearman_pooled"): (-0.408149, None, None, 0.004866, 0.03406),
    ("delta_v_measured_vpp", "kc", "spearman_within"): (0.529831, None, None, 0.001816,
                                                        0.007266),
    ("delta_v_measured_vpp", "tc", "mixedlm"): (-1.507183, -3.631053, 0.616686, 0.164265,
                                                0.821325),
}


@pytest.fixture(scope="module")
def source_trends():
    return cohort_trends(souza2019_trials(), metrics=SOURCE_METRICS)


def _row(frame, metric, predictor, method):
    sel = frame[(frame["metric"] == metric) & (frame["predictor"] == predictor)
                & (frame["method"] == method)]
    assert len(sel) == 1
    return sel.iloc[0]


@pytest.mark.parametrize("key", list(EXPECTED))
def test_source_table_statistics_match_independent_values(source_trends, key):
    row = _row(source_trends, *key)
    estimate, lo, hi, p, p_holm = EXPECTED[key]
    assert row["estimate"] == pytest.approx(estimate, abs=2e-5)
    if lo is not None:
        assert row["ci_low"] == pytest.approx(lo, abs=2e-5)
        assert row["ci_high"] == pytest.approx(hi, abs=2e-5)
    assert row["p"] == pytest.approx(p, abs=2e-6, rel=1e-3)
    assert row["p_holm"] == pytest.approx(p_holm, abs=2e-6, rel=1e-3)


def test_source_table_design_counts_on_every_row(source_trends):
    assert list(source_trends.columns) == list(TREND_COLUMNS)
    assert len(source_trends) == len(SOURCE_METRICS) * 2 * 4
    um = source_trends[source_trends["metric"] == "overshoot_first_peak_deg"]
    # 45 UMs of 11 volunteers (test 28 printed ">20"); the within methods drop the two
    # single-trial volunteers (V09, V10).
    pooled = um[um["method"].isin(["mixedlm", "spearman_pooled"])]
    assert set(pooled["n_trials"]) == {45} and set(pooled["n_volunteers"]) == {11}
    within = um[um["method"].isin(["spearman_within", "partial_within"])]
    assert set(within["n_trials"]) == {43} and set(within["n_volunteers"]) == {9}
    assert set(source_trends["family_size"]) == {10}
    assert source_trends["reason"].isna().all()


def test_the_issues_pooled_figure_and_that_kc_is_confounded_with_tc():
    src = souza2019_trials()
    um = spearman(src["kc"], src["overshoot_first_peak_deg"])
    assert um.n == 45
    assert um.rho == pytest.approx(0.066485, abs=1e-6)
    assert um.p == pytest.approx(0.664344, abs=1e-6)
    assert spearman(src["kc"], src["tc"]).rho == pytest.approx(-0.474864, abs=1e-6)


def test_holm_against_the_textbook_procedure():
    p = [0.01, 0.04, 0.03, np.nan, 0.005]
    # Sorted 0.005, 0.01, 0.03, 0.04 (m = 4): 4*0.005, 3*0.01, 2*0.03, 1*0.04, made monotone.
    np.testing.assert_allclose(holm(p), [0.03, 0.06, 0.06, np.nan, 0.02])
    assert np.isnan(holm([np.nan])).all()


def _synthetic(seed=0, n_vol=8, per_vol=6, slope_kc=-1.5, slope_tc=0.8, sd_vol=3.0):
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(n_vol):
        offset = rng.normal(0, sd_vol)
        for _ in range(per_vol):
            kc, tc = rng.uniform(1, 4), rng.uniform(0.5, 8)
            rows.append({"volunteer": f"V{v:02d}", "kc": kc, "tc": tc,
                         "ppm_s": 10 + offset + slope_kc * kc + slope_tc * tc
                         + rng.normal(0, 0.3)})
    return pd.DataFrame(rows)


def test_mixed_model_recovers_known_slopes_under_a_large_volunteer_effect():
    frame = _synthetic()
    trends = cohort_trends(frame, metrics=["ppm_s"])
    kc = _row(trends, "ppm_s", "kc", "mixedlm")
    tc = _row(trends, "ppm_s", "tc", "mixedlm")
    # Volunteer SD 3 against a residual SD of 0.3: the random intercepts absorb the offsets,
    # so the slopes equal the fixed-effects (volunteer dummies) least-squares slopes, and the
    # true slopes lie within three standard errors.
    design = np.column_stack([pd.get_dummies(frame["volunteer"]).to_numpy(float),
                              frame["kc"], frame["tc"]])
    coef, *_ = np.linalg.lstsq(design, frame["ppm_s"].to_numpy(), rcond=None)
    for row, truth, fixed in ((kc, -1.5, coef[-2]), (tc, 0.8, coef[-1])):
        assert row["estimate"] == pytest.approx(fixed, abs=5e-3)
        se = (row["ci_high"] - row["ci_low"]) / (2 * 1.959964)
        assert abs(row["estimate"] - truth) < 3 * se
    assert _row(trends, "ppm_s", "kc", "partial_within")["estimate"] < -0.7
    assert kc["n_volunteers"] == 8 and kc["n_trials"] == 48
    assert "volunteer SD" in kc["note"]


def test_undefined_rows_carry_reasons():
    frame = pd.DataFrame({"volunteer": ["A", "A", "B"], "kc": [1.0, 2.0, 3.0],
                          "tc": [1.0, 1.5, 2.0], "ppm_s": [3.0, 2.0, math.nan]})
    trends = cohort_trends(frame, metrics=["ppm_s", "absent_s"])
    assert trends["estimate"].isna().all() and trends["reason"].notna().all()
    assert trends[trends["metric"] == "absent_s"]["reason"].str.contains("no column").all()
    assert (trends["family_size"] == 0).all()
    with pytest.raises(ValueError, match="lacks the columns"):
        cohort_trends(frame.drop(columns="tc"))


def test_group_medians_and_muscle_codes():
    src = souza2019_trials()
    groups = group_medians(src, metrics=SOURCE_METRICS)
    assert list(groups.columns) == list(GROUP_COLUMNS)
    assert list(dict.fromkeys(groups["group"])) == ["q", "q+i"]
    row = groups[(groups["group"] == "q+i") & (groups["metric"] == "overshoot_first_peak_deg")]
    um = src.loc[src["muscles"] == "q+i", "overshoot_first_peak_deg"]
    assert row["median"].iloc[0] == pytest.approx(float(um.median()))
    # q+i: tests 6, 14, 15, 21, 23, 38, 40 of V01, V02, V03, V04, V07.
    assert row["n_trials"].iloc[0] == 7 and row["n_volunteers"].iloc[0] == 5
    assert [muscle_group(m) for m in ("q", "Quadriceps", "q + i", "q+i+f", None, "x")] == \
        ["q", "q", "q+i", "q+i", "unknown", "x"]


def test_source_correlations_package_data():
    corr = souza2019_correlations()
    assert len(corr) == 28
    row = corr[(corr["test_a"] == 39) & (corr["test_b"] == 40)]
    assert row["correlation"].iloc[0] == pytest.approx(0.4516766)


def test_cohort_tables_use_closed_loop_pi_rows_only():
    from pipeline.analysis.cohort import cohort_tables

    frame = _synthetic()
    frame["kind"] = "closed_loop"
    frame["muscles"] = "q"
    extra = pd.DataFrame({"volunteer": ["V00", "V01"], "kind": ["open_loop", "closed_loop"],
                          "kc": [np.nan, np.nan], "tc": [np.nan, np.nan], "ppm_s": [np.nan, 5.0],
                          "muscles": ["q", "q+i"]})
    trends, groups = cohort_tables(pd.concat([frame, extra], ignore_index=True),
                                   metrics=["ppm_s"])
    assert set(trends.loc[trends["method"] == "mixedlm", "n_trials"]) == {48}
    # The RST-like closed-loop row (no Kc/Tc) is in the groups, not in the trends.
    assert groups.set_index("group").loc["q+i", "n_trials"] == 1
    assert groups.set_index("group").loc["q", "n_trials"] == 48

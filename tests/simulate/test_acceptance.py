"""Issue 17's acceptance measure (pipeline.simulate.acceptance) against known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import spearmanr

from pipeline.simulate.acceptance import (
    CORRELATION_TARGET,
    MEDIAN_TARGET,
    SOURCE_COLUMNS,
    SPEARMAN_TARGET,
    Criterion,
    TwinAcceptance,
    correlation_criterion,
    metric_agreement,
    metric_criteria,
    twin_metrics,
)
from pipeline.simulate.calibrate import _read_csv


def _source():
    return {int(r["test"]): r for r in _read_csv("souza2019_tests.csv")}


def _twin_equal_to(source):
    """A twin whose every metric is the source's own value (None where the source has none).

    Its final-entry settling is its held one (a twin that never leaves the band again).
    """
    twin = {i: {m: (None if r[c] == "" else float(r[c])) for m, c in SOURCE_COLUMNS.items()}
            for i, r in source.items()}
    for m in twin.values():
        m["settling_s"] = m["settling_first_entry_s"] = m["settling_held_s"]
    return twin


def test_agreement_is_scipy_spearman_and_the_median_ratio():
    rng = np.random.default_rng(3)
    src = rng.lognormal(1.0, 0.5, 40)
    twin = 0.8 * src * rng.lognormal(0.0, 0.4, 40)
    twin[[2, 7]] = np.nan  # undefined on the twin: left out of the pairs
    a = metric_agreement(twin, src, resamples=400)
    ok = np.isfinite(twin)
    assert a["n"] == 38
    assert a["rho"] == pytest.approx(spearmanr(twin[ok], src[ok])[0], abs=1e-12)
    assert a["median_rel"] == pytest.approx(np.median(twin[ok]) / np.median(src[ok]) - 1, abs=1e-12)
    for key in ("rho", "median_rel"):
        lo, hi = a[f"{key}_ci"]
        assert lo < a[key] < hi
    # more resamples, same seed: an interval that is a property of the data, not of the draw
    b = metric_agreement(twin, src, resamples=4000)
    assert b["rho_ci"] == pytest.approx(a["rho_ci"], abs=0.05)


def test_agreement_of_identical_and_of_reversed_values():
    x = np.arange(1.0, 21.0)
    same = metric_agreement(x, x, resamples=200)
    assert same["rho"] == pytest.approx(1.0) and same["median_rel"] == 0.0
    assert same["rho_ci"] == pytest.approx((1.0, 1.0))
    rev = metric_agreement(x[::-1], x, resamples=200)
    assert rev["rho"] == pytest.approx(-1.0) and rev["median_rel"] == pytest.approx(0.0)


def test_agreement_refuses_what_it_cannot_measure():
    with pytest.raises(ValueError, match="differ in length"):
        metric_agreement([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="at least 3 pairs"):
        metric_agreement([1.0, np.nan, 3.0, 4.0], [1.0, 2.0, np.nan, 4.0])


def test_a_twin_equal_to_the_source_meets_every_trial_criterion():
    src = _source()
    crits = metric_criteria(src, _twin_equal_to(src), resamples=50)
    assert len(crits) == 2 * len(SOURCE_COLUMNS) + 2 and all(c.met for c in crits)
    for c in crits:
        if c.name == "spearman":
            assert c.value == pytest.approx(1.0) and c.target == SPEARMAN_TARGET[c.metric]
        elif c.name == "median":
            assert c.value == 0.0 and c.target == MEDIAN_TARGET
        else:
            assert c.value == 0 and c.tests == ()
    # the counts' denominators: all 46 source tests reached the target, 42 give a voltage rise
    by = {c.name: c for c in crits if not c.metric}
    assert by["missed"].n == 46 and by["falling"].n == 42


def test_missed_targets_and_falling_voltage_are_named():
    src = _source()
    twin = _twin_equal_to(src)
    twin[8]["ppm_s"] = None            # never reached (its voltage rise is then undefined too)
    twin[8]["delta_v_measured_vpp"] = None
    twin[12]["delta_v_measured_vpp"] = -22.0  # reached, voltage fell
    twin[13]["delta_v_measured_vpp"] = 0.0    # no rise is not a rise
    twin[28]["delta_v_measured_vpp"] = -50.0  # the source gives no voltage rise: not counted
    crits = {(c.name, c.metric): c for c in metric_criteria(src, twin, resamples=50)}
    assert crits[("missed", "")].tests == (8,) and not crits[("missed", "")].met
    assert crits[("falling", "")].tests == (8, 12, 13) and crits[("falling", "")].value == 3
    assert crits[("spearman", "ppm_s")].n == 45


def test_metric_criteria_refuses_a_twin_of_other_tests():
    src = _source()
    twin = _twin_equal_to(src)
    del twin[46]
    with pytest.raises(ValueError, match="not the source's"):
        metric_criteria(src, twin)


def test_correlation_criterion_is_the_median_difference():
    diffs = np.array([0.01, 0.02, 0.04, 0.06, 0.30])
    c = correlation_criterion(diffs, resamples=300)
    assert c.value == pytest.approx(0.04) and c.met and c.target == CORRELATION_TARGET
    assert c.ci[0] <= 0.04 <= c.ci[1] and c.n == 5
    with pytest.raises(ValueError, match="undefined on the twin"):
        correlation_criterion([0.01, math.nan])


def test_twin_metrics_names_what_a_folder_lacks(tmp_path):
    with pytest.raises(ValueError, match=r"source tests \[1, 2, .*fes simulate --cohort souza2019"):
        twin_metrics(tmp_path)
    folder = tmp_path / "V01" / "s"
    folder.mkdir(parents=True)
    trials = [{"kind": "closed_loop", "source_test": i,
               "metrics": {m: 1.0 for m in SOURCE_COLUMNS if m != "delta_v_measured_vpp"},
               "measured": {"delta_v_vpp": 2.5}} for i in range(1, 46)]
    (folder / "truth.json").write_text(json.dumps({"trials": trials}), encoding="utf-8")
    with pytest.raises(ValueError, match=r"source tests \[46\]"):
        twin_metrics(tmp_path)
    trials.append({**trials[0], "source_test": 46})
    (folder / "truth.json").write_text(json.dumps({"trials": trials}), encoding="utf-8")
    sim = twin_metrics(tmp_path)
    assert sim[46]["delta_v_measured_vpp"] == 2.5 and sim[1]["emd_s"] == 1.0
    # a cohort written before the held-entry settling existed is named, not a KeyError later
    old = {m: v for m, v in trials[3]["metrics"].items() if m != "settling_held_s"}
    trials[3] = {**trials[3], "metrics": old}
    (folder / "truth.json").write_text(json.dumps({"trials": trials}), encoding="utf-8")
    with pytest.raises(ValueError, match=r"truth.json: source test 4 has no settling_held_s in "
                                         r"its metrics \(written before"):
        twin_metrics(tmp_path)


def test_sensitivities_refuse_unknown_readings(tmp_path):
    from pipeline.simulate.acceptance import delta_v_reading_sensitivity

    with pytest.raises(ValueError, match="unknown voltage-rise readings.*first_passage"):
        delta_v_reading_sensitivity(tmp_path, ["at_peak"])


def test_result_table_and_dict():
    crits = (Criterion("spearman", "emd_s", 0.73, 0.7, True, (0.55, 0.83), 46),
             Criterion("median", "emd_s", -0.301, 0.2, False, (-0.45, -0.14), 46),
             Criterion("missed", "", 2, 0, False, n=46, tests=(8, 11)),
             Criterion("generation", "", 12.0, 60.0, True))
    res = TwinAcceptance(crits, seed=0, law="isa", generation_s=12.0)
    assert res.n_met == 2
    assert res.criterion("missed").tests == (8, 11)
    with pytest.raises(KeyError):
        res.criterion("spearman", "ppm_s")
    table = res.to_markdown().splitlines()
    assert table[0].startswith("| criterion |") and "95% interval" in table[0]
    assert table[3] == "| median | emd_s | -30.1% | -45.0% .. -14.0% | 46 | within 20% | no |"
    assert table[4] == "| missed | - | 2 (8, 11) | - | 46 | <= 0 | no |"
    assert table[5] == "| generation | - | 12.0 s | - | - | < 60 s | yes |"
    d = json.loads(json.dumps(res.to_dict()))
    assert d["n_met"] == 2 and d["criteria"][2]["tests"] == [8, 11] and d["law"] == "isa"


def test_candidate_twin_is_read_as_the_package_reads_its_own(tmp_path, capsys):
    from importlib import resources

    from pipeline.simulate.acceptance import _candidate_legs, main
    from pipeline.simulate.twin import TWIN_DATA, twin_default_law, twin_legs, twin_ramp_s

    shipped = tmp_path / "twin.json"
    shipped.write_text(resources.files("pipeline.simulate").joinpath(TWIN_DATA)
                       .read_text(encoding="utf-8"), encoding="utf-8")
    law, legs, ramp = _candidate_legs(shipped, None)
    assert law == twin_default_law() and legs == twin_legs(law) and ramp == twin_ramp_s()
    assert _candidate_legs(shipped, "pi")[1] == twin_legs("pi")
    one_law = tmp_path / "one.json"
    one_law.write_text(json.dumps({"selected_law": "isa", "laws": {"isa": {"legs": {}}}}))
    assert main(["--twin", str(one_law), "--law", "pi"]) == 2
    assert "no legs for law 'pi'" in capsys.readouterr().err
    assert main(["--twin", str(tmp_path / "absent.json")]) == 2
    with pytest.raises(SystemExit):
        main(["--twin", str(shipped), "--root", str(tmp_path)])


def test_seed_agreement_is_scipy_spearman_between_every_two_seeds():
    from pipeline.simulate.acceptance import seed_agreement

    rng = np.random.default_rng(3)
    base = _twin_equal_to(_source())
    tests = sorted(base)
    noisy = {s: {t: {m: (None if v is None else v + rng.normal(0, 0.3))
                     for m, v in base[t].items()} for t in tests} for s in (0, 1, 2)}
    noisy[2][tests[0]]["emd_s"] = None  # undefined in one seed: that pair skips the trial
    rows = {r["metric"]: r for r in seed_agreement(noisy)}
    assert set(rows) == {*SOURCE_COLUMNS, "settling_s"} and all(r["pairs"] == 3
                                                                for r in rows.values())

    def pair(a, b, m):
        x = np.array([noisy[a][t][m] for t in tests], float)
        y = np.array([noisy[b][t][m] for t in tests], float)
        ok = np.isfinite(x) & np.isfinite(y)
        return spearmanr(x[ok], y[ok])[0], np.abs(x[ok] - y[ok])

    for m, r in rows.items():
        got = [pair(a, b, m) for a, b in ((0, 1), (0, 2), (1, 2))]
        assert r["rho_min"] == pytest.approx(min(g[0] for g in got), abs=1e-12)
        assert r["rho_max"] == pytest.approx(max(g[0] for g in got), abs=1e-12)
        assert r["median_abs_diff"] == pytest.approx(np.median(np.concatenate([g[1] for g in got])))
    same = seed_agreement({0: base, 1: base})
    assert all(r["rho_min"] == pytest.approx(1.0) and r["median_abs_diff"] == 0 for r in same)
    with pytest.raises(ValueError, match="at least 2 seeds"):
        seed_agreement({0: base})


def test_settling_readings_score_each_against_the_sources_ta():
    from pipeline.simulate.acceptance import SETTLING_READINGS, settling_reading_sensitivity

    src = _source()
    twin = _twin_equal_to(src)
    ta = {i: float(r["settling_s"]) for i, r in src.items() if r["settling_s"] != ""}
    late = sorted(ta)[:5]
    for i in late:  # a late exit: no final entry; the first entry 1 s before the held one
        twin[i]["settling_s"] = None
    for i in ta:
        twin[i]["settling_first_entry_s"] = max(ta[i] - 1.0, 0.0)
    rows = {r["reading"]: r for r in settling_reading_sensitivity(twin, resamples=50)}
    assert list(rows) == list(SETTLING_READINGS)
    held, final = rows["settling_held_s"], rows["settling_s"]
    assert held["rho"] == pytest.approx(1.0) and held["median_rel"] == 0 and held["unsettled"] == []
    assert held["n"] == len(ta) == 42
    assert final["unsettled"] == late and final["n"] == len(ta) - len(late)
    first = rows["settling_first_entry_s"]
    vals = np.array(sorted(ta.values()))
    assert first["median_twin_s"] == pytest.approx(np.median(np.maximum(vals - 1.0, 0.0)))
    # only the readings asked for, in their order
    (one,) = settling_reading_sensitivity(twin, ["settling_s"], resamples=50)
    assert one["reading"] == "settling_s" and one["n"] == final["n"]
    assert one["unsettled"] == late and one["rho"] == pytest.approx(final["rho"])
    with pytest.raises(ValueError, match="unknown settling readings"):
        settling_reading_sensitivity(twin, ["settling_last_s"])


def _main_on_the_source(monkeypatch, tmp_path, capsys, option: str) -> tuple[str, dict]:
    """Run acceptance.main --root with ``option`` on a twin equal to the source (the criteria
    stubbed); return what it printed and the first result it wrote."""
    from pipeline.simulate import acceptance

    monkeypatch.setattr(acceptance, "twin_metrics", lambda _root: _twin_equal_to(_source()))
    monkeypatch.setattr(acceptance, "twin_acceptance", lambda *_a, **_k: TwinAcceptance(()))
    out = tmp_path / "out.json"
    assert acceptance.main(["--root", str(tmp_path), option, "--resamples", "50",
                            "--json", str(out)]) == 0
    return capsys.readouterr().out, json.loads(out.read_text())[0]


def test_settling_readings_table_is_printed_and_written(monkeypatch, tmp_path, capsys):
    printed, doc = _main_on_the_source(monkeypatch, tmp_path, capsys, "--settling-readings")
    assert "Settling under each reading of the source's TA" in printed
    assert "| settling_held_s | " in printed
    rows = doc["settling_reading_sensitivity"]
    assert [r["reading"] for r in rows] == ["settling_held_s", "settling_s",
                                            "settling_first_entry_s"]
    assert all(r["n"] == 42 and r["rho"] == pytest.approx(1.0) for r in rows)


def test_voltage_rise_settled_reading_starts_at_the_held_entry(monkeypatch, tmp_path):
    # Every source test with a command rising 2 Vpp/s (skin scale 1.5) on 0.05 s rows, stimulated
    # from 1 s to 31.01 s (last row 31 s), first passage 3.02 s; the twin's held entry at 5.02-11.02
    # s, its final entry later or none (a late exit): the settled reading is V(31 s) minus V on
    # the row held at the held entry (0.02 s before it).
    from types import SimpleNamespace

    from pipeline.simulate import acceptance

    t = np.arange(0, 40, 0.05)
    log = SimpleNamespace(t_s=t, command_vpp=100.0 + 2.0 * t)
    src = _source()
    held = {i: 5.02 + i % 7 for i in src}
    logs = {i: (log, {"scope": {"skin_scale_quadriceps": 1.5}, "stim_on_s": 1.0,
                      "stim_off_s": 31.01,
                      "metrics": {"ppm_s": 3.02, "settling_held_s": held[i],
                                  "settling_s": None if i % 3 == 0 else held[i] + 10.0}})
            for i in src}
    monkeypatch.setattr(acceptance, "_closed_loop_logs", lambda _root: logs)
    rows = {r["reading"]: r for r in acceptance.delta_v_reading_sensitivity(
        tmp_path, ["first_passage", "settled"], resamples=50)}
    rise = {i: 1.5 * 2.0 * (31.0 - (1.0 + held[i] - 0.02)) for i in src}
    dv = {i: float(r["delta_v_V"]) for i, r in src.items() if r["delta_v_V"] != ""}
    settled = rows["settled"]
    assert settled["n"] == len(dv)
    assert settled["median_twin_v"] == pytest.approx(np.median([rise[i] for i in dv]))
    assert rows["first_passage"]["median_twin_v"] == pytest.approx(1.5 * 2.0 * (31.0 - 4.0))


def test_retest_needs_two_written_seeds():
    from pipeline.simulate.acceptance import main

    for argv in (["--retest", "--seeds", "0"], ["--retest", "--seeds", "3", "3"],
                 ["--retest", "--root", "."]):
        with pytest.raises(SystemExit):
            main(argv)


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")
def test_seed_agreement_shows_an_undefined_pair_whatever_its_order():
    """A metric constant in one seed has no rho with it: rho_min and rho_max are NaN, not the
    other pairs' (Python's min would return the first pair's rho when the NaN comes later)."""
    from pipeline.simulate.acceptance import seed_agreement

    rng = np.random.default_rng(5)
    base = _twin_equal_to(_source())
    noisy = {s: {t: {m: (None if v is None else v + rng.normal(0, 0.3))
                     for m, v in row.items()} for t, row in base.items()} for s in (0, 1, 2)}
    for row in noisy[2].values():
        row["emd_s"] = 1.0
    rows = {r["metric"]: r for r in seed_agreement(noisy)}
    assert math.isnan(rows["emd_s"]["rho_min"]) and math.isnan(rows["emd_s"]["rho_max"])
    assert all(math.isfinite(r["rho_min"]) for m, r in rows.items() if m != "emd_s")


def test_retest_measures_every_written_seed(monkeypatch, tmp_path, capsys):
    """main --retest hands seed_agreement each seed's twin_metrics and prints and writes its rows
    (the cohorts' writing and measuring stubbed: only the wiring is under test)."""
    import pipeline.simulate
    from pipeline.simulate import acceptance

    rng = np.random.default_rng(9)
    base = _twin_equal_to(_source())
    seen = []

    def metrics(root):
        seen.append(root)
        return {t: {m: (None if v is None else v + rng.normal(0, 0.3)) for m, v in row.items()}
                for t, row in base.items()}

    def measure(_root, title, *_rest):
        return {"title": title}

    monkeypatch.setattr(pipeline.simulate, "simulate_cohort", lambda *_a, **_k: [])
    monkeypatch.setattr(acceptance, "_measure", measure)
    monkeypatch.setattr(acceptance, "twin_metrics", metrics)
    out = tmp_path / "retest.json"
    assert acceptance.main(["--seeds", "4", "7", "--retest", "--json", str(out)]) == 0
    assert len(seen) == 2
    (agreement,) = [r["seed_agreement"] for r in json.loads(out.read_text()) if "seed_agreement" in r]
    assert [r["metric"] for r in agreement] == [*SOURCE_COLUMNS, "settling_s"]
    assert all(r["pairs"] == 1 and 0.5 < r["rho_min"] <= 1 for r in agreement)
    printed = capsys.readouterr().out
    assert "The twin against itself, seeds 4 7" in printed
    assert all(f"| {m} |" in printed for m in SOURCE_COLUMNS)


def test_partial_spearman_is_the_first_order_partial_of_the_spearman_matrix():
    from pipeline.simulate.acceptance import partial_spearman

    rng = np.random.default_rng(3)
    z = rng.integers(0, 6, 60).astype(float)  # ties, as the source's repeated Tc values
    x = z + rng.normal(0, 2, 60)
    y = 0.5 * x - z + rng.normal(0, 1, 60)
    r = spearmanr(np.column_stack([y, x, z]))[0]
    want = (r[0, 1] - r[0, 2] * r[1, 2]) / math.sqrt((1 - r[0, 2] ** 2) * (1 - r[1, 2] ** 2))
    assert partial_spearman(y, x, z) == pytest.approx(want, rel=1e-12)
    # y a monotone function of z alone: z explains its ranks, and there is no estimate
    assert math.isnan(partial_spearman(np.exp(z), x, z))
    # a NaN drops its trial; fewer than four trials are no estimate
    y3 = y.copy()
    y3[:5] = np.nan
    assert partial_spearman(y3, x, z) == pytest.approx(partial_spearman(y[5:], x[5:], z[5:]))
    assert math.isnan(partial_spearman(y[:3], x[:3], z[:3]))


def test_mechanism_of_the_source_is_the_issues_first_passage_on_kc():
    from pipeline.simulate.acceptance import MECHANISM_METRICS, mechanism

    source = _source()
    rows = mechanism(_twin_equal_to(source), source, resamples=200)
    assert [(r["metric"], r["setting"], r["given"]) for r in rows] == [
        (m, s, g) for m in MECHANISM_METRICS for s, g in (("Kc", "Tc"), ("Tc", "Kc"))]
    by = {(r["metric"], r["setting"]): r for r in rows}
    # issue 17: "in the source [first passage is driven] by Kc (partial rho -0.65 given Tc)"
    assert round(by["ppm_s", "Kc"]["source"], 2) == -0.65
    assert round(by["ppm_s", "Tc"]["source"], 2) == 0.35
    # a twin equal to the source has the source's figures, on the trials either defines
    assert all(r["twin"] == r["source"] and r["n_twin"] == r["n_source"] for r in rows)
    assert by["settling_held_s", "Kc"]["n_source"] == 42 and by["ppm_s", "Kc"]["n_source"] == 46
    lo, hi = by["ppm_s", "Kc"]["source_ci"]
    assert lo < -0.65 < hi < 0
    # a twin whose first passage is Tc itself shows the other mechanism: all of it Tc's, and
    # nothing left for Kc once Tc is held (no estimate, and no interval)
    tc_driven = {t: {**m, "ppm_s": float(source[t]["Tc"])} for t, m in _twin_equal_to(source).items()}
    by2 = {(r["metric"], r["setting"]): r for r in mechanism(tc_driven, source, resamples=50)}
    assert by2["ppm_s", "Tc"]["twin"] > 0.99
    assert math.isnan(by2["ppm_s", "Kc"]["twin"]) and all(map(math.isnan, by2["ppm_s", "Kc"]["twin_ci"]))


def test_mechanism_table_is_printed_and_written(monkeypatch, tmp_path, capsys):
    printed, doc = _main_on_the_source(monkeypatch, tmp_path, capsys, "--mechanism")
    assert "| ppm_s | Kc | Tc | -0.65 (" in printed
    assert len(doc["mechanism"]) == 6


@pytest.mark.parametrize("content, match", [
    (None, "cannot read it"), ("{", "not JSON"),
    ('{"selected_law": "isa", "laws": {"isa": {"legs": {}}}}', "no 'ramp_s'"),
    ('{"ramp_s": 1.0, "laws": {"isa": {"legs": {}}}}', "names no selected_law; give --law"),
])
def test_a_candidate_twin_that_cannot_be_read_is_named_in_one_line(tmp_path, capsys, content,
                                                                   match):
    from pipeline.simulate import acceptance

    path = tmp_path / "cand.json"
    if content is not None:
        path.write_text(content)
    assert acceptance.main(["--twin", str(path), "--seeds", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --twin {path}: ") and match in err[0]


def _seed_result(seed, rho, falling_tests):
    """A TwinAcceptance of one seed: the EMD Spearman at ``rho``, the named tests not rising."""
    return TwinAcceptance((
        Criterion("spearman", "emd_s", rho, 0.7, rho >= 0.7, n=46),
        Criterion("falling", "", len(falling_tests), 0, not falling_tests, n=42,
                  tests=tuple(falling_tests)),
        Criterion("correlation", "", 0.014, CORRELATION_TARGET, True, n=28)), seed=seed)


def test_criteria_over_seeds_counts_the_seeds_each_criterion_is_met_on():
    from pipeline.simulate.acceptance import criteria_over_seeds

    results = [_seed_result(0, 0.80, ()), _seed_result(1, 0.65, (41,)),
               _seed_result(5, 0.75, (8, 41))]
    rows = {r["name"]: r for r in criteria_over_seeds(results)}
    assert list(rows) == ["spearman", "falling", "correlation", "all"]
    emd = rows["spearman"]
    assert (emd["met_seeds"], emd["unmet_seeds"]) == ([0, 5], [1])
    assert (emd["value_median"], emd["value_min"], emd["value_max"]) == (0.75, 0.65, 0.80)
    assert rows["falling"]["tests"] == {8: 1, 41: 2}
    assert rows["falling"]["unmet_seeds"] == [1, 5] and rows["falling"]["value_median"] == 1
    assert "tests" not in emd and rows["correlation"]["met_seeds"] == [0, 1, 5]
    # every criterion met: seed 0 only (seed 5 meets the Spearman but not the rise)
    assert (rows["all"]["met_seeds"], rows["all"]["unmet_seeds"]) == ([0], [1, 5])
    # the share of seeds met, with its Wilson interval (statsmodels' proportion_confint)
    from statsmodels.stats.proportion import proportion_confint

    for name, k in (("spearman", 2), ("falling", 1), ("correlation", 3), ("all", 1)):
        expected = proportion_confint(k, 3, alpha=0.05, method="wilson")
        np.testing.assert_allclose(rows[name]["met_share_ci"], expected, rtol=1e-12)


def test_criteria_over_seeds_refuses_results_it_cannot_line_up():
    from pipeline.simulate.acceptance import criteria_over_seeds

    with pytest.raises(ValueError, match="at least one"):
        criteria_over_seeds([])
    other = TwinAcceptance(_seed_result(1, 0.8, ()).criteria[:2], seed=1)
    with pytest.raises(ValueError, match="seed 1: its criteria differ from seed 0"):
        criteria_over_seeds([_seed_result(0, 0.8, ()), other])


def test_several_seeds_print_and_write_each_criterion_over_them(monkeypatch, tmp_path, capsys):
    """main hands criteria_over_seeds every written seed's acceptance (cohorts stubbed)."""
    import pipeline.simulate
    from pipeline.simulate import acceptance

    by_seed = {3: _seed_result(3, 0.72, ()), 4: _seed_result(4, 0.69, (41,))}

    def measure(_root, title, _law, seed, *_rest):
        _rest[-1].append(by_seed[seed])
        return {"title": title}

    monkeypatch.setattr(pipeline.simulate, "simulate_cohort", lambda *_a, **_k: [])
    monkeypatch.setattr(acceptance, "_measure", measure)
    out = tmp_path / "seeds.json"
    assert acceptance.main(["--seeds", "3", "4", "--json", str(out)]) == 0
    (rows,) = [r["criteria_over_seeds"] for r in json.loads(out.read_text())
               if "criteria_over_seeds" in r]
    assert [r["name"] for r in rows] == ["spearman", "falling", "correlation", "all"]
    printed = capsys.readouterr().out
    assert "## Each criterion over seeds 3 4" in printed
    assert "seeds met (share, 95% Wilson interval)" in printed
    assert "| spearman | emd_s | 1 of 2 (9% .. 91%) | 0.705 | 0.690 .. 0.720 | 4 |" in printed
    assert "| falling | - | 1 of 2 (9% .. 91%) | 0.5 | 0 .. 1 | 4 (test 41 on 1) |" in printed
    assert "| all | - | 1 of 2 (9% .. 91%) | - | - | 4 |" in printed
    # one seed: no table
    assert acceptance.main(["--seeds", "3"]) == 0
    assert "Each criterion over seeds" not in capsys.readouterr().out

"""Simulated cohorts: the project's own parsers read them back, deterministically, with the truth
that was simulated; the souza2019 cohort against the source's table."""

from __future__ import annotations

import csv
import filecmp
import io
import json
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.scope import read_scope
from pipeline.session import discover_sessions, read_manifest
from pipeline.simulate import simulate_cohort
from pipeline.simulate.cohorts import example_protocol, write_sessions


@pytest.fixture(scope="module")
def example_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("example")
    simulate_cohort("example", root, seed=1)
    return root


@pytest.fixture(scope="module")
def souza_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("souza")
    simulate_cohort("souza2019", root, seed=0)
    return root


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def test_same_seed_gives_byte_identical_files(example_root, tmp_path):
    simulate_cohort("example", tmp_path, seed=1)
    names = _files(example_root)
    assert names == _files(tmp_path) and len(names) == 18
    match, mismatch, errors = filecmp.cmpfiles(example_root, tmp_path, [str(n) for n in names],
                                               shallow=False)
    assert mismatch == [] and errors == []


def test_other_seed_gives_other_data(example_root, tmp_path):
    simulate_cohort("example", tmp_path, seed=2)
    a = (example_root / "V01/2019-05-03_right/t01_log.csv").read_bytes()
    assert a != (tmp_path / "V01/2019-05-03_right/t01_log.csv").read_bytes()


def test_a_session_does_not_depend_on_the_rest_of_the_cohort(example_root, tmp_path):
    write_sessions(example_protocol()[1:], tmp_path, seed=1, cohort="example")
    folder = Path("V02/2019-05-23_right")
    names = [str(folder / n) for n in _files(example_root / folder)]
    _, mismatch, errors = filecmp.cmpfiles(example_root, tmp_path, names, shallow=False)
    assert mismatch == [] and errors == []


def test_committed_example_is_what_the_generator_writes(example_root, example_dir):
    # datasets/example is `make example` (seed 1); regenerate it when the simulator changes.
    # truth.json's metrics come from pipeline.analysis.metrics, so they are compared apart:
    # a change of metric definitions alone must not fail this test.
    names = [str(n) for n in _files(example_root)]
    data = [n for n in names if not n.endswith("truth.json")]
    _, mismatch, errors = filecmp.cmpfiles(example_root, example_dir, data, shallow=False)
    assert mismatch == [] and errors == []

    def without_metrics(path):
        doc = json.loads(path.read_text())
        metrics = [t.pop("metrics") for t in doc["trials"]]
        return doc, metrics

    for n in set(names) - set(data):
        fresh, fresh_m = without_metrics(example_root / n)
        committed, committed_m = without_metrics(example_dir / n)
        assert fresh == committed, n
        assert [sorted(m) for m in fresh_m] == [sorted(m) for m in committed_m]
    total = sum((example_dir / n).stat().st_size for n in names)
    assert total < 5e6


def test_parsers_read_every_file_back(example_root):
    folders = discover_sessions(example_root)
    assert [f.relative_to(example_root).as_posix() for f in folders] == [
        "V01/2019-05-03_right", "V02/2019-05-23_right"]
    dialects = set()
    for folder in folders:
        manifest = read_manifest(folder)
        truth = json.loads((folder / "truth.json").read_text())
        assert [t.id for t in manifest.trials] == [t["id"] for t in truth["trials"]]
        for trial, tt in zip(manifest.trials, truth["trials"], strict=True):
            log = read_controller_log(trial.log, manifest.log_format, manifest.goniometer)
            dialects.add((log.sep, log.decimal, manifest.log_format["angle_unit"]))
            ts = tt["log_period_s"]
            np.testing.assert_allclose(np.diff(log.t_s), ts, atol=1e-9)
            on = np.flatnonzero(log.stim)
            assert log.t_s[on[0]] == pytest.approx(tt["stim_on_s"])
            assert log.t_s[on[-1]] + ts == pytest.approx(tt["stim_off_s"])
            assert log.command_vpp.max() <= 242.0 and log.command_vpp.min() >= 0.0
            np.testing.assert_allclose(log.antagonist_vpp, log.command_vpp * trial.antagonist_ratio,
                                       atol=0.006)
            step = truth["goniometer"]["quantisation_step_deg"]
            counts = log.angle_deg / step
            np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)
            if manifest.log_format["angle_unit"] == "counts":
                assert log.angle_raw is not None
            cap = read_scope(trial.scope.file, trial.scope.format)
            assert cap.peak_detect
            assert cap.dt_s == pytest.approx(tt["scope"]["dt_s"], rel=1e-9)
            if trial.kind == "open_loop":
                assert cap.format == "tektronix_legacy" and cap.n_times == 1250
                assert cap.t0_s == pytest.approx(-1.0)
                assert set(cap.channels) == {"CH1"}
            else:
                assert cap.format == "rohde_schwarz" and set(cap.channels) == {"C1", "C2"}
                assert cap.n_times == 10000
            # the first burst the scope shows is where the truth says, on the scope's own clock
            c = cap.channels["CH1" if trial.kind == "open_loop" else "C1"]
            first = np.flatnonzero(c.vmax - c.vmin > 4.0)[0]
            t_first = cap.t0_s + first * cap.dt_s + tt["scope"]["alignment_offset_s"]
            assert abs(t_first - tt["scope"]["first_burst_trial_s"]) < 0.5
    assert {(";", ",", "deg"), (",", ".", "counts")} <= dialects


def test_custom_columns_and_counts_are_declared(example_root):
    m = read_manifest(example_root / "V02/2019-05-23_right")
    assert m.log_format["angle_unit"] == "counts" and m.goniometer["zero_count"] > 0
    assert m.log_format["columns"]["angle"] == "goniometro_adc"
    header = (example_root / "V02/2019-05-23_right/t01_log.csv").read_text().splitlines()[0]
    assert header.split(",") == list(m.log_format["columns"].values())


def test_truth_metrics_are_the_pipeline_metrics_of_the_noise_free_angle(example_root):
    truth = json.loads((example_root / "V01/2019-05-03_right/truth.json").read_text())
    ol = truth["trials"][0]
    assert ol["kind"] == "open_loop" and ol["first_order"]["valid"] is True
    assert ol["first_order"]["fit_pct"] >= 90.0
    for t in truth["trials"][1:]:
        m = t["metrics"]
        assert m["emd_s"] is not None and 0 < m["emd_s"] < m["ppm_s"]
        assert m["overshoot_deg"] >= 0
    assert truth["noise"]["quantisation_step_deg"] == pytest.approx(270 / 1024)


def test_souza2019_protocol_and_files(souza_root):
    folders = discover_sessions(souza_root)
    assert len(folders) == 16
    trials = [t for f in folders for t in read_manifest(f).trials]
    closed = [t for t in trials if t.kind == "closed_loop"]
    assert len(closed) == 46 and sum(t.kind == "open_loop" for t in trials) == 16
    assert sum(t.muscles == "q+i" for t in closed) == 7
    assert sorted({t.target_deg for t in closed}) == [22.0, 30.0, 40.0]
    total = sum(p.stat().st_size for p in souza_root.rglob("*") if p.is_file())
    assert total < 300e6
    counts = [f for f in folders if read_manifest(f).log_format["angle_unit"] == "counts"]
    assert counts and read_manifest(counts[0]).log_format["columns"]


SOURCE_COLUMNS = {"emd_s": "emd_s", "ppm_s": "ppm_s", "overshoot_deg": "overshoot_deg",
                  "settling_s": "settling_s", "delta_v_vpp": "delta_v_V"}


def _cohort(souza_root):
    text = resources.files("pipeline.simulate").joinpath("data/souza2019_tests.csv").read_text(
        encoding="utf-8")
    src = {int(r["test"]): r for r in csv.DictReader(io.StringIO(text))}
    sim = {}
    for f in souza_root.glob("*/*/truth.json"):
        for t in json.loads(f.read_text())["trials"]:
            if t["kind"] == "closed_loop":
                sim[t["source_test"]] = t
    assert sorted(sim) == sorted(src)
    return src, sim


def _values(rows, key):
    return np.array([math.nan if v in (None, "") else float(v) for v in rows(key)])


def test_souza2019_metric_distributions_against_the_source(souza_root):
    src, sim = _cohort(souza_root)
    tests = sorted(src)
    report = {}
    for name, col in SOURCE_COLUMNS.items():
        s = _values(lambda k: [sim[i]["metrics"][k] for i in tests], name)
        o = _values(lambda k: [src[i][k] for i in tests], col)
        s, o = s[np.isfinite(s)], o[np.isfinite(o)]
        report[name] = (np.median(s), s.min(), s.max(), np.median(o), o.min(), o.max(), s.size)
    emd, ppm, os_, ts, dv = (report[k] for k in SOURCE_COLUMNS)
    # EMD, overshoot and settling: medians within a factor 2 of the source's, ranges overlapping
    for med, lo, hi, smed, slo, shi, _n in (emd, os_, ts):
        assert smed / 2 <= med <= smed * 2, report
        assert lo < shi and hi > slo
    assert emd[2] <= 4.2 and emd[1] > 0  # DOMAIN.md: EMD 0-4.2 s
    assert os_[6] >= 35 and ts[6] >= 30 and ppm[6] >= 35  # most trials reach and settle
    # dV: the voltage rises during holding in most trials (fatigue), as the source reports
    assert dv[0] > 0
    # PPM: the I-P law cannot pass the target before Tc (see datasets/README.md), so the
    # simulated first passage is longer than the source's; it stays within its range's order
    assert ppm[3] < ppm[0] <= 3 * ppm[3] and ppm[1] >= 1.0


def test_ip_law_bounds_first_passage_by_tc(souza_root):
    # at the first passage u = Kc (integral of e) - Kc Tc r >= 0 and e <= r, hence ppm > Tc
    src, sim = _cohort(souza_root)
    for i, t in sim.items():
        ppm = t["metrics"]["ppm_s"]
        if ppm is not None:
            assert ppm > float(src[i]["Tc"]), i


def test_souza2019_trends(souza_root):
    src, sim = _cohort(souza_root)
    tests = sorted(sim)
    kc = np.array([float(src[i]["Kc"]) for i in tests])
    tc = np.array([float(src[i]["Tc"]) for i in tests])

    def rho(x, key):
        y = np.array([math.nan if (v := sim[i]["metrics"][key]) is None else v for i in tests])
        ok = np.isfinite(y)
        return spearmanr(x[ok], y[ok])[0]

    assert rho(kc, "ppm_s") < -0.2     # first passage falls as Kc rises
    assert rho(tc, "settling_s") > 0.2  # settling grows with Tc
    assert rho(tc, "emd_s") > 0.2       # EMD grows with Tc


def test_ingest_alignment_finds_the_simulated_clock_offsets(example_root):
    import warnings

    from pipeline.errors import PipelineWarning
    from pipeline.ingest import check_session

    for folder in discover_sessions(example_root):
        truth = {t["id"]: t for t in json.loads((folder / "truth.json").read_text())["trials"]}
        with warnings.catch_warnings():
            # agonist-only trials leave the hamstring channel silent, which ingest reports
            warnings.simplefilter("ignore", PipelineWarning)
            report = check_session(read_manifest(folder))
        for trial in report.trials:
            expected = truth[trial.id]["scope"]["alignment_offset_s"]
            assert trial.alignment_offset_s == pytest.approx(expected, abs=0.05), trial.id

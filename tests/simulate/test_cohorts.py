"""Simulated cohorts: the project's own parsers read them back, deterministically, with the truth
that was simulated; the souza2019 cohort against the source's table."""

from __future__ import annotations

import csv
import filecmp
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


@pytest.fixture(scope="module")
def souza_ip_root(tmp_path_factory) -> Path:
    """V01's and V02's sessions of the souza2019 cohort under the printed I-P law, seed 0."""
    from pipeline.simulate.cohorts import souza2019_protocol

    root = tmp_path_factory.mktemp("souza-ip")
    write_sessions([s for s in souza2019_protocol(law="ip") if s.volunteer in ("V01", "V02")],
                   root, seed=0, cohort="souza2019")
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
        assert m["overshoot_deg"] >= m["overshoot_first_peak_deg"] >= 0
        assert m["settling_first_entry_s"] <= m["settling_held_s"] <= m["settling_s"]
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


# The source's UM is its first-peak overshoot, its TA the held entry (docs/simulation.md).
def _cohort(root):
    """(source rows, twin metrics) of a souza2019 cohort, by source test."""
    from pipeline.simulate.acceptance import twin_metrics

    src = {int(r["test"]): r for r in _package_csv("souza2019_tests.csv")}
    return src, twin_metrics(root)


def _package_csv(name):
    text = resources.files("pipeline.simulate").joinpath(f"data/{name}").read_text(encoding="utf-8")
    return list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))


#: The twins measured: per leg (the souza2019 cohort) and a leg per trial (souza2019-trials),
#: each on seeds 0 and 1, and the per-trial twin on seed 2 too: issue 17's acceptance is "seed 0
#: and one other seed", and seed 1 is the one of seeds 0-3 on which it misses a criterion
#: (docs/simulation.md, "How firmly each twin meets each criterion", gives seeds 0-19).
TWINS = [("souza2019", 0), ("souza2019", 1), ("souza2019-trials", 0), ("souza2019-trials", 1),
         ("souza2019-trials", 2)]


@pytest.fixture(scope="module", params=TWINS,
                ids=[f"{'trials-' if c == 'souza2019-trials' else ''}seed{s}" for c, s in TWINS])
def twin(request, tmp_path_factory, souza_root):
    """Issue 17's acceptance of a souza2019 cohort (its default, calibrated law), seeds 0 and 1."""
    from pipeline.simulate.acceptance import twin_acceptance

    cohort, seed = request.param
    if (cohort, seed) == ("souza2019", 0):
        root = souza_root
    else:
        root = tmp_path_factory.mktemp(f"{cohort}-seed{seed}")
        simulate_cohort(cohort, root, seed=seed)
    # few resamples: the intervals are not asserted here (tests/simulate/test_acceptance.py is)
    return twin_acceptance(root, seed=seed, resamples=20)


# What the calibrated twin reaches of issue 17's acceptance (pipeline.simulate.acceptance holds the
# targets) on seeds 0 and 1 (docs/simulation.md, "The souza2019 twin", gives the measured values
# and why the targets it misses are missed). The targets the twin does not reach are
# xfail(strict): reaching one turns the test red until the target is promoted; the floors guard
# what it reaches against regressions.
METRICS = ("emd_s", "ppm_s", "overshoot_first_peak_deg", "settling_held_s", "delta_v_measured_vpp")
# The per-trial twin (souza2019-trials, refitted 2026-12-18 to the held-entry settling, then its
# legs V01 right, V02 right and V03 left for the voltage rise and the reach over the seeds: 14 / 13
# of 14 on seeds 0 / 1, all 14 on 13 of seeds 0-19, docs/simulation.md "How firmly each twin meets
# each criterion"): floors under its figures; the criterion it misses is test 41's rise on seed 1.
TRIALS_SPEARMAN_FLOOR = {"emd_s": 0.75, "ppm_s": 0.85, "settling_held_s": 0.65,
                         "overshoot_first_peak_deg": 0.75, "delta_v_measured_vpp": 0.75}
TRIALS_MEDIAN_FLOOR = {"emd_s": 0.2, "ppm_s": 0.1, "settling_held_s": 0.2,
                       "overshoot_first_peak_deg": 0.2, "delta_v_measured_vpp": 0.2}
TRIALS_UNMET = {("souza2019-trials", 0): set(), ("souza2019-trials", 1): set(),
                ("souza2019-trials", 2): set()}
TRIALS_MISSED_FLOOR = {("souza2019-trials", 0): 0, ("souza2019-trials", 1): 0,
                       ("souza2019-trials", 2): 0}
TRIALS_FALLING_FLOOR = {("souza2019-trials", 0): 0, ("souza2019-trials", 1): 1,
                        ("souza2019-trials", 2): 0}
TRIALS_MET = {("souza2019-trials", 0): {"missed": True, "falling": True, "correlation": True},
              ("souza2019-trials", 1): {"missed": True, "falling": False, "correlation": True},
              ("souza2019-trials", 2): {"missed": True, "falling": True, "correlation": True}}
# The floors sit under the seventh-round twin's figures (docs/simulation.md, "The seventh round")
# and under the per-trial twin's ("A leg per trial").
SPEARMAN_FLOOR = {
    "souza2019": {"emd_s": 0.65, "ppm_s": 0.5, "settling_held_s": 0.6,
                  "overshoot_first_peak_deg": 0.4, "delta_v_measured_vpp": 0.45},
    "souza2019-trials": TRIALS_SPEARMAN_FLOOR}
MEDIAN_FLOOR = {
    "souza2019": {"emd_s": 0.4, "ppm_s": 0.1, "settling_held_s": 0.35,
                  "overshoot_first_peak_deg": 0.45, "delta_v_measured_vpp": 0.45},
    "souza2019-trials": TRIALS_MEDIAN_FLOOR}
#: (metric, criterion) pairs of the issue the twin does not meet, per twin and seed.
_UNMET_BOTH = {("ppm_s", "spearman"), ("emd_s", "median"), ("overshoot_first_peak_deg", "spearman"),
               ("delta_v_measured_vpp", "median"), ("settling_held_s", "spearman"),
               ("settling_held_s", "median")}
UNMET = {("souza2019", 0): _UNMET_BOTH,
         ("souza2019", 1): _UNMET_BOTH | {("overshoot_first_peak_deg", "median")}, **TRIALS_UNMET}


@pytest.mark.parametrize("name", METRICS)
def test_twin_follows_the_source_trial_by_trial_floor(twin, name, request):
    cohort = _twin(request)[0]
    rho, rel = twin.criterion("spearman", name).value, twin.criterion("median", name).value
    assert rho >= SPEARMAN_FLOOR[cohort][name], (name, rho)
    assert abs(rel) <= MEDIAN_FLOOR[cohort][name], (name, rel)


@pytest.mark.parametrize("crit", ["spearman", "median"])
@pytest.mark.parametrize("name", METRICS)
def test_twin_follows_the_source_trial_by_trial_target(twin, name, crit, request):
    if (name, crit) in UNMET[_twin(request)]:
        request.applymarker(pytest.mark.xfail(strict=True, reason="not reached: docs/simulation.md"))
    c = twin.criterion(crit, name)
    assert c.met, (name, crit, c.value, c.target)


#: Trials allowed to miss their target / to show no voltage rise, per seed (floors against
#: regressions; the issue's target is none: test_twin_reaches_every_target..., below).
MISSED_FLOOR = {("souza2019", 0): 7, ("souza2019", 1): 7, **TRIALS_MISSED_FLOOR}
FALLING_FLOOR = {("souza2019", 0): 14, ("souza2019", 1): 14, **TRIALS_FALLING_FLOOR}
#: The issue's targets the twin meets on a seed (the others are xfail(strict)).
MET = {("souza2019", 0): {"missed": False, "falling": False, "correlation": True},
       ("souza2019", 1): {"missed": False, "falling": False, "correlation": True}, **TRIALS_MET}
CORRELATION_FLOOR = 0.08


def _twin(request):
    """(cohort, seed) of the ``twin`` fixture's parameter this test runs with."""
    return request.node.callspec.params["twin"]


def _expect(request, criterion):
    if not MET[_twin(request)][criterion]:
        request.applymarker(pytest.mark.xfail(strict=True, reason="not reached: docs/simulation.md"))


def test_twin_reaches_most_targets_and_its_voltage_mostly_rises(twin, request):
    missed, falling = twin.criterion("missed"), twin.criterion("falling")
    assert missed.value <= MISSED_FLOOR[_twin(request)], missed.tests
    assert falling.value <= FALLING_FLOOR[_twin(request)], falling.tests


def test_twin_reaches_every_target_the_source_reached(twin, request):
    _expect(request, "missed")
    assert twin.criterion("missed").tests == ()


def test_twin_voltage_rises_wherever_the_source_rose(twin, request):
    _expect(request, "falling")
    assert twin.criterion("falling").tests == ()


def test_twin_within_leg_correlation_factors_floor(twin):
    c = twin.criterion("correlation")
    assert c.n == 28 and c.value <= CORRELATION_FLOOR, c.value


def test_twin_within_leg_correlation_factors_target(twin, request):
    _expect(request, "correlation")
    assert twin.criterion("correlation").met, twin.criterion("correlation").value


def test_physical_truth_is_the_leg_at_its_operating_point(souza_root):
    from pipeline.simulate.leg import ShankParams, equilibrium_angle_deg, equilibrium_vpp

    folder = souza_root / "V02/2019-05-23_right"
    truth = json.loads((folder / "truth.json").read_text())
    leg = ShankParams(**{k: v for k, v in truth["leg"].items() if k != "rest_angle_deg"})
    for t in truth["trials"]:
        ph = t["physical"]
        # the delay is the stimulator's latency plus the muscle's EMD, nothing else
        assert ph["delay_s"] == pytest.approx(t["latency_s"] + leg.emd_s, abs=1e-6)
        assert ph["delay_s"] == pytest.approx(t["total_delay_s"], abs=1e-6)
        assert 0.05 < ph["delay_s"] < 0.4
        theta = ph["operating_point_deg"]
        # tangent gain: the slope of the static map amplitude -> angle, by central difference
        v = t["open_loop_vpp"] if t["kind"] == "open_loop" else ph["v_eq_vpp"]
        ratio = 0.0 if t["kind"] == "open_loop" else _ratio(folder, t["id"])
        dv = 0.5
        slope = (equilibrium_angle_deg(v + dv, leg, fatigue=ph["fatigue"], ham_ratio=ratio)
                 - equilibrium_angle_deg(v - dv, leg, fatigue=ph["fatigue"], ham_ratio=ratio)) / (2 * dv)
        assert ph["kp_deg_per_v"] == pytest.approx(slope, rel=2e-3)
        assert ph["tp_s"] == pytest.approx(leg.tau_act_s)
        assert ph["tp_equivalent_s"] == pytest.approx(
            leg.tau_act_s + 2 * ph["zeta"] / ph["wn_rad_s"])
        if t["kind"] == "open_loop":
            # the operating point is the angle the open-loop amplitude holds
            assert equilibrium_vpp(theta, leg, fatigue=ph["fatigue"]) == pytest.approx(
                t["open_loop_vpp"], rel=1e-6)
            # beside it, the estimator-on-noise-free truth: a longer apparent delay
            assert t["first_order"]["delay_s"] > ph["delay_s"]


def _ratio(folder, trial_id):
    m = read_manifest(folder)
    return next(t.antagonist_ratio for t in m.trials if t.id == trial_id)


def test_ip_law_bounds_first_passage_by_tc(souza_ip_root):
    # Under the printed I-P law, at the first passage u = Kc (integral of e) - Kc Tc r >= 0 and
    # e <= r, hence ppm > Tc: the source's tests 2, 8, 11 and 18 (ppm < Tc) cannot be I-P trials.
    tcs = {}
    folders = discover_sessions(souza_ip_root)
    assert len(folders) == 3
    for f in folders:
        truth = json.loads((f / "truth.json").read_text())
        assert truth["stimulator"]["law"] == "ip"
        for t in truth["trials"]:
            if t["kind"] == "closed_loop" and t["metrics"]["ppm_s"] is not None:
                tcs[t["source_test"]] = (t["metrics"]["ppm_s"], _tc(f, t["id"]))
    assert len(tcs) >= 8
    for test, (ppm, tc) in tcs.items():
        assert ppm > tc, test


def _tc(folder, trial_id):
    m = read_manifest(folder)
    return next(t.controller["tc"] for t in m.trials if t.id == trial_id)


def test_law_is_selectable_and_recorded(tmp_path):
    from pipeline.cli import main
    from pipeline.simulate.twin import twin_default_law

    assert twin_default_law() in ("ip", "pi", "isa")
    with pytest.raises(ValueError, match="souza2019 cohorts only"):
        simulate_cohort("example", tmp_path, law="isa")
    with pytest.raises(ValueError, match="law must be one of"):
        simulate_cohort("souza2019", tmp_path, law="isa-ish")
    assert main(["simulate", "--cohort", "example", "--law", "isa", "--out", str(tmp_path),
                 "-q"]) != 0


@pytest.mark.parametrize("law,form", [("ip", None), ("pi", "error"), ("isa", "isa")])
def test_manifest_states_the_law_the_stimulator_ran(tmp_path, law, form, request):
    # The printed I-P law is the manifest's default, so it is left unsaid (the example stays as is).
    from pipeline.simulate.cohorts import souza2019_protocol
    from pipeline.simulate.twin import twin_default_law

    # The protocol's first session (seed 0) is already in the module's cohorts of the I-P and of
    # the default law (a session depends only on its definition and the seed); others are written.
    first = souza2019_protocol(law=law)[:1]
    shared = {"ip": "souza_ip_root", twin_default_law(): "souza_root"}.get(law)
    if shared is None:
        (folder,) = write_sessions(first, tmp_path, seed=0, cohort="souza2019")
    else:
        folder = request.getfixturevalue(shared) / first[0].volunteer / first[0].name
    assert json.loads((folder / "truth.json").read_text())["stimulator"]["law"] == law
    closed = [t for t in read_manifest(folder).trials if t.kind == "closed_loop"]
    assert closed and all(t.controller.get("form") == form for t in closed)


def test_souza2019_trends(souza_root):
    src, sim = _cohort(souza_root)
    tests = sorted(sim)
    kc = np.array([float(src[i]["Kc"]) for i in tests])

    def rho(x, key):
        y = np.array([math.nan if (v := sim[i][key]) is None else v for i in tests])
        ok = np.isfinite(y)
        return spearmanr(x[ok], y[ok])[0]

    assert rho(kc, "ppm_s") < -0.2     # first passage falls as Kc rises


def test_souza2019_settling_grows_with_tc(souza_root):
    src, sim = _cohort(souza_root)
    tests = sorted(sim)
    tc = np.array([float(src[i]["Tc"]) for i in tests])
    y = np.array([math.nan if (v := sim[i]["settling_held_s"]) is None else v for i in tests])
    ok = np.isfinite(y)
    assert spearmanr(tc[ok], y[ok])[0] > 0.2  # the source's trend (souza2019-methods.md 6.1)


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


def test_acceptance_command_measures_a_written_cohort(souza_root, tmp_path, capsys):
    from pipeline._io import is_temp_name
    from pipeline.simulate.acceptance import main

    out = tmp_path / "acceptance.json"
    assert main(["--root", str(souza_root), "--json", str(out), "--emd-onset-deg", "0.5", "3",
                 "--delta-v-readings", "--resamples", "50"]) == 0
    table = capsys.readouterr().out
    assert "| spearman | emd_s |" in table and "| correlation | - |" in table
    assert "| 3 deg |" in table
    (res,) = json.loads(out.read_text())  # no generation criterion: nothing was generated
    assert len(res["criteria"]) == 13 and res["n_met"] == sum(c["met"] for c in res["criteria"])
    # a higher onset threshold is crossed later on every rising trial: the median EMD grows
    low, high = res["emd_onset_sensitivity"]
    assert (low["threshold_deg"], high["threshold_deg"]) == (0.5, 3.0)
    assert low["n"] == high["n"] == 46 and low["median_source_s"] == 1.3
    assert high["median_twin_s"] > low["median_twin_s"]
    # at 0.5 deg the recordings' own threshold (max(0.5, 3 sigma): 0.5-1.1 deg) is nearly matched
    emd = next(c for c in res["criteria"] if c["name"] == "median" and c["metric"] == "emd_s")
    assert low["median_rel"] == pytest.approx(emd["value"], abs=0.08)
    # the voltage rise: the command x skin scale read at the first passage is the envelope's
    # reading less the scope's burst sampling; the rise from the lowest voltage after the first
    # passage is never below the rise from the first passage itself
    first, lowest, settled = res["delta_v_reading_sensitivity"]
    assert (first["reading"], lowest["reading"], settled["reading"]) == (
        "first_passage", "lowest_after_first_passage", "settled")
    dv = next(c for c in res["criteria"]
              if c["name"] == "median" and c["metric"] == "delta_v_measured_vpp")
    assert first["median_rel"] == pytest.approx(dv["value"], abs=0.1)
    assert lowest["median_twin_v"] >= first["median_twin_v"]
    assert set(lowest["falling"]) <= set(first["falling"])
    assert settled["n"] < first["n"]  # only the trials that settle
    assert not [f for f in tmp_path.iterdir() if is_temp_name(f.name)]  # nothing half-written
    assert main(["--root", str(tmp_path)]) == 2
    assert "not a souza2019 cohort" in capsys.readouterr().err


def test_per_trial_cohort_runs_every_trial_on_its_own_leg(monkeypatch, tmp_path):
    # souza2019-trials: the per-trial twin's law, legs and ramp reach the protocol; every
    # closed-loop trial carries its own leg, the open-loop tests the session's
    from pipeline.simulate import cohorts
    from pipeline.simulate.twin import trial_key, twin_default_law, twin_legs, twin_ramp_s

    seen = {}

    def write(sessions, *_args, cohort, **_kw):
        seen.update(sessions=sessions, cohort=cohort)
        return []

    monkeypatch.setattr(cohorts, "write_sessions", write)
    cohorts.simulate_cohort("souza2019-trials", tmp_path, seed=3)
    law = twin_default_law(per_trial=True)
    legs = twin_legs(law, per_trial=True)
    assert seen["cohort"] == "souza2019-trials"
    for s in seen["sessions"]:
        assert s.law == law and s.ramp_s == twin_ramp_s(per_trial=True)
        key = f"V{s.volunteer_no:02d}_{s.side}"
        assert s.nominal == legs[key]
        for t in s.trials:
            assert t.leg == (None if t.kind == "open_loop" else legs[trial_key(key, t.source_test)])
    # the per-trial twin's own default law, not the per-leg twin's (today both are ISA)
    monkeypatch.setattr(cohorts, "twin_default_law",
                        lambda per_trial=False: "pi" if per_trial else "ip")
    cohorts.simulate_cohort("souza2019-trials", tmp_path, seed=3)
    assert {s.law for s in seen["sessions"]} == {"pi"}
    first = seen["sessions"][0]
    key = trial_key(f"V{first.volunteer_no:02d}_{first.side}", first.trials[1].source_test)
    assert first.trials[1].leg == twin_legs("pi", per_trial=True)[key]

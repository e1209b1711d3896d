"""Goniometer slip detection: synthetic steps of known time and size, and the example cohort's truth."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.analysis.metrics import stimulation_window
from pipeline.analysis.slips import DEFAULT_SLIP_PARAMS, Slip, detect_slips
from pipeline.analysis.smoothing import smooth_angle

DT = 0.05
NOISE_SD = 0.1


def _response(t: np.ndarray, *, amp_deg: float = 30.0, tau_s: float = 0.8,
              on_s: float = 1.0) -> np.ndarray:
    """A first-order step response starting at ``on_s`` (the shape of an FES knee extension)."""
    return amp_deg * (1.0 - np.exp(-np.clip(t - on_s, 0.0, None) / tau_s))


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_injected_step_found_at_its_time_and_size(rng):
    t = np.arange(0.0, 12.0, DT)
    step_row, step = 140, -1.2  # 7.0 s, inside the response's slow part
    y = _response(t) + rng.normal(0.0, NOISE_SD, t.size)
    y[step_row:] += step
    slips = detect_slips(t, y, r_deg2=NOISE_SD ** 2)
    assert len(slips) == 1
    assert slips[0].time_s == pytest.approx(t[step_row])
    # The step estimate's sd is sqrt(2 r |h|^2) = 1.01 sqrt(r) = 0.1 deg for 8-row lines.
    assert slips[0].step_deg == pytest.approx(step, abs=0.3)
    assert slips[0].score < -DEFAULT_SLIP_PARAMS["z_min"]


def test_step_during_the_rise_is_found(rng):
    """The lines on either side absorb the response's velocity: a step on the rising edge counts."""
    t = np.arange(0.0, 12.0, DT)
    step_row = 40  # 2.0 s, the angle rising at 10 deg/s (0.5 deg per row)
    y = _response(t, tau_s=1.5) + rng.normal(0.0, NOISE_SD, t.size)
    y[step_row:] += 2.0
    slips = detect_slips(t, y, r_deg2=NOISE_SD ** 2)
    assert [round(s.time_s, 6) for s in slips] == [round(t[step_row], 6)]


def test_fast_physical_movement_is_not_flagged(rng):
    """A fast but smooth movement (tau 0.3 s: 100 deg/s, 5 deg per row) is no slip."""
    t = np.arange(0.0, 12.0, DT)
    y = _response(t, tau_s=0.3) + rng.normal(0.0, NOISE_SD, t.size)
    assert np.max(np.abs(np.diff(y))) > 2.5  # bigger per-row change than any slip
    assert detect_slips(t, y, r_deg2=NOISE_SD ** 2) == ()


def test_without_step_nothing_is_flagged_and_r_is_estimated(rng):
    t = np.arange(0.0, 12.0, DT)
    y = _response(t) + rng.normal(0.0, NOISE_SD, t.size)
    assert detect_slips(t, y) == ()
    y[100:] += 1.5
    assert len(detect_slips(t, y)) == 1


def test_short_record_and_bad_input():
    assert detect_slips(np.arange(10) * DT, np.zeros(10)) == ()
    with pytest.raises(ValueError, match="same length"):
        detect_slips(np.arange(10.0), np.zeros(9))
    with pytest.raises(ValueError, match="sign"):
        Slip(time_s=1.0, step_deg=1.0, score=-3.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        Slip(time_s=1.0, step_deg=1.0, score=3.0).time_s = 2.0


def _example_trials(example_dir):
    from pipeline.ingest.controller_log import read_controller_log
    from pipeline.session import discover_sessions, read_manifest

    for folder in discover_sessions(example_dir):
        truth = {e["id"]: e for e in json.loads((folder / "truth.json").read_text())["trials"]}
        manifest = read_manifest(folder)
        for trial in manifest.trials:
            log = read_controller_log(trial.log, manifest.log_format, manifest.goniometer)
            on, _ = stimulation_window(log.t_s, log.stim, log.command_vpp)
            sm = smooth_angle(log.t_s, log.angle_deg, baseline_window=(on - 0.5, on),
                              quantisation_deg=0.26367)
            yield f"{folder.parent.name}/{trial.id}", log, sm, truth[trial.id]["slips"]


def test_example_cohort_against_truth(example_dir):
    seen = {}
    for name, log, sm, truth_slips in _example_trials(example_dir):
        found = detect_slips(log.t_s, log.angle_deg, smoothed=sm)
        seen[name] = (found, truth_slips, log.t_s)
        if not truth_slips:
            assert found == (), name
    found, truth_slips, t = seen["V02/t02"]
    assert len(truth_slips) == 1 and len(found) == 1
    dt = float(np.median(np.diff(t)))
    assert abs(found[0].time_s - truth_slips[0]["t_s"]) <= dt
    assert found[0].step_deg == pytest.approx(truth_slips[0]["offset_deg"], abs=0.4)


def test_analysis_documents_carry_slips_and_warnings(example_analyzed):
    """analyze_session writes every trial's slips; only V02 t02's slip (during stimulation) warns."""
    from pipeline.report.tables import trials_table

    _, made = example_analyzed
    docs = [doc for _, doc in made]
    by_trial = {(d["volunteer"], t["trial"]): t for d in docs for t in d["trials"]}
    flagged = {key: t["slips"] for key, t in by_trial.items() if t["slips"]}
    assert list(flagged) == [("V02", "t02")]
    (slip,) = flagged[("V02", "t02")]
    assert slip["t_s"] == pytest.approx(11.2) and slip["step_deg"] < 0
    warning = by_trial[("V02", "t02")]["warnings"]
    assert len(warning) == 1 and "11.200 s" in warning[0]
    assert all("warnings" not in t for key, t in by_trial.items() if key != ("V02", "t02"))
    table = trials_table(docs)
    rows = zip(table["volunteer"], table["trial"], table["n_slips"], strict=True)
    counts = {(v, t): int(n) for v, t, n in rows}
    assert counts == {key: int(key == ("V02", "t02")) for key in by_trial}

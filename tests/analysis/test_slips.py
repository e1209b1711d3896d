"""Goniometer slip detection: synthetic steps of known time and size, and the example cohort's truth."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from pipeline.analysis.metrics import stimulation_window
from pipeline.analysis.slips import DEFAULT_SLIP_PARAMS, Slip, detect_slips, residual_noise
from pipeline.analysis.smoothing import smooth_angle
from pipeline.simulate.instruments import Goniometer, goniometer_noise, quantise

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
    with pytest.raises(ValueError, match="more than degree"):  # 2 rows of residual left: 4 > 3
        detect_slips(np.arange(40) * DT, np.zeros(40), window_rows=4, degree=3)
    with pytest.raises(ValueError, match="sign"):
        Slip(time_s=1.0, step_deg=1.0, score=-3.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        Slip(time_s=1.0, step_deg=1.0, score=3.0).time_s = 2.0


# A twin-like trial on the simulator's own instruments: 1 s rest, 30 s of stimulation (a
# critically damped rise to 30 deg, tau 0.5 s, then a hold drifting down 0.05 deg/s), the fall.
TWIN_DT, TWIN_ON, TWIN_OFF, TWIN_Q = 0.05, 1.0, 31.0, 270.0 / 1024


def _twin_leg(t: np.ndarray, amp: float = 30.0, tau: float = 0.5) -> np.ndarray:
    def rise(s):
        return amp * (1 - (1 + s / tau) * np.exp(-s / tau)) - 0.05 * s

    s = np.clip(t - TWIN_ON, 0.0, None)
    f = np.clip(t - TWIN_OFF, 0.0, None)
    top = rise(TWIN_OFF - TWIN_ON)
    return np.where(t <= TWIN_OFF, rise(s), top * (1 + f / tau) * np.exp(-f / tau))


def _twin_trials(n: int):
    """``n`` trials with the simulator's goniometer noise (sd 0.08-0.25 deg), forced slip, ADC."""
    t = np.arange(0.0, 36.0, TWIN_DT)
    x = _twin_leg(t)
    rows = (int(TWIN_ON / TWIN_DT), int(TWIN_OFF / TWIN_DT))
    for seed in range(n):
        rng = np.random.default_rng(seed)
        sd = float(rng.uniform(0.08, 0.25))
        noise, slip, events = goniometer_noise(Goniometer(noise_sd_deg=sd), t.size, rows, rng,
                                               force_slip=True)
        (event,) = events
        snr = abs(event["offset_deg"]) / math.sqrt(sd ** 2 + TWIN_Q ** 2 / 12)
        yield (t, quantise(x + noise + slip, TWIN_Q), quantise(x + noise, TWIN_Q), event, snr)


def test_simulated_slips_found_by_their_size_over_the_noise():
    """Ground truth from the simulator's instruments: every slip of 8 noise sd or more is found
    at its row with its size, none below 5 is (the detectable range), none on the same trials
    without the slip; some found score below z_min, so the still-leg threshold finds them."""
    big = small = below_z_min = 0
    for t, y, y_clean, event, snr in _twin_trials(60):
        assert detect_slips(t, y_clean) == ()
        found = detect_slips(t, y)
        at_row = [s for s in found if abs(s.time_s - t[event["row"]]) <= TWIN_DT + 1e-9]
        if snr >= 8:
            big += 1
            assert len(found) == 1 and len(at_row) == 1, (event, snr, found)
            assert at_row[0].step_deg == pytest.approx(event["offset_deg"], abs=0.5)
            below_z_min += abs(at_row[0].score) < DEFAULT_SLIP_PARAMS["z_min"]
        elif snr < 5:
            small += 1
            assert found == (), (event, snr, found)
    assert big >= 20 and small >= 5 and below_z_min >= 5, (big, small, below_z_min)


def test_slip_while_the_leg_moves_needs_the_larger_score():
    """A 1.2 deg slip at 0.12 deg noise (8.4 sd) is found in the hold, not in the rise (30 deg/s
    there: the moving threshold z_min applies); a 3 deg one is found in the rise too."""
    t = np.arange(0.0, 36.0, TWIN_DT)
    rng = np.random.default_rng(3)
    clean = _twin_leg(t) + rng.normal(0.0, 0.12, t.size)
    hold_row, rise_row = int(15.0 / TWIN_DT), int((TWIN_ON + 0.5) / TWIN_DT)
    assert abs(np.gradient(_twin_leg(t), TWIN_DT)[rise_row]) > 20.0
    for row, offset, found_expected in ((hold_row, 1.2, True), (rise_row, 1.2, False),
                                        (rise_row, 3.0, True)):
        y = quantise(clean + np.where(np.arange(t.size) >= row, offset, 0.0), TWIN_Q)
        times = [round(s.time_s, 6) for s in detect_slips(t, y)]
        assert (round(t[row], 6) in times) is found_expected, (row, offset, times)
        assert len(times) == int(found_expected), times


def test_residual_noise_against_the_chi_square_closed_form():
    """White noise of 0.04 deg^2: the windows' residuals give it within 10 %. With 60 % of the
    record curving (parabolas, every window's line far off), the 0.25 quantile reads the still
    part's 0.625 quantile: r chi2_6.ppf(0.625) / chi2_6.ppf(0.25) = 1.87 r; the median reads
    the curves."""
    from scipy.stats import chi2

    from pipeline.analysis.slips import _fit_rms, _side_fit

    rng = np.random.default_rng(11)
    n = 5000
    noise = rng.normal(0.0, 0.2, n)
    k = np.arange(n)
    curving = noise + np.where(k < 3 * n // 5, 0.3 * ((k % 30) - 15.0) ** 2, 0.0)
    _, basis = _side_fit(8, 1)
    assert residual_noise(_fit_rms(noise, basis), 6) == pytest.approx(0.04, rel=0.1)
    expected = 0.04 * chi2.ppf(0.25 / 0.4, 6) / chi2.ppf(0.25, 6)
    assert expected == pytest.approx(0.0747, abs=0.001)
    assert residual_noise(_fit_rms(curving, basis), 6) == pytest.approx(expected, rel=0.12)
    assert residual_noise(_fit_rms(curving, basis), 6, 0.5) > 1.0
    for rms, dof, q in ((np.ones(5), 0, 0.25), (np.ones(5), 6, 0.0), (np.ones(5), 6, 1.0),
                        (np.ones(0), 6, 0.25)):
        with pytest.raises(ValueError, match="residual_noise needs"):
            residual_noise(rms, dof, q)


def test_noise_source_is_chosen_not_fallen_back_to(rng):
    t = np.arange(0.0, 12.0, DT)
    y = _response(t) + rng.normal(0.0, NOISE_SD, t.size)
    y[140:] += 1.0  # 10 sd in the slow part
    with pytest.raises(ValueError, match="smoother"):
        detect_slips(t, y, noise_source="smoother")
    with pytest.raises(ValueError, match="noise_source"):
        detect_slips(t, y, noise_source="baseline")
    assert len(detect_slips(t, y)) == 1
    # An explicit r wins over the source: four times the noise variance halves the score.
    assert detect_slips(t, y, r_deg2=4 * NOISE_SD ** 2, noise_source="smoother") == ()


def test_score_reads_r_from_the_chosen_source_and_quantile(rng):
    """A found slip's score is its step over sqrt(r (|h_before|^2 + |h_after|^2)), with r the
    ``noise_quantile`` residual estimate of the record's windows (6 dof for 8-row lines), or
    the smoother's R with ``noise_source="smoother"``."""
    from pipeline.analysis.slips import _fit_rms, _side_fit

    t = np.arange(0.0, 12.0, DT)
    y = _response(t) + rng.normal(0.0, NOISE_SD, t.size)
    y[140:] += 1.5  # 15 sd in the slow part
    h, basis = _side_fit(8, 1)
    rms = _fit_rms(y, basis)

    def implied_r(**kw):
        (slip,) = detect_slips(t, y, **kw)
        return (slip.step_deg / slip.score) ** 2 / (2 * np.sum(h ** 2))

    for q in (0.25, 0.6):
        assert implied_r(noise_quantile=q) == pytest.approx(residual_noise(rms, 6, q), rel=1e-9)
    assert residual_noise(rms, 6, 0.6) > 1.1 * residual_noise(rms, 6, 0.25)  # the rise counts
    smoothed = smooth_angle(t, y, baseline_window=(0.0, 1.0), quantisation_deg=0.0)
    assert implied_r(noise_source="smoother", smoothed=smoothed) == pytest.approx(
        max(smoothed.r, DEFAULT_SLIP_PARAMS["r_floor_deg2"]), rel=1e-9)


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

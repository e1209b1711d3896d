"""Calibrate the souza2019 twin: each source leg fitted to that leg's trials, under each control law.

``python -m pipeline.simulate.calibrate`` (documented in ``docs/simulation.md``, with its run time)
fits, per source leg (volunteer x side) and per control law of
:data:`pipeline.simulate.stimulator.CONTROL_LAWS`, the eight :data:`pipeline.simulate.twin.TWIN_PARAMS`
so that the leg's simulated trials, run with the source's Kc, Tc, target, muscles and durations,
reproduce the source's EMD, first passage, first-peak overshoot (its UM), held-entry settling
(its TA; the final entry until 2026-12-18) and measured voltage rise, and the
within-leg correlation factors of ``souza2019_correlations.csv``. It writes
``pipeline/simulate/data/souza2019_twin.json`` (the parameters, the loss per law and per leg,
the cohort's default law: the one with the smallest full-path loss, or with ``--merge
--law-by-acceptance`` the one whose twin meets the most of issue 17's acceptance criteria on seeds
that serve nothing else, :data:`LAW_ACCEPTANCE_SEEDS`).

Inside the optimiser the trials run on a cheap surrogate (:func:`surrogate_run`): the same leg
equations and stimulator, without instrument noise and with one fixed realisation of the force
fluctuation per trial (:func:`surrogate_force_noise`), integrated at 12.5 ms instead of 1 ms
(damping taken implicitly, so that heavily damped legs stay accurate at that step), metrics computed
directly on the arrays (:func:`surrogate_metrics`, the definitions of
:func:`pipeline.analysis.metrics.response_metrics`). The result is checked through the full path
(:func:`full_path_loss`: the cohort written by the real simulator, metrics from its truth.json,
electrode envelope included). The optimiser is a cross-entropy search in log-parameter space, one
population per leg, all legs' populations integrated side by side in one batch, optionally
started from the best of a log-uniform draw across the bounds (``--explore``).

The loss per trial is a soft-L1 (``2 (sqrt(1 + z^2) - 1)``) of each metric's scaled residual
(:data:`SCALES`), a fixed penalty when the source reached the target and the twin does not, a
penalty when the loop linearised at the target cannot settle where the source settled
(:func:`loop_decay_per_s`, :func:`loop_penalty`), the
same soft-L1 on each correlation factor, and a weak log-normal prior around the start values.
The search ranks candidates by that loss plus a search aid (:func:`reach_shaping`) that is not
part of the reported loss.

``--profile JSON`` adds to a twin JSON, per law, leg and parameter, the interval over which the
leg's loss stays within a tolerance of its fitted value's (:func:`parameter_profiles`): how
closely the source's table determines each fitted parameter.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from pipeline._io import atomic_write_text, to_jsonable
from pipeline.constants import DEFAULT_MAX_VPP
from pipeline.params import MetricsParams
from pipeline.simulate.instruments import Goniometer
from pipeline.simulate.leg import recruitment, rest_angle_rad, static_torque_nm
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains
from pipeline.simulate.twin import (
    TWIN_FIXED,
    TWIN_PARAMS,
    leg_key,
    leg_params,
    trial_key,
    trial_key_leg,
    twin_leg,
    twin_ramp_s,
)

__all__ = ["SourceTrial", "source_trials", "source_pairs", "surrogate_run", "surrogate_metrics",
           "trial_loss", "pair_loss", "loop_decay_per_s", "loop_penalty", "calibrate",
           "full_path_loss", "closed_loop_logs", "recorded_series", "cohort_correlations",
           "parameter_profiles", "profile_interval", "hold_torque_nm",
           "m_max_floor_nm", "reachable_torque_nm", "keeps_headroom", "acceptance_met",
           "law_by_acceptance",
           "LAW_ACCEPTANCE_SEEDS", "read_twin",
           "SELECT_BY", "SCALES", "PENALTIES", "BOUNDS", "held_out_check", "HELD_OUT_FIRST",
           "HELD_OUT_REALISATIONS", "main"]

SUR_DT_S = 0.0125
#: Seed of the surrogate's fixed force-fluctuation realisations (:func:`surrogate_force_noise`).
FORCE_NOISE_SEED = 17
#: The twin goniometer's count (the simulator's 10 bits over 270 deg) and the middle of its
#: noise range, deg.
GONIO_STEP_DEG = Goniometer.deg_per_count
GONIO_NOISE_SD_DEG = 0.165
MAX_VPP = DEFAULT_MAX_VPP  # the source's stimulator clips where the default does
PRE_ROWS_S = 1.0
POST_STIM_S = 2.0
OL_STIM_S = 5.0
REST_S = 20 * 60.0
#: Mean of the simulator's draws the surrogate cannot know: electrode skin scale, latency.
SKIN_MEAN = 0.885
LATENCY_MEAN_S = 0.0175
#: Movement-onset threshold (the recordings' max(0.5, 3 sigma) is 0.5-0.8 deg) and hold.
EMD_H_DEG = 0.6
EMD_HOLD_S = MetricsParams.emd_hold_s  # the analysis default
SETTLING_BAND = MetricsParams.settling_band
SETTLED_HOLD_S = MetricsParams.settled_hold_s
#: Residual scales of the loss: EMD s, log first passage, overshoot deg, log settling,
#: voltage rise (V, plus a relative part), correlation factor. The voltage rise's scale was
#: 2 V + 10 % until the seventh round: the search traded the rise away (median -61 % against the
#: source, the one shortfall the acceptance's intervals resolve); at a quarter of it the rise's
#: median shortfall halves and its rank follows the source on held-out seeds 2 and 3 too, at a
#: cost in first-passage and overshoot ranks (docs/simulation.md, "How much the loss's weights
#: decide"); at an eighth the loops stop reaching their targets.
SCALES = {"emd_s": 0.25, "ppm_log": 0.15, "overshoot_deg": 1.5, "settling_log": 0.25,
          "dv_abs_v": 0.5, "dv_rel": 0.025, "r": 0.03}
#: Penalty (in loss units) for a trial the source completed that never reaches its target, and
#: for a voltage that does not rise where the source's rose (both are acceptance criteria).
MISS_PENALTY = 40.0
FALL_PENALTY = 10.0
#: Penalty for a trial that reaches its target but never settles where the source's settled (TA
#: given): without it an oscillating leg pays only the capped settling residual (about 4), and
#: the search trades settling away (sustained oscillations of +-8 deg on V02 in a trial run).
UNSETTLED_PENALTY = 10.0
#: Where the source settled, the twin's loop linearised at the target (:func:`loop_decay_per_s`)
#: must let its slowest oscillating mode decay by LOOP_E_FOLDS e-folds within the source's
#: settling time; short of that it pays up to LOOP_PENALTY, in proportion (all of it when the loop
#: is unstable there). Without it the search settles for legs whose loops are unstable at the
#: operating point and hold the target only inside a limit cycle bounded by the recruitment
#: curve's saturation: 21 of the 46 trials of the fourth calibration round (ISA), wobbling
#: 2-8 deg for the whole trial where the source settled in 1-15 s.
LOOP_E_FOLDS = 2.0
LOOP_PENALTY = 40.0
#: The fixed penalties by the name ``calibrate --penalty NAME=VALUE`` overrides for one run (the
#: JSON's ``loss`` records the values the run used, and ``--merge`` refuses files that differ).
PENALTIES = {"miss": "MISS_PENALTY", "fall": "FALL_PENALTY", "unsettled": "UNSETTLED_PENALTY",
             "loop": "LOOP_PENALTY"}
#: Search aid on the surrogate only (:func:`reach_shaping`, not part of the scored loss): loss
#: units per degree by which a trial's peak stays below target + REACH_MARGIN_DEG, and per volt
#: by which its voltage rise stays below RISE_MARGIN_VPP where the source's rose. The fixed
#: penalties above are flat (every miss costs the same), so without a slope the search has no
#: direction out of a tangential approach; the margins keep the surrogate's crossings and rises
#: clear of the full simulator's force fluctuation and skin-scale draws.
REACH_SLOPE_PER_DEG = 10.0
REACH_MARGIN_DEG = 1.0
RISE_SLOPE_PER_V = 2.0
RISE_MARGIN_VPP = 1.0
#: ... and per degree by which the angle strays beyond the settling band over the last
#: SETTLE_TAIL_S of stimulation where the source settled (at most UNSETTLED_PENALTY).
SETTLE_SLOPE_PER_DEG = 2.0
SETTLE_TAIL_S = 5.0
#: ... and this where the angle passes the straight knee (:func:`straight_knee_deg`): the shank
#: model has no joint stop, and a per-trial search found an oscillating leg (test 6, no settling
#: in the source to hold it) whose shank swung 480 deg round, a log the writer then refuses.
HYPEREXTENSION_PENALTY = 40.0
#: The search aid's slopes and margins by the name ``calibrate --aid NAME=VALUE`` overrides for
#: one search (the names of the JSON's ``loss.search_aid``, which records the values used). The
#: aid is not in the scored loss, so a run searched under other values re-scores alike.
AIDS = {"reach_per_deg": "REACH_SLOPE_PER_DEG", "reach_margin_deg": "REACH_MARGIN_DEG",
        "rise_per_v": "RISE_SLOPE_PER_V", "rise_margin_vpp": "RISE_MARGIN_VPP",
        "settle_per_deg": "SETTLE_SLOPE_PER_DEG"}
#: Drop below the running maximum that ends the first peak, as a fraction of the target (the
#: analysis' ``first_peak_drop`` default, :func:`pipeline.analysis.metrics.response_metrics`).
FIRST_PEAK_DROP = MetricsParams.first_peak_drop
#: Bounds of the fitted parameters (TWIN_PARAMS order).
BOUNDS = {"m_max_nm": (4.0, 80.0), "v_span_vpp": (15.0, 300.0), "tau_act_s": (0.2, 8.0),
          "emd_s": (0.02, 0.35), "v_th_vpp": (5.0, 160.0), "b_nms": (0.5, 12.0),
          "fatigue_tau_s": (15.0, 3000.0), "fatigue_min": (0.1, 0.95)}
#: Start values (also the centre of the weak prior, log-sd PRIOR_SD).
START = {"m_max_nm": 20.0, "v_span_vpp": 120.0, "tau_act_s": 2.0, "emd_s": 0.12, "v_th_vpp": 40.0, "b_nms": 3.5,
         "fatigue_tau_s": 150.0, "fatigue_min": 0.35}
PRIOR_SD = 1.5
#: Largest fraction of the quadriceps torque the stimulator can reach on a fresh leg (the
#: recruitment curve at its clip, :func:`reachable_torque_nm`) that may hold the leg's largest
#: target: a per-leg floor on ``m_max_nm`` (:func:`m_max_floor_nm`), raised for a candidate whose
#: recruitment span or threshold leaves the clip short of ``m_max_nm`` (:meth:`_Problem.project`).
#: Without it the search made four ISA legs (V03 right, V06 left, V08 right, V11 right, the
#: source's healthy volunteer among them) hold 30 deg with 91-100 % of their full torque, on the
#: flat top of the recruitment curve where the loop gain is small (docs/simulation.md): a
#: quadriceps that FES can only just make hold 30 deg is not a volunteer's. 0.7 leaves every
#: other fitted leg of the fifth round (shares 0.07-0.65) where it was. Until 2026-12-18 the
#: share was of ``m_max_nm`` alone, and the search went round it through the span: V08 right held
#: its 30 deg with 96 % of the torque its clip reaches (m_max 9.15 N m, span 286 Vpp).
HOLD_SHARE_MAX = 0.7
#: The source's metrics, in the pipeline's names (the source's UM is the first-peak overshoot,
#: its TA the held entry into the band: docs/simulation.md, "Which overshoot and settling").
METRICS = ("emd_s", "ppm_s", "overshoot_first_peak_deg", "settling_held_s", "delta_v_vpp")
_SOURCE_COLUMNS = {"emd_s": "emd_s", "ppm_s": "ppm_s", "overshoot_first_peak_deg": "overshoot_deg",
                   "settling_held_s": "settling_s", "delta_v_vpp": "delta_v_V"}


@dataclass(frozen=True)
class SourceTrial:
    """One closed-loop trial of the source, as the twin's protocol runs it.

    Attributes
    ----------
    test : int
        Source test number.
    leg : str
        Leg key (:func:`pipeline.simulate.twin.leg_key`).
    session : int
        Index of its session in the protocol.
    kc, tc, target_deg, ratio, stim_s, ts_s : float
        Controller settings, target (deg), hamstring ratio, stimulated duration (s), log period.
    f_index : int
        Position in its session (0 = the open-loop test), for the fatigue bookkeeping.
    source : dict
        The source's metrics (:data:`METRICS`, NaN where not recorded).
    """

    test: int
    leg: str
    session: int
    kc: float
    tc: float
    target_deg: float
    ratio: float
    stim_s: float
    ts_s: float
    f_index: int
    source: dict


@lru_cache(maxsize=1)
def straight_knee_deg() -> float:
    """Angle above rest at which the twin's knee is straight (shank at theta_v = pi/2), degrees.

    The same for every twin leg: the anthropometry and elasticity that set the rest angle are
    fixed (:data:`pipeline.simulate.twin.TWIN_FIXED`); 81.4 deg.
    """
    return math.degrees(math.pi / 2 - rest_angle_rad(twin_leg(START)))


def hold_torque_nm(target_deg) -> np.ndarray:
    """Torque that holds the twin's shank ``target_deg`` above its rest angle, N m.

    The shank's anthropometry and elasticity are fixed (:data:`pipeline.simulate.twin.TWIN_FIXED`
    and the Ferrarin-Pedotti values), so this is the same for every leg; broadcasts.
    """
    leg = twin_leg(START)
    th = rest_angle_rad(leg) + np.radians(np.asarray(target_deg, float))
    return static_torque_nm(th, leg)


def reachable_torque_nm(m_max_nm, v_th_vpp, v_span_vpp, max_vpp: float = MAX_VPP):
    """Quadriceps torque of a fresh leg at the stimulator's clip, N m (broadcasts).

    The twin's recruitment (:func:`pipeline.simulate.leg.recruitment`, a cubic smoothstep from
    ``v_th_vpp`` over ``v_span_vpp``) at ``max_vpp``, times ``m_max_nm``: the most the
    stimulator can make the leg give, which is ``m_max_nm`` only when the clip lies past the
    recruitment span.
    """
    v_th = np.asarray(v_th_vpp, float)
    v_sat = v_th + np.asarray(v_span_vpp, float)
    return np.asarray(m_max_nm, float) * recruitment(max_vpp, v_th, v_sat)


def keeps_headroom(params: dict, floor_nm: float) -> bool:
    """Whether a leg's torque at the clip (:func:`reachable_torque_nm`) reaches ``floor_nm``.

    ``floor_nm`` is the leg's :func:`m_max_floor_nm`; the calibration rounds parameters to 4
    decimals, hence a relative tolerance of 1e-4.
    """
    got = reachable_torque_nm(params["m_max_nm"], params["v_th_vpp"], params["v_span_vpp"])
    return bool(got >= floor_nm * (1 - 1e-4))


def m_max_floor_nm(trials: list[SourceTrial]) -> dict[str, float]:
    """Leg key -> smallest ``m_max_nm`` the calibration allows (:data:`HOLD_SHARE_MAX`).

    The floor of a leg whose clip lies past its recruitment span; a candidate whose clip does
    not has its floor raised by :meth:`_Problem.project`.
    """
    top: dict[str, float] = {}
    for t in trials:
        top[t.leg] = max(top.get(t.leg, 0.0), t.target_deg)
    return {k: max(BOUNDS["m_max_nm"][0], float(hold_torque_nm(r)) / HOLD_SHARE_MAX)
            for k, r in top.items()}


def read_twin(path, option: str) -> dict:
    """Read a twin JSON (``calibrate --out``) given on the command line as ``option PATH``.

    Raises ValueError, in one line naming the option, the file and what was expected, when the
    file cannot be read, is not JSON, or lacks ``laws`` -> law -> ``legs`` -> leg ->
    ``params``.
    """
    where = f"{option} {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it ({exc.strerror or exc}); give a twin JSON "
                         "written by `python -m pipeline.simulate.calibrate --out`") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not JSON (line {exc.lineno}, column {exc.colno}: "
                         f"{exc.msg})") from None
    laws = doc.get("laws") if isinstance(doc, dict) else None
    if not isinstance(laws, dict) or not laws:
        raise ValueError(f"{where}: no \"laws\" object; a twin JSON holds laws -> legs -> "
                         "params (`calibrate --out`)")
    for law, fit in laws.items():
        legs = fit.get("legs") if isinstance(fit, dict) else None
        if not isinstance(legs, dict):
            raise ValueError(f"{where}: law {law!r} has no \"legs\" object")
        for key, leg in legs.items():
            if not isinstance(leg, dict) or not isinstance(leg.get("params"), dict):
                raise ValueError(f"{where}: leg {key!r} of law {law!r} has no \"params\" object")
    return doc


def _read_csv(name: str) -> list[dict]:
    text = resources.files("pipeline.simulate").joinpath(f"data/{name}").read_text(encoding="utf-8")
    return list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))


def _num(v) -> float:
    return math.nan if v in (None, "") else float(v)


def source_trials(sessions=None) -> list[SourceTrial]:
    """List the source's closed-loop trials in protocol order (default protocol: souza2019)."""
    from pipeline.simulate.cohorts import souza2019_protocol

    rows = {int(r["test"]): r for r in _read_csv("souza2019_tests.csv")}
    if sessions is None:  # the protocol only: any legs will do
        sessions = souza2019_protocol(law="ip", legs=defaultdict(lambda: dict(START)))
    out = []
    for si, s in enumerate(sessions):
        for fi, tr in enumerate(s.trials):
            if tr.kind != "closed_loop":
                continue
            row = rows[tr.source_test]
            out.append(SourceTrial(
                test=tr.source_test, leg=leg_key(s.volunteer_no, s.side), session=si, kc=tr.kc,
                tc=tr.tc, target_deg=tr.target_deg, ratio=tr.ratio, stim_s=tr.stim_s,
                ts_s=s.log_period_s, f_index=fi,
                source={m: _num(row[c]) for m, c in _SOURCE_COLUMNS.items()}))
    return out


def with_own_legs(trials: list[SourceTrial]) -> list[SourceTrial]:
    """Return the same trials, each on a leg of its own (``leg`` := :func:`trial_key`).

    What :func:`calibrate` searches with ``per_trial=True``: every trial gets the eight
    parameters of a leg to itself, so the fit measures what the model class can do trial by
    trial, free of the compromise between a leg's trials.
    """
    return [replace(t, leg=trial_key(t.leg, t.test)) for t in trials]


def param_key(trial: SourceTrial, legs: dict) -> str:
    """Key of the parameters ``trial`` runs in ``legs``: its own (:func:`trial_key`) or its leg's."""
    own = trial_key(trial.leg, trial.test)
    return own if own in legs else trial.leg


def on_param_keys(trials: list[SourceTrial], legs: dict) -> list[SourceTrial]:
    """Return the same trials, each on the key whose parameters it runs in ``legs`` (:func:`param_key`)."""
    return [replace(t, leg=param_key(t, legs)) for t in trials]


def source_pairs() -> list[tuple[int, int, float]]:
    """List the source's within-leg correlation factors: (test_a, test_b, r)."""
    return [(int(r["test_a"]), int(r["test_b"]), float(r["correlation"]))
            for r in _read_csv("souza2019_correlations.csv")]


def surrogate_force_noise(n_steps: int, dt_s: float, test: int,
                          realisation: int = 0) -> np.ndarray:
    """One fixed realisation of the twin's force fluctuation for a source test, shape (n_steps,).

    The full simulator's Ornstein-Uhlenbeck fluctuation (:data:`TWIN_FIXED` ``force_cv``,
    ``force_tau_s``) at the surrogate's step, drawn from a seed of the test number: every
    candidate of a test meets the same realisation (common random numbers), so candidates are
    compared on the same disturbance, and a leg whose settling or voltage rise only holds
    without it is seen as the full path sees it. ``realisation`` > 0 draws further fixed
    realisations (``_Problem(realisations=...)``); 0 is the one every calibration has used.
    """
    from pipeline.simulate.instruments import force_fluctuation

    key = [FORCE_NOISE_SEED, int(test)] + ([0, int(realisation)] if realisation else [])
    rng = np.random.default_rng(key)
    return force_fluctuation(n_steps, dt_s, sd=TWIN_FIXED["force_cv"],
                             tau_s=TWIN_FIXED["force_tau_s"], rng=rng)


def surrogate_gonio_noise(n_rows: int, test: int, realisation: int = 0) -> np.ndarray:
    """One fixed realisation of what the controller's goniometer adds, degrees, shape (n_rows,).

    The mount offset within a count (uniform over one count) plus white noise of
    GONIO_NOISE_SD_DEG (the middle of the cohort's 0.08-0.25 deg), from a seed of the test
    number; :func:`surrogate_run` quantises the sum to GONIO_STEP_DEG as the full simulator's
    controller reads it. ``realisation`` as :func:`surrogate_force_noise`'s.
    """
    key = [FORCE_NOISE_SEED, int(test), 1] + ([int(realisation)] if realisation else [])
    rng = np.random.default_rng(key)
    return rng.uniform(0.0, GONIO_STEP_DEG) + rng.normal(0.0, GONIO_NOISE_SD_DEG, n_rows)


def surrogate_run(cols: dict, law: str, force_noise: np.ndarray | None = None,
                  gonio_noise: np.ndarray | None = None,
                  ramp_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop trials, one per column, on their log rows from onset (no instrument noise).

    Parameters
    ----------
    cols : dict of ndarray, each of shape (n,)
        Leg parameters (:data:`TWIN_PARAMS`), ``kc, tc, target_deg, ratio, ts_s, n_stim, f0``;
        every column of one call must share ``ts_s``; with ``force_noise``, ``noise_id`` (int).
    law : str
        Control law (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`).
    force_noise : ndarray of shape (n_steps, n_ids), optional
        Relative force fluctuation per surrogate step (:func:`surrogate_force_noise`), column
        ``noise_id`` of it for each trial column; the agonist torque is ``drive * (1 + noise)``
        as in the full simulator. None: noise-free.
    gonio_noise : ndarray of shape (n_rows, n_ids), optional
        What the goniometer adds to the angle the controller reads, degrees
        (:func:`surrogate_gonio_noise`), column ``noise_id``; the reading is quantised to
        GONIO_STEP_DEG and taken relative to the onset row, as the full simulator's controller
        reads it. None: the controller reads the true angle.
    ramp_s : float, optional
        The pulse generator's start ramp, s: the amplitude is the held output times
        ``min(t / ramp_s, 1)``; default the package twin's (:func:`pipeline.simulate.twin.twin_ramp_s`).

    Returns
    -------
    angle_deg, out_vpp : ndarray of shape (n_rows, n)
        Angle above rest at each row (row 0 = onset) and the stimulator output, Vpp; rows run to
        the longest ``n_stim`` plus the 2 s after stimulation.
    """
    ramp = twin_ramp_s() if ramp_s is None else float(ramp_s)
    ts = float(cols["ts_s"][0])
    n_sub = int(round(ts / SUR_DT_S))
    dt = ts / n_sub
    noise_id = cols["noise_id"].astype(np.int64) if "noise_id" in cols else None
    n = cols["kc"].shape[0]
    n_stim = cols["n_stim"].astype(np.int64)
    n_rows = int(n_stim.max() + round(POST_STIM_S / ts))
    ki, kp, b = law_gains(cols["kc"], cols["tc"], law)
    r = cols["target_deg"]
    leg = twin_leg(START)
    rest = rest_angle_rad(leg)
    mgl, lam, e = leg.mgl_nm, leg.lam_eff_nm, leg.e_per_rad
    varpi_v = leg.varpi_rad - math.pi / 2
    inv_j = 1.0 / leg.j_kgm2
    m_max, v_th = cols["m_max_nm"], cols["v_th_vpp"]
    span = cols["v_span_vpp"]
    alpha = np.exp(-dt / cols["tau_act_s"])
    c_ham = TWIN_FIXED["c_ham_nm_per_vpp"] * cols["ratio"]
    b_damp, b_cc = cols["b_nms"], TWIN_FIXED["b_cc_s_per_rad"]
    fmin, f0, ftau = cols["fatigue_min"], cols["f0"], cols["fatigue_tau_s"]
    delay = np.round((cols["emd_s"] + LATENCY_MEAN_S) / dt).astype(np.int64)
    n_buf = int(delay.max()) + 2
    buf_q, buf_h = np.zeros((n_buf, n)), np.zeros((n_buf, n))
    idx = np.arange(n)
    theta, omega = np.full(n, rest), np.zeros(n)
    m_q, m_h = np.zeros(n), np.zeros(n)
    angle = np.zeros((n_rows, n))
    out = np.zeros((n_rows, n))
    u = np.zeros(n)
    y_prev = np.zeros(n)
    slot = 0
    for k in range(n_rows):
        y = np.degrees(theta - rest)
        angle[k] = y
        if gonio_noise is not None:
            g = gonio_noise[min(k, gonio_noise.shape[0] - 1), noise_id]
            g0 = np.round(gonio_noise[0, noise_id] / GONIO_STEP_DEG)
            y = (np.round((y + g) / GONIO_STEP_DEG) - g0) * GONIO_STEP_DEG
        on = k < n_stim
        if k == 0:
            u = ki * ts / 2 * r + kp * b * r  # the setpoint steps from 0 at onset
        else:
            u = u + ki * ts / 2 * (2 * r - y - y_prev) - kp * (y - y_prev)
        if law == "ip" and k == 0:
            u = ki * ts * r  # the printed law's first row (engine: r_prev = r)
        u = np.where(on, u, 0.0)
        y_prev = y
        held = np.clip(u, 0.0, MAX_VPP)
        out[k] = held * min(k * ts / ramp, 1.0) * on
        for j in range(n_sub):
            t = k * ts + j * dt
            amp = held * min(t / ramp, 1.0) * on
            x = np.clip((amp - v_th) / span, 0.0, 1.0)
            fat = fmin + (f0 - fmin) * np.exp(-t / ftau)
            drive = m_max * fat * x * x * (3.0 - 2.0 * x)
            if force_noise is not None and slot < force_noise.shape[0]:
                drive = drive * (1.0 + force_noise[slot, noise_id])
            buf_q[slot % n_buf] = drive
            buf_h[slot % n_buf] = c_ham * amp
            read = (slot - delay) % n_buf
            ok = slot >= delay
            dq = np.where(ok, buf_q[read, idx], 0.0)
            dh = np.where(ok, buf_h[read, idx], 0.0)
            m_q = dq + (m_q - dq) * alpha
            m_h = dh + (m_h - dh) * alpha
            acc = (m_q - m_h - mgl * np.sin(theta) - lam * np.exp(-e * theta) * (theta - varpi_v)
                   ) * inv_j
            omega = (omega + dt * acc) / (1.0 + dt * (b_damp + b_cc * m_h) * inv_j)
            theta = theta + dt * omega
            slot += 1
    return angle, out


def loop_decay_per_s(cols: dict, law: str) -> np.ndarray:
    """Decay rate of the slowest oscillating or unstable mode of each trial's loop at its target, 1/s.

    The leg is linearised at ``target_deg`` above rest with the trial's start fatigue ``f0``
    (the equilibrium voltage solved on the recruitment curve, its slope, the shank's stiffness
    and damping there, as :func:`pipeline.simulate.leg.linearise` does for one leg); the loop is
    that plant, the physiological delay plus the mean stimulator latency plus half a log period
    (the controller's hold) as a (2, 2) Pade approximant, and the law's PI
    (:func:`pipeline.simulate.stimulator.law_gains`). Returned is ``-max Re(p)`` over the
    closed-loop poles that oscillate or lie in the right half plane: negative for a loop that is
    unstable at its operating point (its trial can only hold the target inside a limit cycle
    that the recruitment curve's saturation bounds), small for one that rings; real stable poles
    are left out (the slow pole beside the PI zero carries little of the response). NaN where the
    leg cannot hold the target below saturation.

    Parameters
    ----------
    cols : dict of ndarray, each of shape (n,)
        :func:`surrogate_run`'s columns (leg parameters, ``kc, tc, target_deg, ratio, ts_s, f0``).
    law : str
        Control law.
    """
    from pipeline.simulate.leg import recruitment, recruitment_slope, static_stiffness

    leg = twin_leg(START)  # the surrogate's fixed anthropometry and elasticity
    need = hold_torque_nm(cols["target_deg"])
    stiff = static_stiffness(rest_angle_rad(leg) + np.radians(cols["target_deg"]), leg)
    m = cols["m_max_nm"] * cols["f0"]
    v_th = cols["v_th_vpp"]
    v_sat = v_th + cols["v_span_vpp"]
    c_ham = TWIN_FIXED["c_ham_nm_per_vpp"] * cols["ratio"]

    def resid(v):
        return m * recruitment(v, v_th, v_sat) - c_ham * v - need

    # equilibrium_vpp for every column at once: bisection, the active torque rising
    # monotonically on [v_th, v_sat]
    lo, hi = v_th.copy(), v_sat.copy()
    reachable = resid(hi) >= 0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        up = resid(mid) < 0
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    v_eq = 0.5 * (lo + hi)
    # torque per Vpp at the operating point, N m/Vpp; in degrees, so that over the shank's
    # J s^2 + b s + k (N m/rad) the plant is in deg/Vpp
    gain = np.degrees(m * recruitment_slope(v_eq, v_th, v_sat) - c_ham)
    damp = cols["b_nms"] + TWIN_FIXED["b_cc_s_per_rad"] * c_ham * v_eq
    tau = cols["tau_act_s"]
    d = cols["emd_s"] + LATENCY_MEAN_S + 0.5 * cols["ts_s"]
    ki, kp, _b = law_gains(cols["kc"], cols["tc"], law)
    n = d.shape[0]
    # polynomials in s, highest power first, one row per column
    pade_num = np.stack([d * d / 12.0, -d / 2.0, np.ones(n)], axis=1)
    pade_den = np.stack([d * d / 12.0, d / 2.0, np.ones(n)], axis=1)
    act = np.stack([tau, np.ones(n)], axis=1)
    shank = np.stack([np.full(n, leg.j_kgm2), damp, stiff], axis=1)
    integ = np.stack([np.ones(n), np.zeros(n)], axis=1)
    ctrl = np.stack([kp * np.ones(n), ki * np.ones(n)], axis=1)

    def mul(a, b):
        out = np.zeros((n, a.shape[1] + b.shape[1] - 1))
        for i in range(a.shape[1]):
            out[:, i:i + b.shape[1]] += a[:, i:i + 1] * b
        return out

    open_den = mul(mul(mul(integ, act), shank), pade_den)  # degree 6
    loop_num = mul(ctrl, pade_num) * gain[:, None]  # degree 3
    char = open_den.copy()
    char[:, -loop_num.shape[1]:] += loop_num
    comp = np.zeros((n, 6, 6))
    comp[:, 0, :] = -char[:, 1:] / char[:, :1]
    comp[:, np.arange(1, 6), np.arange(5)] = 1.0
    poles = np.linalg.eigvals(comp)
    counted = (np.abs(poles.imag) > 1e-9) | (poles.real > 0)
    worst = np.where(counted, poles.real, -np.inf).max(axis=1)
    return np.where(reachable, -worst, np.nan)


def _first_up(t, y, level, valid):
    """Interpolated first time y >= level within the valid rows (NaN if never), per column."""
    hit = (y >= (level[None, :] if np.ndim(level) else level)) & valid
    any_hit = hit.any(axis=0)
    i = np.argmax(hit, axis=0)
    cols = np.arange(y.shape[1])
    i0 = np.maximum(i - 1, 0)
    y1, y0 = y[i, cols], y[i0, cols]
    lv = np.broadcast_to(np.asarray(level, float).ravel() if np.ndim(level) else level, y1.shape)
    frac = np.where((i > 0) & (y1 > y0), (lv - y0) / np.where(y1 > y0, y1 - y0, 1.0), 1.0)
    tt = t[i0] + np.clip(frac, 0.0, 1.0) * (t[i] - t[i0])
    return np.where(any_hit, np.where(i == 0, t[0], tt), np.nan)


def surrogate_metrics(angle: np.ndarray, out: np.ndarray, cols: dict) -> dict:
    """Compute the five source metrics of :func:`surrogate_run`'s columns (NaN where undefined).

    Definitions of :func:`pipeline.analysis.metrics.response_metrics` on the row grid: EMD at
    EMD_H_DEG held EMD_HOLD_S, first passage, first-peak overshoot after it (FIRST_PEAK_DROP),
    held entry into the 5 % band (the start of its first stay of SETTLED_HOLD_S; NaN when it never
    stays that long) and the final entry, ``settling_s`` (NaN when outside at the end of
    stimulation; not scored), and the measured rise of the electrode voltage
    (SKIN_MEAN times the output) from the row held at the first passage to the last stimulated row;
    also ``peak_deg``, the largest angle within stimulation, and ``stray_deg``, how far the angle
    strays beyond the settling band over the last SETTLE_TAIL_S of it (:func:`reach_shaping`).
    """
    ts = float(cols["ts_s"][0])
    n_rows, n = angle.shape
    t = np.arange(n_rows) * ts
    n_stim = cols["n_stim"].astype(np.int64)
    valid = np.arange(n_rows)[:, None] < n_stim[None, :]
    target = cols["target_deg"]
    ci = np.arange(n)
    ppm = _first_up(t, angle, target, valid)
    # EMD: first row above threshold whose next `hold` rows stay above; interpolated crossing.
    above = (angle > EMD_H_DEG) & valid
    hold = int(math.ceil(EMD_HOLD_S / ts - 1e-9))
    held = above.copy()
    for s in range(1, hold + 1):
        nxt = np.zeros_like(above)
        nxt[:-s] = above[s:]
        held &= nxt | ~valid  # the end of stimulation ends the hold test
    i = np.argmax(held, axis=0)
    found = held.any(axis=0)
    i0 = np.maximum(i - 1, 0)
    y1, y0 = angle[i, ci], angle[i0, ci]
    frac = np.clip((EMD_H_DEG - y0) / np.where(y1 > y0, y1 - y0, 1.0), 0.0, 1.0)
    emd = np.where(found, np.where(i == 0, 0.0, t[i0] + frac * ts), np.nan)
    # first-peak overshoot after the first passage, within stimulation: the running maximum up
    # to the first row FIRST_PEAK_DROP * target below it (else the maximum of all rows)
    after = valid & (t[:, None] >= np.nan_to_num(ppm, nan=np.inf)[None, :])
    running = np.maximum.accumulate(np.where(after, angle, -np.inf), axis=0)
    fallen = after & (angle <= running - FIRST_PEAK_DROP * target[None, :])
    end = np.where(fallen.any(axis=0), np.argmax(fallen, axis=0), n_stim - 1)
    over = np.where(np.isfinite(ppm), np.maximum(running[end, ci] - target, 0.0), np.nan)
    peak = np.where(valid, angle, -np.inf).max(axis=0)
    tail = valid & (np.arange(n_rows)[:, None] >= (n_stim - round(SETTLE_TAIL_S / ts))[None, :])
    stray = np.where(tail, np.abs(angle - target[None, :]), 0.0).max(axis=0) - SETTLING_BAND * target
    # settling, held entry (the source's TA)
    half = SETTLING_BAND * target
    err = angle - target[None, :]
    inside = (np.abs(err) <= half[None, :]) & valid
    last = n_stim - 1
    settle = _held_entry(t, ts, err, inside, half, n_stim)
    # settling, final entry: the last entry into the band, if inside at the last stimulated row
    outside = ~inside & valid
    lo = np.where(outside.any(axis=0), n_rows - 1 - np.argmax(outside[::-1], axis=0), -1)
    e0 = err[np.maximum(lo, 0), ci]
    frac = _edge_fraction(e0, err[np.minimum(lo + 1, n_rows - 1), ci], half, e0)
    final = np.where(lo < 0, 0.0, t[np.maximum(lo, 0)] + frac * ts)
    final = np.where(inside[last, ci], final, np.nan)
    # measured voltage rise
    k_ppm = np.clip(np.floor(np.nan_to_num(ppm, nan=0.0) / ts + 1e-9).astype(np.int64), 0, n_rows - 1)
    dv = SKIN_MEAN * (out[last, ci] - out[k_ppm, ci])
    dv = np.where(np.isfinite(ppm), dv, np.nan)
    return {"emd_s": emd, "ppm_s": ppm, "overshoot_first_peak_deg": over, "settling_held_s": settle,
            "settling_s": final, "delta_v_vpp": dv, "peak_deg": peak, "stray_deg": stray}


def _edge_fraction(a, b, half, outside) -> np.ndarray:
    """Fraction of the row step from error ``a`` to ``b`` at which it crosses the band's edge.

    The edge is +half or -half on the side of ``outside``, the step's value outside the band
    (``a`` for an entry, ``b`` for an exit); clipped to [0, 1], 1 on a flat step.
    """
    edge = np.where(outside > half, half, -half)
    return np.clip((edge - a) / np.where(b != a, b - a, 1.0), 0.0, 1.0)


def _held_entry(t, ts, err, inside, half, n_stim) -> np.ndarray:
    """Start of each column's first stay in the band lasting SETTLED_HOLD_S, s (NaN: none).

    :func:`pipeline.analysis.metrics.response_metrics`' ``settling_held_s`` on the row grid: a
    stay runs from its interpolated entry to its interpolated exit, or to the last stimulated row
    where it lasts to the end of stimulation, and counts if that is at least SETTLED_HOLD_S (a
    count of rows in the band would admit a stay up to one row shorter). ``inside`` is False
    from each column's ``n_stim`` on.
    """
    n_rows, n = inside.shape
    before = np.zeros_like(inside)
    before[1:] = inside[:-1]
    after = np.zeros_like(inside)
    after[:-1] = inside[1:]
    # the runs of in-band rows, column by column in row order: first and last rows pair up
    col, s = np.nonzero((inside & ~before).T)
    _, e = np.nonzero((inside & ~after).T)
    h = half[col]
    e0 = err[np.maximum(s - 1, 0), col]
    t_in = np.where(s == 0, t[0],
                    t[np.maximum(s - 1, 0)] + _edge_fraction(e0, err[s, col], h, e0) * ts)
    x1 = err[np.minimum(e + 1, n_rows - 1), col]
    t_out = np.where(e >= n_stim[col] - 1, t[e],
                     t[e] + _edge_fraction(err[e, col], x1, h, x1) * ts)
    held = t_out - t_in >= SETTLED_HOLD_S - 1e-9
    settle = np.full(n, np.nan)
    first_col, first = np.unique(col[held], return_index=True)
    settle[first_col] = t_in[held][first]
    return settle


def _rho(z):
    return 2.0 * (np.sqrt(1.0 + z * z) - 1.0)


def trial_loss(sim: dict, src: dict) -> np.ndarray:
    """Robust loss per trial: soft-L1 of each scaled metric residual, plus the miss penalty.

    Parameters
    ----------
    sim, src : dict of ndarray
        Simulated and source metrics (:data:`METRICS`), broadcastable arrays; NaN = undefined.
    """
    total = 0.0
    parts = {
        "emd_s": (sim["emd_s"] - src["emd_s"]) / SCALES["emd_s"],
        "ppm_s": (np.log(np.maximum(sim["ppm_s"], 0.05)) - np.log(np.maximum(src["ppm_s"], 0.05)))
        / SCALES["ppm_log"],
        "overshoot_first_peak_deg": (sim["overshoot_first_peak_deg"]
                                     - src["overshoot_first_peak_deg"]) / SCALES["overshoot_deg"],
        "settling_held_s": (np.log(np.maximum(sim["settling_held_s"], 0.3))
                            - np.log(np.maximum(src["settling_held_s"], 0.3)))
        / SCALES["settling_log"],
        "delta_v_vpp": (sim["delta_v_vpp"] - src["delta_v_vpp"])
        / (SCALES["dv_abs_v"] + SCALES["dv_rel"] * np.abs(src["delta_v_vpp"])),
    }
    for name, z in parts.items():
        known = np.isfinite(src[name])
        # A metric the source has but the twin cannot measure costs as much as a 3-scale miss.
        total = total + np.where(known, np.where(np.isfinite(z), _rho(z), _rho(3.0)), 0.0)
    missed = np.isfinite(src["ppm_s"]) & ~np.isfinite(sim["ppm_s"])
    falls = (src["delta_v_vpp"] > 0) & np.isfinite(sim["delta_v_vpp"]) & ~(sim["delta_v_vpp"] > 0)
    unsettled = (np.isfinite(src["settling_held_s"]) & np.isfinite(sim["ppm_s"])
                 & ~np.isfinite(sim["settling_held_s"]))
    return (total + np.where(missed, MISS_PENALTY, 0.0) + np.where(falls, FALL_PENALTY, 0.0)
            + np.where(unsettled, UNSETTLED_PENALTY, 0.0)
            + loop_penalty(sim["loop_decay_per_s"], src["settling_held_s"]))


def loop_penalty(decay_per_s, source_settling_s) -> np.ndarray:
    """Penalty for a loop that cannot settle where the source did (:data:`LOOP_E_FOLDS`).

    ``LOOP_PENALTY * clip(1 - decay * TA / LOOP_E_FOLDS, 0, 1)`` where the source gives a settling
    time TA; all of ``LOOP_PENALTY`` there when the leg cannot hold the target at all (decay NaN:
    such a leg crosses the target only on its way up or on the force fluctuation's peaks, and a
    search without this term found legs just too weak to hold it, whose loops have no gain at
    the saturated operating point); zero where the source did not settle.
    """
    decay = np.asarray(decay_per_s, float)
    ta = np.asarray(source_settling_s, float)
    held = np.isfinite(decay)
    folds = np.where(held, decay, 0.0) * np.where(np.isfinite(ta), ta, 0.0)
    short = np.where(held, np.clip(1.0 - folds / LOOP_E_FOLDS, 0.0, 1.0), 1.0)
    return np.where(np.isfinite(ta), LOOP_PENALTY * short, 0.0)


def reach_shaping(sim: dict, src: dict, target_deg) -> np.ndarray:
    """Search aid on the surrogate: a slope towards reaching the target and a voltage rise.

    ``REACH_SLOPE_PER_DEG`` per degree by which ``sim["peak_deg"]`` stays below
    ``target_deg + REACH_MARGIN_DEG`` where the source reached its target, and
    ``RISE_SLOPE_PER_V`` per volt by which the rise stays below ``RISE_MARGIN_VPP`` (at most
    ``FALL_PENALTY``) where the source's voltage rose, and ``SETTLE_SLOPE_PER_DEG`` per degree of
    ``sim["stray_deg"]`` (at most ``UNSETTLED_PENALTY``) where the source settled, and
    ``HYPEREXTENSION_PENALTY`` where the peak passes the straight knee. Zero for a trial
    that clears the margins, settles and keeps its knee bent;
    not part of :func:`trial_loss`, so the surrogate's and the full path's losses stay one measure.
    """
    short = np.maximum(np.asarray(target_deg, float) + REACH_MARGIN_DEG - sim["peak_deg"], 0.0)
    reach = np.where(np.isfinite(src["ppm_s"]), REACH_SLOPE_PER_DEG * short, 0.0)
    low = np.clip(RISE_MARGIN_VPP - np.nan_to_num(sim["delta_v_vpp"], nan=RISE_MARGIN_VPP), 0.0,
                  FALL_PENALTY / RISE_SLOPE_PER_V)
    rise = np.where(src["delta_v_vpp"] > 0, RISE_SLOPE_PER_V * low, 0.0)
    stray = np.clip(SETTLE_SLOPE_PER_DEG * np.nan_to_num(sim["stray_deg"], nan=0.0), 0.0,
                    UNSETTLED_PENALTY)
    settle = np.where(np.isfinite(src["settling_held_s"]), stray, 0.0)
    bent_back = np.where(sim["peak_deg"] > straight_knee_deg(), HYPEREXTENSION_PENALTY, 0.0)
    return reach + rise + settle + bent_back


def pair_loss(r_sim, r_src) -> np.ndarray:
    """Soft-L1 of the correlation factor residual (undefined r costs as a 3-scale miss)."""
    z = (np.asarray(r_sim, float) - r_src) / SCALES["r"]
    return np.where(np.isfinite(z), _rho(z), _rho(3.0))


def _pearson_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    return np.where(den > 0, (a * b).sum(axis=0) / np.where(den > 0, den, 1.0), np.nan)


def _prior(z: np.ndarray) -> np.ndarray:
    """Weak log-normal prior, z = log(params / START), shape (..., n_params)."""
    return 0.5 * ((z / PRIOR_SD) ** 2).sum(axis=-1)


class _Problem:
    """All legs' trials, the columns of a population batch and the loss per (leg, candidate).

    ``ramp_s`` is the pulse generator's start ramp the trials run with (None: the package
    twin's, :func:`pipeline.simulate.twin.twin_ramp_s`). The candidates run under the
    ``realisations`` draws of the surrogate's noise numbered from ``first_realisation``
    (:func:`surrogate_force_noise`; a search uses 0 onwards, :func:`held_out_check` draws no
    search has seen).
    """

    def __init__(self, trials: list[SourceTrial], pairs, law: str, ramp_s: float | None = None,
                 realisations: int = 1, first_realisation: int = 0):
        if realisations < 1:
            raise ValueError(f"realisations must be >= 1, got {realisations}")
        if first_realisation < 0:
            raise ValueError(f"first_realisation must be >= 0, got {first_realisation}")
        self.realisations = int(realisations)
        self.first_realisation = int(first_realisation)
        self.trials = trials
        self.law = law
        self.ramp_s = twin_ramp_s() if ramp_s is None else float(ramp_s)
        self.legs = sorted({t.leg for t in trials})
        self.by_test = {t.test: t for t in trials}
        self.pairs = [(a, b, r) for a, b, r in pairs if a in self.by_test and b in self.by_test]
        # per-leg bounds, shape (n_legs, n_params): BOUNDS, with m_max_nm's floor per leg
        floor = m_max_floor_nm(trials)
        lo = np.tile(np.log([BOUNDS[k][0] for k in TWIN_PARAMS]), (len(self.legs), 1))
        lo[:, TWIN_PARAMS.index("m_max_nm")] = np.log([floor[k] for k in self.legs])
        self.lo = lo
        self.hi = np.tile(np.log([BOUNDS[k][1] for k in TWIN_PARAMS]), (len(self.legs), 1))
        self.start = np.log([START[k] for k in TWIN_PARAMS])
        #: Per realisation, test -> angle series of shape (n, 1); or None. Set (per-trial
        #: search), a pair's correlation factor is charged to each of its trials against the
        #: other's reference series, so that each trial's loss stays a function of its own
        #: parameters.
        self.ref_series: list[dict] | None = None

    def project(self, logp: np.ndarray) -> np.ndarray:
        """Return candidates (n_legs, ..., n_params) with ``m_max_nm`` raised to the headroom.

        Each leg's largest target may take at most :data:`HOLD_SHARE_MAX` of the torque the
        stimulator can reach (:func:`reachable_torque_nm`): ``m_max_nm`` is raised to
        ``floor / recruitment(clip)`` where that is above it (at most its upper bound; a leg
        whose threshold lies past the clip keeps the bound and cannot hold its target).
        """
        out = np.array(logp, float)
        j_m, j_th, j_sp = (TWIN_PARAMS.index(k) for k in ("m_max_nm", "v_th_vpp", "v_span_vpp"))
        share = reachable_torque_nm(1.0, np.exp(out[..., j_th]), np.exp(out[..., j_sp]))
        lo = self.lo[:, j_m].reshape((-1,) + (1,) * (out.ndim - 2))
        with np.errstate(divide="ignore"):
            need = lo - np.log(share)
        out[..., j_m] = np.minimum(np.maximum(out[..., j_m], need),
                                   self.hi[:, j_m].reshape(lo.shape))
        return out

    def evaluate(self, logp: np.ndarray) -> tuple[np.ndarray, dict]:
        """Loss per leg and candidate, logp of shape (n_legs, pop, n_params).

        With ``realisations`` > 1 the trials run under that many realisations of the surrogate's
        force fluctuation and goniometer noise, and the loss and search aid are their means;
        ``metrics``, ``series``, ``trial_loss`` and ``pair_loss`` are the first realisation's
        (``first_realisation``: 0, the one a single-realisation search runs),
        ``series_by_realisation`` every realisation's.
        """
        pop = logp.shape[1]
        params = np.exp(logp)
        leg_i = {k: i for i, k in enumerate(self.legs)}
        li = np.array([leg_i[t.leg] for t in self.trials])
        p = params[li]  # (n_trials, pop, n_params)
        f0 = self._f0(p[..., TWIN_PARAMS.index("fatigue_tau_s")],
                      p[..., TWIN_PARAMS.index("fatigue_min")])
        src = {m: np.array([t.source[m] for t in self.trials])[:, None] for m in METRICS}
        target = np.array([t.target_deg for t in self.trials])[:, None]
        loss = np.zeros((len(self.legs), pop))
        shaping = np.zeros_like(loss)
        every = []
        for n_real in range(self.realisations):
            series, metrics = self._simulate(p, f0, self.first_realisation + n_real)
            per_trial = trial_loss(metrics, src)
            np.add.at(loss, li, per_trial)
            np.add.at(shaping, li, reach_shaping(metrics, src, target))
            per_pair = []
            for a, b, r in self.pairs:
                ya, yb = series[a], series[b]
                m = min(ya.shape[0], yb.shape[0])
                if self.ref_series is None:
                    pl = pair_loss(_pearson_cols(ya[:m], yb[:m]), r)
                    loss[leg_i[self.by_test[a].leg]] += pl
                else:
                    ra, rb = self.ref_series[n_real][a], self.ref_series[n_real][b]
                    pl = pair_loss(_pearson_cols(ya[:m], rb[:m]), r)
                    loss[leg_i[self.by_test[a].leg]] += pl
                    loss[leg_i[self.by_test[b].leg]] += pair_loss(
                        _pearson_cols(ra[:m], yb[:m]), r)
                per_pair.append(pl)
            every.append(series)
            if n_real == 0:
                first = {"metrics": metrics, "series": series, "trial_loss": per_trial,
                         "pair_loss": per_pair}
        loss /= self.realisations
        shaping /= self.realisations
        loss += _prior(logp - self.start)
        return loss, {**first, "shaping": shaping, "series_by_realisation": every}

    def _f0(self, ftau: np.ndarray, fmin: np.ndarray) -> np.ndarray:
        """Fatigue at the start of each trial, shape (n_trials, pop).

        Every earlier stimulation of the trial's session (the open-loop test's OL_STIM_S, then
        each earlier trial's ``stim_s``) fatigues the trial's own leg, and the rest recovers it.
        A leg's trials carry the fatigue on from one to the next; a trial on a leg of its own
        (``calibrate(per_trial=True)``) runs the session's earlier stimulations afresh on its
        own parameters, so that its loss is a function of them alone: an approximation (the
        full simulator runs each stimulation on the leg of the trial it belongs to; after 20 min
        of rest the start fatigue differs by 0.16 of the difference in the end fatigue).
        """
        out = np.empty_like(ftau)
        rec = TWIN_FIXED["recovery_tau_s"]
        stim_s = defaultdict(lambda: {0: OL_STIM_S})  # session -> f_index -> stimulated s
        for tr in self.trials:
            stim_s[tr.session][tr.f_index] = tr.stim_s
        # keyed by leg too: a trial carries on only from an earlier trial of its own leg (one
        # keyed by the session alone made a per-trial candidate's start fatigue depend on the
        # candidate of the same population column of the session's previous trial)
        prev: dict[tuple[int, str], tuple[int, np.ndarray]] = {}
        for i, tr in enumerate(self.trials):
            f_idx, f = prev.get((tr.session, tr.leg), (0, np.ones(ftau.shape[1])))
            while f_idx < tr.f_index:
                last_s = stim_s[tr.session][f_idx]
                f_end = fmin[i] + (f - fmin[i]) * np.exp(-last_s / ftau[i])
                f = 1.0 - (1.0 - f_end) * math.exp(-REST_S / rec)
                f_idx += 1
            out[i] = f
            prev[tr.session, tr.leg] = (f_idx, f)
        return out

    def _simulate(self, p: np.ndarray, f0: np.ndarray, realisation: int = 0):
        """Run every (trial, candidate) column, grouped by log period and duration class."""
        n_tr, pop, _ = p.shape
        groups: dict[tuple, list[int]] = {}
        for i, tr in enumerate(self.trials):
            groups.setdefault((tr.ts_s, tr.stim_s > 35.0), []).append(i)
        metrics = {m: np.full((n_tr, pop), np.nan)
                   for m in (*METRICS, "peak_deg", "stray_deg", "loop_decay_per_s")}
        series = {}
        for (ts, _long), rows in groups.items():
            sel = np.array(rows)
            cols = {k: p[sel, :, j].ravel() for j, k in enumerate(TWIN_PARAMS)}
            for name in ("kc", "tc", "target_deg", "ratio"):
                cols[name] = np.repeat([getattr(self.trials[i], name) for i in rows], pop)
            cols["ts_s"] = np.full(sel.size * pop, ts)
            cols["n_stim"] = np.repeat([round(self.trials[i].stim_s / ts) for i in rows], pop)
            cols["f0"] = f0[sel].ravel()
            cols["noise_id"] = np.repeat(np.arange(sel.size), pop)
            n_sub = int(round(ts / SUR_DT_S))
            n_steps = (int(cols["n_stim"].max()) + round(POST_STIM_S / ts)) * n_sub
            noise = np.stack([surrogate_force_noise(n_steps, ts / n_sub, self.trials[i].test,
                                                    realisation) for i in rows], axis=1)
            gonio = np.stack([surrogate_gonio_noise(n_steps // n_sub, self.trials[i].test,
                                                    realisation) for i in rows], axis=1)
            angle, out = surrogate_run(cols, self.law, noise, gonio, ramp_s=self.ramp_s)
            m = surrogate_metrics(angle, out, cols)
            m["loop_decay_per_s"] = loop_decay_per_s(cols, self.law)
            for name in metrics:
                metrics[name][sel] = m[name].reshape(sel.size, pop)
            n_post = round(POST_STIM_S / ts)
            for gi, i in enumerate(rows):
                n_keep = round(self.trials[i].stim_s / ts) + n_post
                # 0.1 s grid for every trial: the coarser period of the cohort's sessions
                stride = max(1, round(0.1 / ts))
                series[self.trials[i].test] = angle[:n_keep:stride, gi * pop:(gi + 1) * pop]
        return series, metrics


def _explore(prob: _Problem, n: int, rng, chunk: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Best of ``n`` candidates per leg drawn log-uniformly within the bounds (loss plus aid)."""
    n_legs, n_par = len(prob.legs), len(TWIN_PARAMS)
    best = np.zeros((n_legs, n_par))
    best_loss = np.full(n_legs, np.inf)
    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        lo, hi = prob.lo[:, None, :], prob.hi[:, None, :]
        z = prob.project(lo + (hi - lo) * rng.random((n_legs, m, n_par)))
        loss, detail = prob.evaluate(z)
        loss = loss + detail["shaping"]
        j = np.argmin(loss, axis=1)
        got = loss[np.arange(n_legs), j]
        better = got < best_loss
        best[better] = z[np.arange(n_legs), j][better]
        best_loss[better] = got[better]
    return best, best_loss


def calibrate(law: str, *, generations: int = 30, pop: int = 24, seed: int = 0,
              elite: float = 0.25, warm: dict | None = None, sd0: float = 0.6,
              explore: int = 0, legs=None, ramp_s: float | None = None,
              per_trial: bool = False, realisations: int = 1, log=None) -> dict:
    """Cross-entropy search of every leg's parameters under ``law``.

    Parameters
    ----------
    law : str
        Control law (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`).
    generations, pop : int
        Iterations and candidates per leg per iteration.
    seed : int
        Seed of the search's random draws.
    elite : float
        Fraction of each population that sets the next mean and spread.
    warm : dict, optional
        Leg key -> parameters to start from (a previous fit); default :data:`START`.
    sd0 : float
        Initial spread of the search, log units.
    explore : int
        Candidates per leg drawn log-uniformly within :data:`BOUNDS` before the search; a leg
        starts from the best of them where it beats its warm start. The local search alone
        stays in the basin it starts in (on the ISA law, legs whose high-Tc trials approach the
        target tangentially and never cross it); a global draw finds the basins where they do.
    legs : sequence of str, optional
        Search only these legs (keys of :func:`pipeline.simulate.twin.leg_key`); default all.
        A leg's loss holds only its own trials and pairs, so the others are unaffected.
    ramp_s : float, optional
        The pulse generator's start ramp the trials run with, s (default the package twin's).
    per_trial : bool
        Give every trial a leg of its own (:func:`with_own_legs`; keys
        :func:`pipeline.simulate.twin.trial_key`), each starting from its own key in ``warm``
        where ``warm`` has one (a per-trial twin), else from its leg's: what the model class can
        do trial by trial (docs/simulation.md, "A leg per trial"). A correlation factor couples
        two trials' legs: the search charges it to
        each trial against the other's best so far (``_Problem.ref_series``), and each trial's
        start fatigue is computed as if its own leg had run the session's earlier stimulations
        (``_Problem._f0``), so that each trial's loss is a function of its own parameters.
    realisations : int
        Realisations of the surrogate's force fluctuation and goniometer noise each candidate
        runs under, the loss their mean (:func:`surrogate_force_noise`): 1, the calibration's
        one, or more for a fit that must not rest on one draw of the noise (a leg per trial
        fitted to one draw loses half its criteria on the next: docs/simulation.md).
    log : callable, optional
        Called with one progress line per generation.

    Returns
    -------
    dict
        :func:`score_legs`' layout (``{"legs": {key: {"params", "loss_surrogate"}},
        "total_loss_surrogate", ...}``), the searched legs (with ``per_trial``, trials) only.
    """
    rng = np.random.default_rng(seed)
    trials = source_trials()
    if legs is not None:
        unknown = sorted(set(legs) - {t.leg for t in trials})
        if unknown:
            raise ValueError(f"unknown legs {unknown}; the source's are "
                             f"{sorted({t.leg for t in trials})}")
        trials = [t for t in trials if t.leg in set(legs)]
    home = {trial_key(t.leg, t.test): t.leg for t in trials}  # a per-trial leg's own leg
    if per_trial:
        trials = with_own_legs(trials)
    prob = _Problem(trials, source_pairs(), law, ramp_s, realisations)
    n_legs, n_par = len(prob.legs), len(TWIN_PARAMS)
    mean = np.tile(prob.start, (n_legs, 1))
    for i, k in enumerate(prob.legs):
        w = (warm or {}).get(k, (warm or {}).get(home.get(k)))
        if w is not None:
            mean[i] = np.log([w.get(p, START[p]) for p in TWIN_PARAMS])
    mean = prob.project(np.clip(mean, prob.lo, prob.hi)[:, None, :])[:, 0, :]
    if per_trial:  # each trial's pairs against its partner's start; below, its best so far
        prob.ref_series = prob.evaluate(mean[:, None, :])[1]["series_by_realisation"]
    if explore > 0:
        start_loss, start_detail = prob.evaluate(mean[:, None, :])
        start_loss = start_loss[:, 0] + start_detail["shaping"][:, 0]
        found, found_loss = _explore(prob, explore, rng)
        better = found_loss < start_loss
        mean[better] = found[better]
        if per_trial and prob.pairs:  # the partners' references: their starts after the restarts
            prob.ref_series = prob.evaluate(mean[:, None, :])[1]["series_by_realisation"]
        if log is not None:
            log(f"{law} explore {explore} per leg: {int(better.sum())} of {n_legs} legs restart "
                f"({start_loss.sum():.1f} -> {np.minimum(start_loss, found_loss).sum():.1f})")
    sd = np.full((n_legs, n_par), float(sd0))
    best = mean.copy()
    best_loss = np.full(n_legs, np.inf)
    n_elite = max(2, int(round(elite * pop)))
    for g in range(generations):
        z = mean[:, None, :] + sd[:, None, :] * rng.standard_normal((n_legs, pop, n_par))
        z[:, 0] = best  # elitism: the best so far is always re-evaluated
        z = prob.project(np.clip(z, prob.lo[:, None, :], prob.hi[:, None, :]))
        loss, detail = prob.evaluate(z)
        loss = loss + detail["shaping"]  # the search ranks by loss plus its aid
        if per_trial:  # the best's loss moves with its partners' references
            best_loss = np.where(np.isfinite(best_loss), loss[:, 0], best_loss)
        order = np.argsort(loss, axis=1)
        top = np.take_along_axis(z, order[:, :n_elite, None], axis=1)
        mean = 0.3 * mean + 0.7 * top.mean(axis=1)
        sd = np.maximum(0.3 * sd + 0.7 * top.std(axis=1), 0.02)
        gbest = loss[np.arange(n_legs), order[:, 0]]
        better = gbest < best_loss
        best[better] = z[np.arange(n_legs), order[:, 0]][better]
        best_loss = np.minimum(best_loss, gbest)
        if per_trial and prob.pairs:
            prob.ref_series = prob.evaluate(best[:, None, :])[1]["series_by_realisation"]
        if log is not None:
            log(f"{law} generation {g + 1}/{generations}: total loss + aid {best_loss.sum():.1f}")
    params = np.exp(best)
    if per_trial:  # scored as every twin is: each pair on both trials' own legs
        prob.ref_series = None
    return score_legs(law, {k: {p: float(round(params[i, j], 4)) for j, p in enumerate(TWIN_PARAMS)}
                            for i, k in enumerate(prob.legs)}, prob)


def score_legs(law: str, legs: dict, prob: _Problem | None = None,
               ramp_s: float | None = None) -> dict:
    """Loss of given legs on the surrogate, in :func:`calibrate`'s result layout.

    Parameters
    ----------
    law : str
        Control law.
    legs : dict
        Leg key -> parameters (:data:`TWIN_PARAMS`), every source leg.
    prob : optional
        The problem to evaluate on (default: every source trial and pair, at ``ramp_s``).
    ramp_s : float, optional
        Start ramp, s, of the default problem (default the package twin's).
    """
    prob = prob or _Problem(source_trials(), source_pairs(), law, ramp_s)
    logp = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])
    final, detail = prob.evaluate(logp[:, None, :])
    out = {k: {"params": dict(legs[k]), "loss_surrogate": float(final[i, 0])}
           for i, k in enumerate(prob.legs)}
    return {"legs": out, "total_loss_surrogate": float(final.sum()),
            "total_search_aid_surrogate": float(detail["shaping"].sum()),
            "surrogate_metrics": {str(t.test): {m: _json(detail["metrics"][m][i, 0])
                                                for m in METRICS}
                                  for i, t in enumerate(prob.trials)}}


#: The surrogate's noise draws a fit is checked on after its search (:func:`held_out_check`):
#: HELD_OUT_REALISATIONS of them from HELD_OUT_FIRST on, which no search of fewer draws has seen.
HELD_OUT_FIRST = 1000
HELD_OUT_REALISATIONS = 20


def held_out_check(law: str, legs: dict, *, fitted: int = 1,
                   held_out: int = HELD_OUT_REALISATIONS, ramp_s: float | None = None) -> dict:
    """How a fit does on draws of the surrogate's noise it was searched on, and on others.

    A search that runs each candidate under ``fitted`` fixed draws of the force fluctuation and
    goniometer noise (``calibrate(realisations=...)``) can find legs that settle, or rise, on
    those draws only: the per-trial ISA legs fitted on 5 draws settle with a Spearman of 0.72
    against the source on them and of 0.69 on 20 others (docs/simulation.md). This measures that
    gap on the surrogate, before the full path's seeds do.

    Parameters
    ----------
    law : str
        Control law.
    legs : dict
        Leg key -> parameters, every source leg; a trial's own key (:func:`param_key`) runs that
        trial (a per-trial twin).
    fitted : int
        Draws the search ran (realisations 0 .. fitted - 1).
    held_out : int
        Draws to check on, from :data:`HELD_OUT_FIRST` (which must lie beyond ``fitted``).
    ramp_s : float, optional
        Start ramp, s (default the package twin's).

    Returns
    -------
    dict
        ``{"fitted": part, "held_out": part}``, each part ``{"realisations": [first, last],
        "loss": mean total loss (without the prior), "loss_sd": its standard deviation over the
        draws, "spearman": {metric: mean Spearman against the source over the draws},
        "spearman_min": {metric: the smallest}}``; a metric's Spearman is None where it is
        undefined on some draw (fewer than three trials with the metric simulated and in the
        source, or tied ranks).
    """
    if fitted < 1 or held_out < 1:
        raise ValueError(f"fitted and held_out must be >= 1, got {fitted} and {held_out}")
    if fitted > HELD_OUT_FIRST:
        raise ValueError(f"a search of {fitted} draws has seen the held-out draws from "
                         f"{HELD_OUT_FIRST} on; check a search of at most {HELD_OUT_FIRST} draws")
    trials = on_param_keys(source_trials(), legs)
    src = {m: np.array([t.source[m] for t in trials]) for m in METRICS}
    missing = sorted({t.leg for t in trials} - set(legs))
    if missing:
        raise ValueError(f"no parameters for {missing}")

    def part(first: int, n: int) -> dict:
        losses, rhos = [], {m: [] for m in METRICS}
        for real in range(first, first + n):
            prob = _Problem(trials, source_pairs(), law, ramp_s, 1, real)
            logp = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])[:, None, :]
            loss, detail = prob.evaluate(logp)
            losses.append(float((loss[:, 0] - _prior(logp[:, 0] - prob.start)).sum()))
            for m in METRICS:
                sim = detail["metrics"][m][:, 0]
                ok = np.isfinite(sim) & np.isfinite(src[m])
                rhos[m].append(float(spearmanr(sim[ok], src[m][ok])[0]) if ok.sum() > 2
                               else math.nan)
        # a Spearman undefined on a draw (too few trials with the metric, or tied ranks) is
        # None: the JSON a search writes holds null, not NaN
        defined = {m: all(math.isfinite(r) for r in v) for m, v in rhos.items()}
        return {"realisations": [first, first + n - 1], "loss": round(float(np.mean(losses)), 2),
                "loss_sd": round(float(np.std(losses)), 2),
                "spearman": {m: round(float(np.mean(v)), 3) if defined[m] else None
                             for m, v in rhos.items()},
                "spearman_min": {m: round(float(np.min(v)), 3) if defined[m] else None
                                 for m, v in rhos.items()}}

    return {"fitted": part(0, fitted), "held_out": part(HELD_OUT_FIRST, held_out)}


#: Conditional profiles of the fitted parameters (:func:`parameter_profiles`): grid points per
#: parameter and the grid's half-width in log units (a factor e^2 = 7.4 each way, clipped at
#: :data:`BOUNDS`), and the smallest loss rise that bounds an interval.
PROFILE_POINTS = 41
PROFILE_HALF_LOG = 2.0
PROFILE_MIN_RISE = 1.0


def profile_interval(offsets, loss, tolerance: float) -> tuple[float, float, bool, bool]:
    """Interval of a 1-D loss profile around its centre within ``tolerance`` of the centre's loss.

    Parameters
    ----------
    offsets : ndarray of shape (n,)
        Increasing offsets of the profile's points (log units), one of them 0 (the centre).
    loss : ndarray of shape (n,)
        Loss at each offset (NaN counts as outside).
    tolerance : float
        Rise above the centre's loss that ends the interval.

    Returns
    -------
    lo, hi : float
        Offsets where the profile first rises ``tolerance`` above the centre, walking out from it
        (linear interpolation between the last point inside and the first outside); the first
        or last offset where it never does.
    lo_open, hi_open : bool
        True where the profile stays within ``tolerance`` up to that end of the grid: the
        interval is only known to reach at least that far.
    """
    d = np.asarray(offsets, float)
    y = np.asarray(loss, float)
    c = int(np.argmin(np.abs(d)))
    level = y[c] + tolerance
    inside = np.isfinite(y) & (y <= level)

    def walk(step: int) -> tuple[float, bool]:
        i = c
        while 0 <= i + step < d.size and inside[i + step]:
            i += step
        j = i + step
        if not 0 <= j < d.size:
            return float(d[i]), True
        if not np.isfinite(y[j]):
            return float(d[i]), False
        frac = (level - y[i]) / (y[j] - y[i])  # y[j] > level >= y[i]
        return float(d[i] + frac * (d[j] - d[i])), False

    lo, lo_open = walk(-1)
    hi, hi_open = walk(+1)
    return lo, hi, lo_open, hi_open


def parameter_profiles(law: str, legs: dict, *, points: int = PROFILE_POINTS,
                       half_log: float = PROFILE_HALF_LOG, prob: _Problem | None = None,
                       ramp_s: float | None = None) -> dict:
    """How closely the source's table determines each fitted parameter of each leg.

    For every leg and every :data:`TWIN_PARAMS` entry, the leg's surrogate loss without the prior
    (the data's part: its trials' metrics and penalties and its correlation factors) is evaluated
    along that parameter, the others held at their fitted values, on ``points`` log-spaced values
    within ``half_log`` of the fitted one (clipped at :data:`BOUNDS`). The interval is where the
    loss stays within a tolerance of the fitted point's (:func:`profile_interval`). The
    tolerance is the leg's mean loss per observation (its source metrics and correlation
    factors), at least :data:`PROFILE_MIN_RISE`: the loss is close to a sum of squared scaled
    residuals, so a rise of 1 would be a one-scale interval if the legs fitted to within their
    scales; they do not, and the misfit inflates the tolerance as a reduced chi-square inflates
    a standard error. These are conditional intervals (every other parameter fixed): narrower
    than what a joint search would leave open, wider where the loss is flat.

    Parameters
    ----------
    law : str
        Control law.
    legs : dict
        Leg key -> fitted parameters (:data:`TWIN_PARAMS`), every leg of ``prob``.
    points : int
        Profile points per parameter (odd, so the fitted value is one of them).
    half_log : float
        Half-width of the profile grid, natural-log units.
    prob : optional
        The problem to evaluate on (default: every source trial and pair, at ``ramp_s``).
    ramp_s : float, optional
        Start ramp, s, of the default problem (default the package twin's).

    Returns
    -------
    dict
        Leg key -> ``{"loss_data", "n_obs", "tolerance", "params": {name: {"value", "lo", "hi",
        "lo_open", "hi_open", "lo_at_bound", "hi_at_bound", "min_loss", "min_at"}}}``
        (``min_loss`` and ``min_at``: the lowest loss on the profile and where; below
        ``loss_data`` when the fitted point is not the profile's minimum).
    """
    if points < 3 or points % 2 == 0:
        raise ValueError(f"points must be an odd number >= 3, got {points}")
    if not half_log > 0:
        raise ValueError(f"half_log must be > 0, got {half_log}")
    prob = prob or _Problem(source_trials(), source_pairs(), law, ramp_s)
    n_par = len(TWIN_PARAMS)
    centre = np.log([[legs[k][p] for p in TWIN_PARAMS] for k in prob.legs])
    offsets = np.linspace(-half_log, half_log, points)
    z = np.repeat(centre[:, None, :], n_par * points, axis=1)  # (legs, params x points, params)
    for j in range(n_par):
        z[:, j * points:(j + 1) * points, j] += offsets[None, :]
    z = np.clip(z, prob.lo[:, None, :], prob.hi[:, None, :])
    loss, _ = prob.evaluate(z)
    loss = loss - _prior(z - prob.start)
    n_obs = {k: 0 for k in prob.legs}
    for t in prob.trials:
        n_obs[t.leg] += sum(1 for m in METRICS if np.isfinite(t.source[m]))
    for a, _b, _r in prob.pairs:
        n_obs[prob.by_test[a].leg] += 1
    out = {}
    for i, k in enumerate(prob.legs):
        per = {}
        l0 = None
        for j, name in enumerate(TWIN_PARAMS):
            zj = z[i, j * points:(j + 1) * points, j]
            dj = zj - centre[i, j]  # offsets after clipping at the bounds
            keep = np.r_[True, np.diff(dj) > 1e-12]  # clipped points repeat the bound
            dj, yj = dj[keep], loss[i, j * points:(j + 1) * points][keep]
            if l0 is None:
                l0 = float(yj[np.argmin(np.abs(dj))])
                tol = max(PROFILE_MIN_RISE, l0 / max(n_obs[k], 1))
            lo, hi, lo_open, hi_open = profile_interval(dj, yj, tol)
            m = int(np.nanargmin(yj))
            per[name] = {
                "value": float(legs[k][name]),
                "lo": float(np.exp(centre[i, j] + lo)), "hi": float(np.exp(centre[i, j] + hi)),
                "lo_open": lo_open, "hi_open": hi_open,
                "lo_at_bound": bool(lo_open and centre[i, j] + dj[0] <= prob.lo[i, j] + 1e-9),
                "hi_at_bound": bool(hi_open and centre[i, j] + dj[-1] >= prob.hi[i, j] - 1e-9),
                "min_loss": float(yj[m]), "min_at": float(np.exp(centre[i, j] + dj[m]))}
        out[k] = {"loss_data": l0, "n_obs": n_obs[k], "tolerance": tol, "params": per}
    return out


def _json(v: float):
    return None if not math.isfinite(float(v)) else round(float(v), 4)


def closed_loop_logs(folder: Path) -> dict[int, tuple]:
    """Source test -> (controller log, truth.json trial) of a session folder's closed-loop trials.

    The log as the project's own reader reads it (:func:`pipeline.ingest.controller_log.read_controller_log`).
    """
    from pipeline.ingest.controller_log import read_controller_log
    from pipeline.session import read_manifest

    manifest = read_manifest(folder)
    truth = {t["id"]: t for t in
             json.loads((Path(folder) / "truth.json").read_text(encoding="utf-8"))["trials"]}
    return {truth[trial.id]["source_test"]:
            (read_controller_log(trial.log, manifest.log_format, manifest.goniometer),
             truth[trial.id])
            for trial in manifest.trials if trial.kind == "closed_loop"}


def recorded_series(folder: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Source test -> (onset-relative times, recorded angle above baseline) of a session folder.

    The angle as the log holds it (noise, quantisation and slips included); baseline = median
    over the 0.5 s before onset, as :func:`pipeline.analysis.metrics.response_metrics` takes it.
    """
    out = {}
    for test, (log, tr) in closed_loop_logs(folder).items():
        t_on = tr["stim_on_s"]
        pre = (log.t_s >= t_on - 0.5) & (log.t_s < t_on)
        keep = log.t_s >= t_on - 1e-9
        out[test] = (log.t_s[keep] - t_on, log.angle_deg[keep] - np.median(log.angle_deg[pre]))
    return out


def cohort_correlations(root) -> dict[tuple[int, int], float | None]:
    """(test_a, test_b) -> r of each pair of ``souza2019_correlations.csv`` on a cohort's logs.

    :func:`pipeline.analysis.correlation.trial_correlation` of the two recorded series
    (:func:`recorded_series`); None where it is undefined.
    """
    from pipeline.analysis.correlation import trial_correlation
    from pipeline.session import discover_sessions

    series = {}
    for folder in discover_sessions(root):
        series.update(recorded_series(folder))
    return {(a, b): trial_correlation(*series[a], *series[b]).r for a, b, _r in source_pairs()}


def _trial_cols(trials: list[SourceTrial], legs: dict, f0) -> dict:
    """:func:`loop_decay_per_s`' columns of ``trials`` on ``legs`` (key -> params), one per trial.

    A trial runs its own parameters where ``legs`` has them (:func:`param_key`).
    """
    cols = {k: np.array([float(legs[param_key(t, legs)][k]) for t in trials]) for k in TWIN_PARAMS}
    for name in ("kc", "tc", "target_deg", "ratio", "ts_s"):
        cols[name] = np.array([float(getattr(t, name)) for t in trials])
    cols["f0"] = np.asarray(f0, float)
    return cols


def full_path_loss(law: str, legs: dict, *, seed: int = 0, ramp_s: float | None = None) -> dict:
    """Score ``legs`` under ``law`` through the real simulator (the loss per leg).

    ``ramp_s``: the pulse generator's start ramp, s (default the package twin's).

    Metrics from truth.json (the noise-free angle; the voltage rise measured on the electrode
    envelope), correlation factors from the recorded logs (:func:`cohort_correlations`).
    Returns ``{"legs": {key: loss}, "total": float, "metrics": {test: {...}}, "r": {...}}``;
    ``legs`` may hold per-trial legs beside the leg keys (:func:`param_key`), and a trial's loss
    and the pairs it leads go to the key it ran; the result's ``legs`` holds the keys that ran
    a closed-loop trial.
    """
    import tempfile

    from pipeline.simulate.cohorts import souza2019_protocol, write_sessions

    sessions = souza2019_protocol(law=law, legs=legs, ramp_s=ramp_s)
    sim = {}
    with tempfile.TemporaryDirectory() as root:
        for f in write_sessions(sessions, root, seed=seed, cohort="souza2019"):
            for t in json.loads((f / "truth.json").read_text())["trials"]:
                if t["kind"] == "closed_loop":
                    sim[t["source_test"]] = {**t["metrics"],
                                             "delta_v_measured_vpp": t["measured"]["delta_v_vpp"],
                                             "fatigue_start": t["fatigue_start"]}
        r_twin = cohort_correlations(root)
    trials = source_trials()
    # the keys that ran a scored trial: a per-trial twin's session legs run only open-loop tests
    out = dict.fromkeys(sorted({param_key(t, legs) for t in trials}), 0.0)
    metrics, rs = {}, {}
    decay = loop_decay_per_s(_trial_cols(trials, legs, [sim[t.test]["fatigue_start"]
                                                          for t in trials]), law)
    for i, t in enumerate(trials):
        m = {k: _num(sim[t.test]["delta_v_measured_vpp" if k == "delta_v_vpp" else k])
             for k in METRICS}
        m["loop_decay_per_s"] = float(decay[i])
        metrics[t.test] = m
        out[param_key(t, legs)] += float(trial_loss({k: np.array(v) for k, v in m.items()},
                                       {k: np.array(v) for k, v in t.source.items()}))
    by_test = {t.test: t for t in trials}
    for a, b, r in source_pairs():
        rs[f"{a}-{b}"] = r_twin[a, b]
        out[param_key(by_test[a], legs)] += float(pair_loss(math.nan if r_twin[a, b] is None else r_twin[a, b],
                                               r))
    return {"legs": out, "total": float(sum(out.values())), "metrics": metrics, "r": rs}


#: What ``select_legs`` chooses the legs by: each leg's own full-path loss, or issue 17's
#: acceptance of the whole twin (``calibrate --select ... --select-by acceptance``).
SELECT_BY = ("loss", "acceptance")


def select_legs(law: str, candidates: dict, *, seeds=(2, 3), ramp_s: float | None = None,
                by: str = "loss", starts: int = 0, start_seed: int = 0) -> dict:
    """Per leg, the candidate fit chosen through the full path on ``seeds``.

    The legs are independent (a leg's trials and correlation pairs are its own), so the best
    leg of several calibration runs can be chosen leg by leg. It is chosen through the full
    path, on seeds other than those the acceptance is measured on (0 and 1), so that the choice
    does not fit the seeds it is judged by.

    Parameters
    ----------
    law : str
        Control law.
    candidates : dict
        Name -> twin JSON document (the output of earlier runs) holding ``law``.
    seeds : sequence of int
        Seeds of the full-path runs that score the candidates.
    ramp_s : float, optional
        Start ramp, s, the candidates were calibrated at (default the package twin's).
    by : {"loss", "acceptance"}
        ``"loss"``: per leg, the smallest full-path loss averaged over ``seeds``. ``"acceptance"``:
        the mix of legs whose twin meets the most of issue 17's criteria summed over ``seeds``
        (:func:`pipeline.simulate.acceptance.twin_criteria` of the mix's full-path metrics and
        correlation factors, which are its legs' own), found by coordinate ascent
        from the first candidate's legs (ties to the smaller mean loss).
    starts, start_seed : int
        With ``by="acceptance"``: further ascents from random mixes (``random.Random(start_seed)``);
        the best of all is taken.

    Returns
    -------
    dict
        :func:`score_legs`' layout, plus ``selection`` (how, the seeds, the candidate each leg
        comes from, every candidate's mean loss per leg; by acceptance the criteria met per
        seed).
    """
    if by not in SELECT_BY:
        raise ValueError(f"select_legs: by must be one of {SELECT_BY}, got {by!r}")
    by_name = {n: leg_params(d["laws"][law]) for n, d in candidates.items()}
    runs = {n: [full_path_loss(law, legs, seed=s, ramp_s=ramp_s) for s in seeds]
            for n, legs in by_name.items()}
    mean = {n: {k: float(np.mean([run["legs"][k] for run in per])) for k in per[0]["legs"]}
            for n, per in runs.items()}
    keys = sorted(next(iter(mean.values())))
    floor = m_max_floor_nm(source_trials())
    # a candidate leg short of its headroom (a run from before the floor, or before the floor
    # was of the torque at the clip) cannot be chosen
    eligible = {k: [n for n in mean if keeps_headroom(by_name[n][k], floor[k])] for k in keys}
    for k, names in eligible.items():
        if not names:
            raise ValueError(f"select_legs: no candidate has {k} reaching {floor[k]:.3f} N m at "
                             f"the stimulator's clip (HOLD_SHARE_MAX {HOLD_SHARE_MAX}); "
                             f"add a run calibrated with the floor")
    extra = {}
    if by == "loss":
        pick = {k: min(eligible[k], key=lambda n, k=k: mean[n][k]) for k in keys}
    else:
        pick, extra["criteria_met"] = _pick_by_acceptance(runs, mean, eligible, starts,
                                                          start_seed)
    fit = score_legs(law, {k: by_name[pick[k]][k] for k in keys}, ramp_s=ramp_s)
    fit["selection"] = {"by": by, "seeds": list(seeds), "picked": pick,
                        "candidates": {n: d.get("provenance") for n, d in candidates.items()},
                        "ineligible": {k: sorted(set(mean) - set(v)) for k, v in eligible.items()
                                       if set(mean) - set(v)},
                        "mean_full_path_loss": {k: {n: round(mean[n][k], 3) for n in mean}
                                                for k in keys}, **extra}
    return fit


def _pick_by_acceptance(runs: dict, mean: dict, eligible: dict, starts: int,
                        start_seed: int) -> tuple[dict, list[int]]:
    """Coordinate ascent over mixes of the candidates' legs on the criteria met (select_legs)."""
    import random

    from pipeline.simulate.acceptance import twin_criteria

    tests_of: dict[str, list[int]] = {}
    for t in source_trials():
        tests_of.setdefault(t.leg, []).append(t.test)
    leg_of = {test: leg for leg, tests in tests_of.items() for test in tests}
    pairs = [(a, b) for a, b, _r in source_pairs()]
    names = list(runs)

    def met(pick):  # criteria met per seed by the mix ``pick`` (leg -> candidate)
        counts = []
        for i in range(len(runs[names[0]])):
            # full_path_loss's metrics hold the measured voltage rise as METRICS' delta_v_vpp
            twin = {t: {("delta_v_measured_vpp" if m == "delta_v_vpp" else m):
                        (None if not np.isfinite(v) else float(v))
                        for m, v in runs[pick[leg]][i]["metrics"][t].items() if m in METRICS}
                    for leg, tests in tests_of.items() for t in tests}
            r_twin = {(a, b): runs[pick[leg_of[a]]][i]["r"][f"{a}-{b}"] for a, b in pairs}
            counts.append(sum(c.met for c in twin_criteria(twin, r_twin, resamples=1)))
        return counts

    def key(pick):  # more criteria first, then the smaller loss
        return (sum(met(pick)), -sum(mean[pick[k]][k] for k in pick))

    def ascend(pick):
        best = key(pick)
        improved = True
        while improved:
            improved = False
            for k in sorted(pick):
                for n in eligible[k]:
                    trial = {**pick, k: n}
                    if n != pick[k] and (score := key(trial)) > best:
                        best, pick, improved = score, trial, True
        return best, pick

    rng = random.Random(start_seed)
    first = {k: names[0] if names[0] in eligible[k] else eligible[k][0] for k in eligible}
    results = [ascend(first)] + [ascend({k: rng.choice(v) for k, v in eligible.items()})
                                 for _ in range(starts)]
    _, pick = max(results, key=lambda r: r[0])
    return pick, met(pick)


#: Seeds of the acceptance that chooses the law (``--merge --law-by-acceptance``, the default
#: there): neither the seeds the legs are selected on (:func:`select_legs`, 2 and 3) nor those the
#: acceptance is reported on (0 and 1), so that the law is not chosen on the figures that judge it.
LAW_ACCEPTANCE_SEEDS = (4, 5)


def acceptance_met(law: str, legs: dict, *, ramp_s: float, seeds=LAW_ACCEPTANCE_SEEDS) -> list[int]:
    """Issue 17's criteria that the twin of ``legs`` under ``law`` meets, one count per seed.

    Each seed's cohort is written by the real simulator and measured by
    :func:`pipeline.simulate.acceptance.twin_acceptance` (the 13 criteria of the twin against
    the source; the generation time, which is not the law's, is left out). The bootstrap
    intervals do not enter a count, so one resample is drawn.
    """
    import tempfile

    from pipeline.simulate.acceptance import twin_acceptance
    from pipeline.simulate.cohorts import souza2019_protocol, write_sessions

    met = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as root:
            write_sessions(souza2019_protocol(law=law, legs=legs, ramp_s=ramp_s), root,
                           seed=seed, cohort="souza2019")
            met.append(twin_acceptance(root, seed=seed, law=law, resamples=1).n_met)
    return met


def law_by_acceptance(met: dict[str, list[int]], loss: dict[str, float]) -> str:
    """Return the law whose twin meets the most criteria over the seeds (ties: the smaller loss)."""
    return min(met, key=lambda law: (-sum(met[law]), loss[law]))


def _add_full_path(law: str, fit: dict, ramp_s: float) -> None:
    """Score ``fit``'s legs through the full path (seed 0, start ramp ``ramp_s``) into ``fit``."""
    full = full_path_loss(law, leg_params(fit), seed=0, ramp_s=ramp_s)
    fit["full_path_r"] = {k: _json(v if v is not None else math.nan) for k, v in full["r"].items()}
    for k, v in fit["legs"].items():  # None: the leg ran no scored trial (a session leg)
        v["loss_full_path"] = round(full["legs"][k], 3) if k in full["legs"] else None
    fit["total_loss_full_path"] = round(full["total"], 3)
    fit["full_path_metrics"] = {str(k): {m: _json(x) for m, x in v.items()}
                                for k, v in full["metrics"].items()}


def main(argv=None) -> int:
    """Command line: calibrate under every law, check through the full path, write the data."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate.calibrate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--laws", nargs="+", default=list(CONTROL_LAWS), choices=CONTROL_LAWS)
    ap.add_argument("--generations", type=int, default=30)
    ap.add_argument("--pop", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warm", type=Path, default=None,
                    help="start every law from the legs of this twin JSON (a previous run)")
    ap.add_argument("--sd0", type=float, default=0.6, help="initial search spread, log units")
    ap.add_argument("--explore", type=int, default=0,
                    help="candidates per leg drawn across the bounds before the search")
    ap.add_argument("--out", type=Path, default=None,
                    help="output JSON (default: the package's data/souza2019_twin.json)")
    ap.add_argument("--select", type=Path, nargs="+", default=None, metavar="JSON",
                    help="instead of a search: per leg, the best of these earlier runs through "
                         "the full path (select_legs)")
    ap.add_argument("--select-seeds", type=int, nargs="+", default=[2, 3],
                    help="seeds of the full-path runs that choose among --select")
    ap.add_argument("--select-by", choices=SELECT_BY, default="loss",
                    help="with --select: per leg by its loss (default), or the mix whose twin "
                         "meets the most of issue 17's criteria on --select-seeds")
    ap.add_argument("--select-starts", type=int, default=0, metavar="N",
                    help="with --select-by acceptance: also ascend from N random mixes")
    ap.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                    help="only merge per-law outputs of earlier runs (one law each) into --out")
    ap.add_argument("--law-by-acceptance", type=int, nargs="*", default=None, metavar="SEED",
                    help="with --merge: choose the default law by issue 17's acceptance on these "
                         "seeds (no value: "
                         f"{' '.join(map(str, LAW_ACCEPTANCE_SEEDS))}), ties by the loss; "
                         "without it, by the smallest full-path loss")
    ap.add_argument("--default-law", choices=CONTROL_LAWS, default=None,
                    help="with --merge: the cohort's default law, when it is not the law with "
                         "the smallest loss (needs --default-reason, recorded in the JSON)")
    ap.add_argument("--default-reason", default=None, metavar="TEXT",
                    help="why --default-law overrides the loss's choice")
    ap.add_argument("--per-trial", action="store_true",
                    help="give every source trial a leg of its own, each starting from its own "
                         "key in --warm if it has one, else from its leg there (--warm's legs "
                         "run the open-loop tests): what the leg class can do trial by trial")
    ap.add_argument("--realisations", type=int, default=1, metavar="K",
                    help="run every candidate under K realisations of the surrogate's noise, "
                         "the loss their mean (default 1)")
    ap.add_argument("--legs", nargs="+", default=None, metavar="LEG",
                    help="search only these legs (e.g. V03_right); the others are --warm's")
    ap.add_argument("--scale", action="append", default=[], metavar="NAME=VALUE",
                    help="override a residual scale of the loss for this run (SCALES: "
                         f"{', '.join(SCALES)}); recorded in the JSON's loss")
    ap.add_argument("--penalty", action="append", default=[], metavar="NAME=VALUE",
                    help="override a fixed penalty of the loss for this run (PENALTIES: "
                         f"{', '.join(PENALTIES)}); recorded in the JSON's loss")
    ap.add_argument("--aid", action="append", default=[], metavar="NAME=VALUE",
                    help="override a slope or margin of the surrogate's search aid for this run "
                         f"(AIDS: {', '.join(AIDS)}; not in the scored loss); recorded in the "
                         "JSON's loss.search_aid")
    ap.add_argument("--ramp-s", type=float, default=None, metavar="S",
                    help="the pulse generator's start ramp the trials run with, s (default: the "
                         "package twin's; with --select, the candidates'); recorded in the JSON")
    ap.add_argument("--held-out", type=int, default=HELD_OUT_REALISATIONS, metavar="N",
                    help="after a search, check its legs on N draws of the surrogate's noise it "
                         f"never ran (held_out_check; default {HELD_OUT_REALISATIONS}, 0: no "
                         "check); recorded in the JSON; with --check-held-out, N >= 1 draws")
    ap.add_argument("--check-held-out", type=Path, default=None, metavar="JSON",
                    help="only print the held-out check of every law of this twin JSON (the "
                         "draws its search ran read from its record); writes nothing")
    ap.add_argument("--profile", type=Path, default=None, metavar="JSON",
                    help="only add every law's parameter profiles (parameter_profiles) to this "
                         "twin JSON, written to --out (default: in place)")
    args = ap.parse_args(argv)
    try:
        scales = _scale_overrides(args.scale)
        penalties = _penalty_overrides(args.penalty)
        aids = _overrides("--aid", args.aid, AIDS, least=0.0, strict=False)
    except ValueError as exc:
        ap.error(str(exc))
    saved = dict(SCALES)
    constants = {**PENALTIES, **AIDS}
    saved_constants = {name: globals()[const] for name, const in constants.items()}
    # the loss and the aid read the module's scales, penalties and aid; all restored below
    SCALES.update(scales)
    globals().update({constants[name]: value for name, value in {**penalties, **aids}.items()})
    try:
        return _main(ap, args, argv)
    except ValueError as exc:  # an input file or option the run cannot use, named in exc
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        SCALES.clear()
        SCALES.update(saved)
        globals().update({constants[name]: value for name, value in saved_constants.items()})


def warm_chain(path, warm_doc: dict, law: str) -> dict:
    """Return where a search under ``law`` started: ``--warm``'s file, its provenance and its own.

    ``{"file": name, "provenance": ..., "warm_from": {...}}``, nested back to the first search
    that recorded one, so a twin JSON names every command its legs come from (``--merge`` keeps
    each law's).
    """
    fit = warm_doc.get("laws", {}).get(law, {})
    out = {"file": Path(path).name, "provenance": warm_doc.get("provenance")}
    if "warm_from" in fit:
        out["warm_from"] = fit["warm_from"]
    return out


def _scale_overrides(items: list[str]) -> dict[str, float]:
    """Parse ``--scale NAME=VALUE`` items into SCALES overrides (positive numbers, known names)."""
    return _overrides("--scale", items, SCALES, least=0.0, strict=True)


def _penalty_overrides(items: list[str]) -> dict[str, float]:
    """Parse ``--penalty NAME=VALUE`` items (NAME of :data:`PENALTIES`, VALUE >= 0)."""
    return _overrides("--penalty", items, PENALTIES, least=0.0, strict=False)


def _overrides(option: str, items: list[str], names, *, least: float,
               strict: bool) -> dict[str, float]:
    """Parse ``option NAME=VALUE`` items into a dict of overrides.

    NAME is one of ``names``; VALUE a number above ``least`` (``strict``) or at least ``least``.
    Raises ValueError naming the item otherwise.
    """
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in names:
            raise ValueError(f"{option} {item!r}: expected NAME=VALUE with NAME one of "
                             f"{', '.join(names)}")
        try:
            out[name] = float(value)
        except ValueError:
            raise ValueError(f"{option} {item!r}: {value!r} is not a number") from None
        if not (out[name] > least if strict else out[name] >= least):
            raise ValueError(f"{option} {item!r}: the value must be {'>' if strict else '>='} "
                             f"{least:g}")
    return out


def _merge(args, out_path: Path) -> int:
    """``--merge``: one twin JSON from per-law runs, with the default law chosen (and why)."""
    docs = [read_twin(f, "--merge") for f in args.merge]
    _check_mergeable({str(f): d for f, d in zip(args.merge, docs, strict=True)})
    # each law keeps the search settings of the run it comes from (the top level's "search" is
    # the first run's: runs of other --realisations or generations merge)
    doc = {**docs[0], "laws": {k: {**v, "search": d.get("search")} for d in docs
                               for k, v in d["laws"].items()},
           # a merged file's own provenance is a list: its searches join the others
           "provenance": [p for d in docs for p in (d["provenance"] if isinstance(
               d["provenance"], list) else [d["provenance"]])],
           "run_time_s": sum(d["run_time_s"] for d in docs)}
    loss = {k: v["total_loss_full_path"] for k, v in doc["laws"].items()}
    by_loss = min(loss, key=loss.get)
    doc["law_by_loss"] = by_loss
    loss_text = "the smallest full-path loss (seed 0): " + ", ".join(
        f"{k} {v:.1f}" for k, v in loss.items())
    chosen, reason = by_loss, loss_text
    if args.law_by_acceptance is not None:
        seeds = tuple(args.law_by_acceptance) or LAW_ACCEPTANCE_SEEDS
        ramp = _file_ramp(args.merge[0], doc)
        met = {k: acceptance_met(k, {leg: v["params"] for leg, v in fit["legs"].items()},
                                 ramp_s=ramp, seeds=seeds)
               for k, fit in doc["laws"].items()}
        chosen = law_by_acceptance(met, loss)
        doc["acceptance_by_law"] = {"seeds": list(seeds), "criteria_met": met}
        doc["law_by_acceptance"] = chosen
        reason = (f"the most criteria of issue 17's acceptance met on seeds "
                  f"{', '.join(map(str, seeds))} (of 13 "
                  "per seed; seeds that neither select the legs nor report the acceptance): "
                  + ", ".join(f"{k} {' + '.join(map(str, m))}" for k, m in met.items())
                  + f"; by {loss_text}")
    doc["selected_law"] = args.default_law or chosen
    doc["selected_law_reason"] = args.default_reason or reason
    _write(out_path, doc)
    print(f"selected law {doc['selected_law']} (by loss: {by_loss}); wrote {out_path}",
          file=sys.stderr)
    return 0


def _held_out_text(law: str, check: dict) -> str:
    """Return :func:`held_out_check`'s result as a markdown table headed by the law."""
    fit, out = check["fitted"], check["held_out"]
    lines = [f"{law}: the search's {fit['realisations'][1] + 1} draw(s) of the surrogate's noise "
             f"against {out['realisations'][1] - out['realisations'][0] + 1} held out "
             f"(from {out['realisations'][0]}):", "",
             "| | search's draws | held-out draws (mean, smallest) |", "|---|---|---|",
             f"| loss | {fit['loss']:.1f} | {out['loss']:.1f} (sd {out['loss_sd']:.1f}) |"]
    def rho(v):
        return "-" if v is None else f"{v:.3f}"

    lines += [f"| Spearman {m} | {rho(fit['spearman'][m])} | {rho(out['spearman'][m])} "
              f"({rho(out['spearman_min'][m])}) |" for m in METRICS]
    return "\n".join(lines)


def _check_held_out(path: Path, held_out: int) -> int:
    """``--check-held-out``: print every law's :func:`held_out_check` of the twin JSON ``path``."""
    doc = read_twin(path, "--check-held-out")
    ramp = _file_ramp(path, doc)
    for law, fit in doc["laws"].items():
        search = fit.get("search") or doc.get("search") or {}
        fitted = int(search.get("realisations", 1))
        check = held_out_check(law, leg_params(fit),
                               fitted=fitted, held_out=held_out, ramp_s=ramp)
        print(_held_out_text(law, check) + "\n")
    return 0


def _profile(path: Path, out: Path) -> int:
    """``--profile``: add every law's parameter profiles to the twin JSON ``path``, write ``out``."""
    doc = read_twin(path, "--profile")
    _refuse_trial_keys(f"--profile {path}", doc, "profiles the legs of a per-leg twin")
    t0 = time.perf_counter()
    for law, fit in doc["laws"].items():
        legs = leg_params(fit)
        for k, prof in parameter_profiles(law, legs, ramp_s=_file_ramp(path, doc)).items():
            fit["legs"][k]["profile"] = to_jsonable(prof, significant_digits=5)
        print(f"{law}: profiles of {len(legs)} legs", file=sys.stderr, flush=True)
    doc["profile"] = {"points": PROFILE_POINTS, "half_log": PROFILE_HALF_LOG,
                      "min_rise": PROFILE_MIN_RISE,
                      "run_time_s": round(time.perf_counter() - t0, 1)}
    _write(out, doc)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _trial_keys(doc: dict) -> list[str]:
    """Return the per-trial keys (:func:`pipeline.simulate.twin.trial_key`) of a twin JSON, sorted."""
    return sorted({k for fit in doc["laws"].values() for k in fit["legs"]
                   if trial_key_leg(k) is not None})


def _refuse_trial_keys(what: str, doc: dict, does: str) -> None:
    """Raise ValueError naming ``what`` if its twin JSON holds per-trial legs: ``does`` says why."""
    own = _trial_keys(doc)
    if own:
        raise ValueError(f"{what}: holds per-trial legs ({own[0]} and {len(own) - 1} more, "
                         f"calibrate --per-trial); {what.split()[0]} {does}")


def _file_ramp(name, doc: dict) -> float:
    """Return the start ramp a twin JSON was calibrated at, s; ValueError naming the file if absent."""
    if "ramp_s" not in doc:
        raise ValueError(f"{name}: no 'ramp_s' (the start ramp, s, that calibrate --out "
                         "records); write it again with this version's calibrate")
    return float(doc["ramp_s"])


def _select_candidates(paths: list[Path]) -> dict[str, dict]:
    """Read ``--select``'s twin JSONs (name -> document), refusing per-trial ones by name."""
    candidates = {str(f): read_twin(f, "--select") for f in paths}
    for name, doc in candidates.items():
        _refuse_trial_keys(f"--select {name}", doc, "picks among the legs of per-leg runs")
    return candidates


def _candidates_ramp(candidates: dict[str, dict], ramp_s: float | None) -> float:
    """Return the one start ramp ``--select``'s candidates were calibrated at (and ``--ramp-s``'s)."""
    ramps = {n: _file_ramp(n, d) for n, d in candidates.items()}
    if len(set(ramps.values())) > 1 or (ramp_s is not None and set(ramps.values()) != {ramp_s}):
        raise ValueError(f"--select candidates were calibrated at other start ramps ({ramps}"
                         + ("" if ramp_s is None else f", --ramp-s {ramp_s}")
                         + "); select among runs of one ramp")
    return float(next(iter(ramps.values())))


def _check_mergeable(docs: dict[str, dict]) -> None:
    """Raise ValueError naming the first start ramp or loss setting in which twin JSONs differ."""
    (first_name, first), *rest = docs.items()
    for name, doc in rest:
        if bool(_trial_keys(doc)) != bool(_trial_keys(first)):
            per_trial, per_leg = (name, first_name) if _trial_keys(doc) else (first_name, name)
            raise ValueError(f"{per_trial} holds per-trial legs (calibrate --per-trial), "
                             f"{per_leg} none; merge runs of one kind")
        if _file_ramp(name, doc) != _file_ramp(first_name, first):
            raise ValueError(f"{name} was calibrated at another start ramp than {first_name} "
                             f"(ramp_s {doc['ramp_s']!r} against {first['ramp_s']!r}); merge "
                             "runs of one ramp")
        for key in sorted(set(first["loss"]) | set(doc["loss"])):
            if first["loss"].get(key) != doc["loss"].get(key):
                raise ValueError(
                    f"{name} was scored under another loss than {first_name} (loss.{key}: "
                    f"{doc['loss'].get(key)!r} against {first['loss'].get(key)!r}); re-score it "
                    "with --select under one loss before merging")


def _refuse_option_mixes(ap, args) -> None:
    """Exit through ``ap.error`` on options that do not go together or out of their range."""
    if (args.default_law is None) != (args.default_reason is None) or (
            args.default_law and not args.merge):
        ap.error("--default-law and --default-reason go together, with --merge")
    if args.law_by_acceptance is not None and not args.merge:
        ap.error("--law-by-acceptance chooses the law of a --merge")
    if (args.select_by != "loss" and not args.select) or args.select_starts < 0 or (
            args.select_starts and args.select_by != "acceptance"):
        ap.error("--select-by chooses how a --select picks; --select-starts N (N >= 0) goes "
                 "with --select-by acceptance")
    if args.realisations < 1:
        ap.error(f"--realisations must be >= 1, got {args.realisations}")
    if args.per_trial and (args.warm is None or args.select or args.merge or args.profile):
        ap.error("--per-trial is a search from --warm's legs (not --select, --merge, --profile)")
    if args.ramp_s is not None and (args.profile or args.merge or args.check_held_out):
        ap.error("--ramp-s is for a search or --select; --profile, --merge and --check-held-out "
                 "use the files' own")
    if args.ramp_s is not None and not args.ramp_s > 0:
        ap.error(f"--ramp-s must be > 0 s, got {args.ramp_s}")
    if args.held_out < 0:
        ap.error(f"--held-out must be >= 0, got {args.held_out}")
    _refuse_held_out_mixes(ap, args)


def _refuse_held_out_mixes(ap, args) -> None:
    """Exit through ``ap.error`` on held-out options that would be ignored or fail after a search."""
    if args.check_held_out:
        # each of these would be silently ignored (the check reads everything from the file)
        if args.profile or args.merge or args.select:
            ap.error("--check-held-out only prints the check of a written twin (not with "
                     "--profile, --merge or --select)")
        if args.held_out == 0:
            ap.error("--check-held-out checks on --held-out N >= 1 draws, got 0")
        if args.realisations != 1:
            ap.error("--check-held-out reads the draws a twin's search ran from its file, not "
                     f"from --realisations {args.realisations}")
    elif (args.held_out and args.realisations > HELD_OUT_FIRST
          and not (args.profile or args.merge or args.select)):
        # held_out_check would refuse it only after the search, losing the search
        ap.error(f"--realisations {args.realisations} runs the held-out draws (from "
                 f"{HELD_OUT_FIRST} on): search at most {HELD_OUT_FIRST} draws, or give "
                 "--held-out 0")


def _main(ap, args, argv) -> int:
    """:func:`main` once the loss's scales are set."""
    _refuse_option_mixes(ap, args)
    out_path = args.out or Path(__file__).with_name("data") / "souza2019_twin.json"
    if args.check_held_out:
        return _check_held_out(args.check_held_out, args.held_out)
    if args.profile:
        return _profile(args.profile, args.out or args.profile)
    if args.merge:
        return _merge(args, out_path)
    t_start = time.perf_counter()
    laws = {}
    ramp = twin_ramp_s() if args.ramp_s is None else args.ramp_s
    if args.select:
        candidates = _select_candidates(args.select)
        ramp = _candidates_ramp(candidates, args.ramp_s)
        for law in args.laws:
            t0 = time.perf_counter()
            laws[law] = select_legs(law, candidates, seeds=args.select_seeds, ramp_s=ramp,
                                    by=args.select_by, starts=args.select_starts)
            _add_full_path(law, laws[law], ramp)
            laws[law]["run_time_s"] = round(time.perf_counter() - t0, 1)
        args.laws = []
    warm_doc = read_twin(args.warm, "--warm") if args.warm else None
    if args.legs and warm_doc is None:
        ap.error("--legs needs --warm (the fit the other legs come from)")
    warm_ramp = None if warm_doc is None else _file_ramp(args.warm, warm_doc)
    if args.legs and warm_ramp != ramp:
        # the legs not searched are --warm's, fitted at its ramp: one file, one ramp
        raise ValueError(f"--legs keeps the other legs of {args.warm}, calibrated at a start "
                         f"ramp of {warm_ramp} s, not {ramp} s; give --ramp-s {warm_ramp} or "
                         "search every leg")
    for law in args.laws:
        t0 = time.perf_counter()
        fit = _search(args, law, warm_doc, ramp)
        _add_full_path(law, fit, ramp)
        if args.held_out:
            fit["held_out_check"] = held_out_check(
                law, leg_params(fit),
                fitted=args.realisations, held_out=args.held_out, ramp_s=ramp)
            print(_held_out_text(law, fit["held_out_check"]), file=sys.stderr, flush=True)
        fit["run_time_s"] = round(time.perf_counter() - t0, 1)
        if warm_doc is not None:
            fit["warm_from"] = warm_chain(args.warm, warm_doc, law)
        laws[law] = fit
        print(f"{law}: loss surrogate {fit['total_loss_surrogate']:.1f}, full path (seed 0) "
              f"{fit['total_loss_full_path']:.1f}, {fit['run_time_s']} s", file=sys.stderr,
              flush=True)
    selected = min(laws, key=lambda k: laws[k]["total_loss_full_path"])
    doc = {
        "provenance": "python -m pipeline.simulate.calibrate " + " ".join(argv or sys.argv[1:]),
        "fitted": list(TWIN_PARAMS), "fixed": TWIN_FIXED, "ramp_s": ramp,
        "loss": {"scales": SCALES, "miss_penalty": MISS_PENALTY, "fall_penalty": FALL_PENALTY,
                 "unsettled_penalty": UNSETTLED_PENALTY,
                 "loop": {"e_folds": LOOP_E_FOLDS, "penalty": LOOP_PENALTY,
                          "latency_s": LATENCY_MEAN_S, "pade_order": 2},
                 "search_aid": {"reach_per_deg": REACH_SLOPE_PER_DEG,
                                "reach_margin_deg": REACH_MARGIN_DEG,
                                "rise_per_v": RISE_SLOPE_PER_V, "rise_margin_vpp": RISE_MARGIN_VPP,
                                "settle_per_deg": SETTLE_SLOPE_PER_DEG,
                                "settle_tail_s": SETTLE_TAIL_S,
                                "hyperextension_penalty": HYPEREXTENSION_PENALTY},
                 "first_peak_drop": FIRST_PEAK_DROP,
                 "force_noise_seed": FORCE_NOISE_SEED,
                 "prior_log_sd": PRIOR_SD,
                 "hold_share_max": HOLD_SHARE_MAX,
                 "start": START, "bounds": BOUNDS},
        "search": {"generations": args.generations, "pop": args.pop, "seed": args.seed,
                   "explore": args.explore, "sd0": args.sd0, "legs": args.legs,
                   "per_trial": args.per_trial, "realisations": args.realisations,
                   "warm_ramp_s": warm_ramp,
                   "select": [str(f) for f in args.select or []]},
        "selected_law": selected, "run_time_s": round(time.perf_counter() - t_start, 1),
        "laws": laws,
    }
    _write(out_path, doc)
    print(f"selected law {selected}; wrote {out_path}", file=sys.stderr)
    return 0


def _search(args, law: str, warm_doc: dict | None, ramp: float) -> dict:
    """One law's search as the command line asks it (every leg, ``--legs``, or ``--per-trial``)."""
    warm = None
    if warm_doc and law in warm_doc["laws"]:
        warm = leg_params(warm_doc["laws"][law])
    if args.per_trial and warm is None:
        raise ValueError(f"--per-trial starts from the legs of {args.warm}, which has none "
                         f"under {law}; its laws: {sorted(warm_doc['laws'])}")
    fit = calibrate(law, generations=args.generations, pop=args.pop, seed=args.seed,
                    warm=warm, sd0=args.sd0, explore=args.explore, legs=args.legs,
                    ramp_s=ramp, per_trial=args.per_trial, realisations=args.realisations,
                    log=lambda s: print(s, file=sys.stderr, flush=True))
    if args.per_trial:  # the sessions run --warm's legs: the open-loop tests, any other trial
        sessions = sorted({t.leg for t in source_trials()} & set(warm))
        # with --legs, the trials not searched keep --warm's own legs where it has them
        kept = {k: {"params": v} for k, v in warm.items() if trial_key_leg(k) is not None}
        legs = {**{k: {"params": warm[k], "session_leg": True} for k in sessions}, **kept,
                **fit["legs"]}
        if args.legs:  # the whole twin re-scored as the search scored its part
            params = {k: v["params"] for k, v in legs.items()}
            fit = score_legs(law, params, _Problem(on_param_keys(source_trials(), params),
                                                   source_pairs(), law, ramp, args.realisations))
            legs = {k: {**v, **fit["legs"].get(k, {})} for k, v in legs.items()}
        return {**fit, "legs": legs}
    if args.legs:  # the other legs as the warm start has them, re-scored as the search scored
        return score_legs(law, {**warm, **leg_params(fit)},
                          _Problem(source_trials(), source_pairs(), law, ramp, args.realisations))
    return fit


def _write(path: Path, doc: dict) -> None:
    """Write ``doc`` as JSON, under a temporary name and then renamed into place."""
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())

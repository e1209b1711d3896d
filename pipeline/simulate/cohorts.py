"""The bundled cohorts: the Souza (2019) protocol, a small knee example and a small elbow cohort.

``simulate_cohort(cohort, out_dir, seed=...)`` builds the protocol (volunteers, sessions, trials),
draws each volunteer's leg and instruments from its own random stream
(``SeedSequence(seed, spawn_key=(volunteer, ...))``, so one volunteer's files do not depend on the
others), integrates every trial of the cohort in one batch (:mod:`pipeline.simulate.engine`) and
writes the folders with :mod:`pipeline.simulate.writers` (layouts in ``datasets/README.md``).
Knee sessions simulate a leg (:mod:`pipeline.simulate.leg`); elbow sessions
(``SessionDef.joint == "elbow"``) an arm (:mod:`pipeline.simulate.arm`, the Barbosa 2014 plants),
with the biceps as agonist and the triceps as antagonist.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from pipeline.analysis.metrics import stimulation_window
from pipeline.constants import (
    COHORTS,
    DEFAULT_BURST_HZ,
    DEFAULT_MAX_VPP,
    DEFAULT_PULSE_US,
    SOUZA2019_COHORTS,
)
from pipeline.simulate import writers
from pipeline.simulate.arm import ArmParams, arm_equilibrium_vpp, arm_linear_plant
from pipeline.simulate.elbow import ElbowBatch, ElbowParams
from pipeline.simulate.engine import DRIVE_EVERY, DT_S, BatchSpec, run_batch
from pipeline.simulate.instruments import (
    Goniometer,
    electrode_vpp,
    force_fluctuation,
    goniometer_noise,
    peak_detect,
    quantise,
)
from pipeline.simulate.leg import (
    KneeBatch,
    ShankParams,
    equilibrium_angle_deg,
    equilibrium_vpp,
    fatigue_after_rest,
    fatigue_factor,
    linearise,
    physical_truth,
    rest_angle_rad,
)
from pipeline.simulate.stimulator import CONTROL_LAWS, burst_times_s
from pipeline.simulate.truth import (
    emd_threshold,
    fit_first_order_truth,
    open_loop_emd,
    trial_metrics,
)
from pipeline.simulate.twin import (
    leg_key,
    trial_key,
    trial_key_leg,
    twin_default_law,
    twin_leg,
    twin_legs,
    twin_ramp_s,
)

__all__ = ["simulate_cohort", "write_sessions", "COHORTS", "TrialDef", "SessionDef", "souza2019_protocol",
           "example_protocol", "elbow_protocol"]

MAX_VPP = DEFAULT_MAX_VPP
BURST_HZ = DEFAULT_BURST_HZ
PULSE_US = DEFAULT_PULSE_US
PRE_STIM_S = 1.0
POST_STIM_S = 2.0
OL_STIM_S = 5.0
REST_S = 20 * 60.0
SIM_VERSION = "fes-sim/1"
SLOT_S = DT_S * DRIVE_EVERY
#: (agonist, antagonist) per joint: the scope channels C1, C2 and the truth's skin-scale keys.
MUSCLES = {"knee": ("quadriceps", "hamstrings"), "elbow": ("biceps", "triceps")}
#: Open-loop amplitude: the one whose fresh steady state is this far above rest, deg (the elbow's
#: is Barbosa's 45 deg target).
OL_TARGET_DEG = {"knee": 25.0, "elbow": 45.0}
#: The Barbosa plants are slow (dominant time constants 5-10 s): the elbow's open-loop step is held
#: about as long as the source's 30 s contractions.
ELBOW_OL_STIM_S = 30.0
#: Closed-loop elbow trials: PI settings that settle these plants need about 30-40 s.
ELBOW_CL_STIM_S = 45.0

# Souza (2019) Tabela 3; the source's conditions, written as the manifest's condition string.
_CONDITIONS = {1: "tetraplegic", 2: "tetraplegic", 3: "paraplegic", 4: "tetraplegic",
               5: "paraplegic", 6: "paraplegic", 7: "transverse myelitis", 8: "poliomyelitis",
               9: "paraplegic", 10: "stroke", 11: "healthy"}
# Hamstring fraction per q+i test (Tabela 32; test 21 is q+i with no ISQ given: 7 % assumed).
_ISQ = {6: 0.064, 14: 0.085, 15: 0.085, 21: 0.07, 23: 0.09, 38: 0.075, 40: 0.035}
# Stimulated durations of the prolonged tests (Tabelas 25-26, sec. 6.5); others about 30 s.
_DURATION_S = {4: 40.0, 15: 93.0, 23: 66.0, 27: 98.0, 46: 50.0}
# Test 46 settled at 45.4 s (Tabela 24), so it was stimulated for longer than the usual 30 s.
# Dates the source does not give (V3, V7 right): assigned, and flagged in truth.json.
_ASSIGNED_DATES = {(3, "right"): "2019-05-16", (3, "left"): "2019-05-17",
                   (7, "right"): "2019-05-29"}

# Nominal legs of the example cohort (the first random-search calibration of the souza2019
# volunteers, before the per-leg twin of pipeline.simulate.calibrate); each example volunteer
# draws its own leg around these values.
_NOMINAL = {
    1: dict(m_max_nm=23.48, v_th_vpp=25.828, v_sat_vpp=223.003, tau_act_s=2.466, b_nms=2.281, emd_s=0.091),
    2: dict(m_max_nm=11.948, v_th_vpp=34.992, v_sat_vpp=242.135, tau_act_s=4.858, b_nms=4.009, emd_s=0.109),
    3: dict(m_max_nm=21.043, v_th_vpp=51.833, v_sat_vpp=359.364, tau_act_s=4.744, b_nms=3.927, emd_s=0.125),
    4: dict(m_max_nm=24.332, v_th_vpp=33.708, v_sat_vpp=262.916, tau_act_s=1.314, b_nms=4.428, emd_s=0.16),
    5: dict(m_max_nm=17.893, v_th_vpp=66.265, v_sat_vpp=279.074, tau_act_s=1.393, b_nms=3.431, emd_s=0.181),
    6: dict(m_max_nm=23.311, v_th_vpp=25.828, v_sat_vpp=223.003, tau_act_s=4.15, b_nms=2.781, emd_s=0.091),
    7: dict(m_max_nm=17.784, v_th_vpp=15.714, v_sat_vpp=235.203, tau_act_s=4.846, b_nms=2.488, emd_s=0.084),
    8: dict(m_max_nm=21.452, v_th_vpp=30.445, v_sat_vpp=334.783, tau_act_s=1.185, b_nms=4.315, emd_s=0.145),
    9: dict(m_max_nm=8.712, v_th_vpp=50.839, v_sat_vpp=228.155, tau_act_s=1.748, b_nms=3.592, emd_s=0.137),
    10: dict(m_max_nm=23.637, v_th_vpp=44.264, v_sat_vpp=215.634, tau_act_s=0.756, b_nms=4.446, emd_s=0.185),
    11: dict(m_max_nm=18.854, v_th_vpp=50.367, v_sat_vpp=234.866, tau_act_s=1.078, b_nms=3.939, emd_s=0.17),
}

_LAW_TEXT = {"ip": "PI I-P", "pi": "PI error-based,", "isa": "PI ISA form,"}
#: The manifest's PI ``form`` (:data:`pipeline.controllers.PI_FORMS`) of each simulator law;
#: None for the printed I-P law, which a manifest states by omitting ``form`` (its default).
MANIFEST_PI_FORM = {"ip": None, "pi": "error", "isa": "isa"}

# Custom log layout used by one session of each cohort (a lab with its own column names).
CUSTOM_COLUMNS = {"time": "tempo_s", "angle": "goniometro_adc", "command": "quadriceps_V",
                  "setpoint": "alvo_graus", "antagonist": "isquiotibiais_V", "stim": "estimulo"}


@dataclass(frozen=True)
class TrialDef:
    """One trial of the protocol (``kind`` open_loop trials use ``v_ol_vpp`` = None: chosen).

    ``leg`` holds the twin parameters (:data:`pipeline.simulate.twin.TWIN_PARAMS`) of this
    trial's own leg, on a twin session only; None: the trial runs the session's leg.
    """

    id: str
    kind: str
    muscles: str = "q"
    kc: float | None = None
    tc: float | None = None
    target_deg: float | None = None
    ratio: float = 0.0
    stim_s: float = 30.0
    source_test: int | None = None
    force_slip: bool | None = None
    leg: dict | None = None


@dataclass(frozen=True)
class SessionDef:
    """One session folder: who, when, which joint and side, how its logs are written, its trials.

    ``nominal`` holds the leg's nominal values (knee) or ``barbosa=(current_ma, subject)``
    (elbow, a key of :data:`pipeline.simulate.elbow.BARBOSA_PLANTS`). ``law`` is the control law
    the stimulator runs (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`); ``ramp_s`` the
    pulse generator's start ramp (None: drawn per session). ``twin`` marks a calibrated leg
    (``nominal`` holds its fitted parameters, used as they are: :func:`twin_leg`); only a twin
    session's trials may have a leg of their own (``TrialDef.leg``).
    """

    volunteer: str
    volunteer_no: int
    name: str
    date: dt.date
    side: str
    condition: str
    trials: tuple[TrialDef, ...]
    log_period_s: float = 0.05
    sep: str = ";"
    decimal: str = ","
    angle_unit: str = "deg"
    columns: dict | None = None
    declare_dialect: bool = False
    comments: bool = False
    date_assigned: bool = False
    scope_times: int = 20000
    nominal: dict = field(default_factory=dict)
    joint: str = "knee"
    law: str = "ip"
    ramp_s: float | None = None
    twin: bool = False

    def __post_init__(self):
        if self.joint not in MUSCLES:
            raise ValueError(f"SessionDef.joint must be one of {sorted(MUSCLES)}, got {self.joint!r}")
        if self.law not in CONTROL_LAWS:
            raise ValueError(f"SessionDef.law must be one of {CONTROL_LAWS}, got {self.law!r}")
        own = [t.id for t in self.trials if t.leg is not None]
        if own and not self.twin:
            raise ValueError(f"session {self.volunteer}/{self.name}: trials {own} have a leg of "
                             "their own, which only a twin session (twin=True) can run")


def _souza_rows() -> list[dict]:
    text = resources.files("pipeline.simulate").joinpath("data/souza2019_tests.csv").read_text(
        encoding="utf-8")
    return list(csv.DictReader(text.splitlines()))


def souza2019_protocol(law: str | None = None, legs: dict | None = None,
                       ramp_s: float | None = None) -> list[SessionDef]:
    """Build the 46 trials of Souza (2019), grouped into sessions by volunteer, leg and date.

    Parameters
    ----------
    law : str, optional
        Control law the stimulator runs (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`);
        default the calibrated one (:func:`pipeline.simulate.twin.twin_default_law`).
    legs : dict, optional
        Leg key -> fitted parameters (:func:`pipeline.simulate.twin.twin_leg`); default the
        legs calibrated under ``law`` (package data). Beside them, a trial key
        (:func:`pipeline.simulate.twin.trial_key`, ``"V02_right#8"``) gives that source test its
        own leg; the session's open-loop test and its trials without one run the leg key's.
    ramp_s : float, optional
        The pulse generator's start ramp of every session, s; default the ramp the package's
        legs were calibrated at (:func:`pipeline.simulate.twin.twin_ramp_s`). Legs calibrated at
        another ramp (``calibrate --ramp-s``) need theirs.
    """
    law = twin_default_law() if law is None else law
    if legs is None:
        legs = twin_legs(law)
    ramp_s = twin_ramp_s() if ramp_s is None else float(ramp_s)
    if not ramp_s > 0:
        raise ValueError(f"ramp_s must be > 0 s, got {ramp_s}")
    groups: dict[tuple, list[dict]] = {}
    for row in _souza_rows():
        v, side = int(row["volunteer"]), row["leg"]
        date = row["date"] or _ASSIGNED_DATES[(v, side)]
        groups.setdefault((v, side, date), []).append(row)
    _check_trial_keys(legs, groups)
    sessions = []
    for n_session, ((v, side, date), rows) in enumerate(groups.items()):
        trials = [TrialDef(id="ol", kind="open_loop", stim_s=OL_STIM_S)]
        for row in rows:
            test = int(row["test"])
            notes = row["notes"]
            target = 22.0 if "target 22" in notes else 40.0 if "target 40" in notes else 30.0
            trials.append(TrialDef(
                id=f"t{test:02d}", kind="closed_loop", muscles=row["muscles"],
                kc=float(row["Kc"]), tc=float(row["Tc"]), target_deg=target,
                ratio=_ISQ.get(test, 0.0), stim_s=_DURATION_S.get(test, 30.0), source_test=test,
                leg=legs.get(trial_key(leg_key(v, side), test))))
        custom = (v, side) == (3, "right")
        dotted = (v, side, date) == (6, "left", "2019-05-02")
        sessions.append(SessionDef(
            volunteer=f"V{v:02d}", volunteer_no=v, name=f"{date}_{side}",
            date=dt.date.fromisoformat(date), side=side, condition=_CONDITIONS[v],
            trials=tuple(trials), log_period_s=0.1 if n_session % 3 == 2 else 0.05,
            sep="," if dotted else ";", decimal="." if dotted else ",",
            angle_unit="counts" if custom else "deg", columns=CUSTOM_COLUMNS if custom else None,
            declare_dialect=custom, comments=v in (1, 7),
            date_assigned=not rows[0]["date"], nominal=legs[leg_key(v, side)], law=law,
            ramp_s=ramp_s, twin=True))
    return sessions


def _check_trial_keys(legs: dict, groups: dict[tuple, list[dict]]) -> None:
    """Refuse trial keys (:func:`trial_key`) that name no source test of their leg, or lack their leg key."""
    known = {trial_key(leg_key(v, side), int(row["test"]))
             for (v, side, _date), rows in groups.items() for row in rows}
    own = {k: trial_key_leg(k) for k in legs if trial_key_leg(k) is not None}
    unknown = sorted(k for k in own if k not in known)
    if unknown:
        raise ValueError(f"legs: trial keys {unknown} name no source test of their leg "
                         "(souza2019_tests.csv)")
    orphans = sorted(k for k, leg in own.items() if leg not in legs)
    if orphans:
        raise ValueError(f"legs: trial keys {orphans} have no leg key "
                         f"{sorted({own[k] for k in orphans})} beside them")


def example_protocol() -> list[SessionDef]:
    """Two volunteers, one session each: the open-loop test and two closed-loop trials."""
    nominal = _NOMINAL[1]
    s1 = SessionDef(
        volunteer="V01", volunteer_no=1, name="2019-05-03_right", date=dt.date(2019, 5, 3),
        side="right", condition="tetraplegic", log_period_s=0.05, comments=True,
        scope_times=10000, nominal=nominal,
        trials=(TrialDef(id="ol", kind="open_loop", stim_s=OL_STIM_S),
                TrialDef(id="t01", kind="closed_loop", kc=2.11, tc=3.20, target_deg=30.0),
                TrialDef(id="t02", kind="closed_loop", muscles="q+i", kc=2.11, tc=3.20,
                         target_deg=30.0, ratio=0.065)))
    s2 = SessionDef(
        volunteer="V02", volunteer_no=2, name="2019-05-23_right", date=dt.date(2019, 5, 23),
        side="right", condition="tetraplegic", log_period_s=0.1, sep=",", decimal=".",
        angle_unit="counts", columns=CUSTOM_COLUMNS, declare_dialect=True, scope_times=10000,
        nominal=_NOMINAL[2],
        trials=(TrialDef(id="ol", kind="open_loop", stim_s=OL_STIM_S),
                TrialDef(id="t01", kind="closed_loop", kc=1.78, tc=2.74, target_deg=30.0),
                TrialDef(id="t02", kind="closed_loop", kc=3.21, tc=1.79, target_deg=30.0,
                         force_slip=True)))
    return [s1, s2]


def elbow_protocol() -> list[SessionDef]:
    """Build the elbow cohort: two healthy volunteers, one right-arm session each.

    The Barbosa 2014 plants of subject 1 at 36 mA and subject 2 at 50 mA: a 30 s open-loop biceps step, then 45 s PI trials with the
    biceps alone and with the triceps as antagonist (40 % of the biceps voltage), target 45 deg.
    The PI settings (Kc Vpp/(deg s), Tc s) were chosen by a scan of the simulated arms: Tc near
    the plants' dominant time constant, the slowest Kc that settles within the trial.
    """
    def session(no, date, key, period, trials):
        return SessionDef(
            volunteer=f"E{no:02d}", volunteer_no=100 + no, name=f"{date}_right",
            date=dt.date.fromisoformat(date), side="right", condition="healthy",
            log_period_s=period, scope_times=10000, nominal={"barbosa": key}, joint="elbow",
            trials=(TrialDef(id="ol", kind="open_loop", muscles="biceps", stim_s=ELBOW_OL_STIM_S),
                    *trials))

    def pi(tid, muscles, kc, tc, ratio=0.0):
        return TrialDef(id=tid, kind="closed_loop", muscles=muscles, kc=kc, tc=tc,
                        target_deg=45.0, ratio=ratio, stim_s=ELBOW_CL_STIM_S)

    return [
        session(1, "2014-02-10", (36, 1), 0.05,
                (pi("t01", "biceps", 0.7, 6.5), pi("t02", "biceps+triceps", 0.7, 6.5, 0.4))),
        session(2, "2014-02-12", (50, 2), 0.1,
                (pi("t01", "biceps", 0.4, 6.5), pi("t02", "biceps+triceps", 0.7, 8.0, 0.4))),
    ]


def _draw_arm(nominal: dict, rng: np.random.Generator) -> ArmParams:
    """Draw an arm: the session's Barbosa plant as printed, electrode and physiology drawn around it."""
    plant = ElbowParams.from_barbosa(
        *nominal["barbosa"], delay_s=0.0, i_th_ma=float(rng.uniform(8.0, 12.0)),
        load_kohm=float(rng.uniform(0.9, 1.1)), triceps_gain=float(rng.uniform(0.6, 1.0)))
    return ArmParams(
        plant=plant, emd_s=float(rng.uniform(0.2, 0.5)), fatigue_min=float(rng.uniform(0.5, 0.75)),
        fatigue_tau_s=float(rng.uniform(60, 150)), recovery_tau_s=float(rng.uniform(400, 900)),
        force_cv=float(rng.uniform(0.02, 0.05)), force_tau_s=float(rng.uniform(0.6, 1.6)))


def _draw_leg(nominal: dict, rng: np.random.Generator) -> ShankParams:
    """Draw a leg around the volunteer's nominal values: anthropometry, passive and muscle properties."""
    def jitter(v, sd):
        return float(v * math.exp(rng.normal(0.0, sd)))

    mass = jitter(4.37, 0.1)
    length = jitter(0.238, 0.04)
    v_th = jitter(nominal["v_th_vpp"], 0.08)
    return ShankParams(
        j_kgm2=0.362 * (mass / 4.37) * (length / 0.238) ** 2, m_kg=mass, l_m=length,
        b_nms=jitter(nominal["b_nms"], 0.08), lam_nm=jitter(41.208, 0.1),
        tau_act_s=jitter(nominal["tau_act_s"], 0.08), emd_s=jitter(nominal["emd_s"], 0.15),
        m_max_nm=jitter(nominal["m_max_nm"], 0.06) * (mass * length) / (4.37 * 0.238),
        v_th_vpp=v_th, v_sat_vpp=v_th + jitter(nominal["v_sat_vpp"] - nominal["v_th_vpp"], 0.08),
        fatigue_min=float(rng.uniform(0.3, 0.55)), fatigue_tau_s=float(rng.uniform(60, 150)),
        recovery_tau_s=float(rng.uniform(400, 900)),
        c_ham_nm_per_vpp=float(rng.uniform(0.05, 0.11)), b_cc_s_per_rad=float(rng.uniform(0.3, 0.9)),
        force_cv=float(rng.uniform(0.02, 0.06)), force_tau_s=float(rng.uniform(0.6, 1.6)))


@dataclass
class _Planned:
    """A trial with everything drawn: the batch row and what the writers need afterwards."""

    session: int
    trial: TrialDef
    law: str
    rng: np.random.Generator
    leg: ShankParams | ArmParams
    gon: Goniometer
    ts_s: float
    n_rows: int
    k_on: int
    n_stim: int
    v_ol: float
    ramp_s: float
    latency_s: float
    f0: float
    f_end: float
    start: dt.datetime
    noise: np.ndarray
    slip: np.ndarray
    slips: list
    force: np.ndarray


def _plan(sessions: list[SessionDef], seed: int):
    planned, session_draws = [], []
    for si, s in enumerate(sessions):
        side_key = 0 if s.side == "right" else 1
        leg_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(s.volunteer_no, side_key)))
        if s.twin:
            leg = twin_leg(s.nominal)
        else:
            leg = (_draw_arm if s.joint == "elbow" else _draw_leg)(s.nominal, leg_rng)
        srng = np.random.default_rng(np.random.SeedSequence(
            seed, spawn_key=(s.volunteer_no, side_key, s.date.toordinal())))
        gon = Goniometer(zero_count=int(srng.integers(470, 560)),
                         mount_deg=float(srng.uniform(-4.0, 4.0)),
                         noise_sd_deg=float(srng.uniform(0.08, 0.25)), slip_p=0.1)
        draws = {"ramp_s": float(srng.uniform(0.6, 1.5)),
                 "skin_q": float(srng.uniform(0.8, 0.97)), "skin_h": float(srng.uniform(0.8, 0.97)),
                 "scope_noise_v": float(srng.uniform(0.03, 0.12)),
                 "tek_serial": f"C0{int(srng.integers(10000, 99999))}"}
        if s.ramp_s is not None:
            draws["ramp_s"] = float(s.ramp_s)  # drawn all the same: the stream stays as it was
        session_draws.append((leg, gon, draws))
        v_ol = (arm_equilibrium_vpp if s.joint == "elbow" else equilibrium_vpp)(
            OL_TARGET_DEG[s.joint], leg)
        v_ol = MAX_VPP if math.isnan(v_ol) else min(MAX_VPP, 5.0 * math.ceil(v_ol / 5.0))
        fatigue = 1.0
        clock = dt.datetime.combine(s.date, dt.time(9, 0))
        for ti, trial in enumerate(s.trials):
            trng = np.random.default_rng(np.random.SeedSequence(
                seed, spawn_key=(s.volunteer_no, side_key, s.date.toordinal(), ti + 1)))
            ts = s.log_period_s
            k_on = int(round(PRE_STIM_S / ts))
            n_stim = int(round(trial.stim_s / ts))
            n_rows = k_on + n_stim + int(round(POST_STIM_S / ts))
            noise, slip, slips = goniometer_noise(gon, n_rows, (k_on, k_on + n_stim), trng,
                                                  force_slip=trial.force_slip)
            # a trial with a leg of its own fatigues and recovers as that leg does
            trial_leg = leg if trial.leg is None else _own_leg(s, trial)
            f_end = float(fatigue_factor(trial.stim_s, fatigue, trial_leg))
            n_slots = int(math.ceil(n_rows * ts / SLOT_S)) + 1
            force = force_fluctuation(n_slots, SLOT_S, sd=trial_leg.force_cv,
                                      tau_s=trial_leg.force_tau_s, rng=trng)
            planned.append(_Planned(
                session=si, trial=trial, law=s.law, rng=trng, leg=trial_leg, gon=gon, ts_s=ts,
                n_rows=n_rows, k_on=k_on, n_stim=n_stim, v_ol=v_ol, ramp_s=draws["ramp_s"],
                latency_s=float(trng.uniform(0.005, 0.03)), f0=fatigue, f_end=f_end,
                start=clock, noise=noise, slip=slip, slips=slips, force=force))
            fatigue = fatigue_after_rest(f_end, REST_S, trial_leg)
            clock = clock + dt.timedelta(seconds=round(n_rows * ts + REST_S))
    return planned, session_draws


def _own_leg(s: SessionDef, trial: TrialDef) -> ShankParams:
    """Return the twin leg of a trial's own parameters (``TrialDef.leg``), naming it if refused."""
    try:
        return twin_leg(trial.leg)
    except ValueError as exc:
        raise ValueError(f"session {s.volunteer}/{s.name}, trial {trial.id}'s own leg: {exc}") from None


def _batch(planned: list[_Planned]) -> BatchSpec:
    n_max = max(p.n_rows for p in planned)

    def col(fn, dtype=float):
        return np.array([fn(p) for p in planned], dtype=dtype)

    def rows(name):
        out = np.zeros((n_max, len(planned)))
        for i, p in enumerate(planned):
            out[: p.n_rows, i] = getattr(p, name)
        return out

    closed = col(lambda p: p.trial.kind == "closed_loop", bool)
    force = np.zeros((max(p.force.size for p in planned), len(planned)))
    for i, p in enumerate(planned):
        force[: p.force.size, i] = p.force
    return BatchSpec(
        ts_s=col(lambda p: p.ts_s), n_rows=col(lambda p: p.n_rows, np.int64),
        k_on=col(lambda p: p.k_on, np.int64), n_stim_rows=col(lambda p: p.n_stim, np.int64),
        closed=closed, kc=col(lambda p: p.trial.kc or 0.0), tc=col(lambda p: p.trial.tc or 0.0),
        target_deg=col(lambda p: p.trial.target_deg or 0.0), v_ol_vpp=col(lambda p: p.v_ol),
        ratio=col(lambda p: p.trial.ratio), ramp_s=col(lambda p: p.ramp_s),
        max_vpp=np.full(len(planned), MAX_VPP),
        delay_s=col(lambda p: p.latency_s + p.leg.emd_s), f0=col(lambda p: p.f0),
        fatigue_min=col(lambda p: p.leg.fatigue_min), fatigue_tau_s=col(lambda p: p.leg.fatigue_tau_s),
        noise_deg=rows("noise"), slip_deg=rows("slip"), mount_deg=col(lambda p: p.gon.mount_deg),
        deg_per_count=col(lambda p: p.gon.deg_per_count), force_noise=force,
        law=col(lambda p: CONTROL_LAWS.index(p.law), np.int64))


def _bursts(p: _Planned, u_rows: np.ndarray):
    """Burst onsets (trial clock) and the amplitude the stimulator gave each, Vpp."""
    t_on = p.k_on * p.ts_s
    t_off = (p.k_on + p.n_stim) * p.ts_s
    tb = burst_times_s(t_on + p.latency_s, t_off + p.latency_s, BURST_HZ)
    t_ctrl = tb - p.latency_s
    k = np.clip(np.floor(t_ctrl / p.ts_s + 1e-9).astype(np.int64), 0, p.n_rows - 1)
    ramp = np.clip((t_ctrl - t_on) / p.ramp_s, 0.0, 1.0)
    return tb, np.clip(u_rows[k], 0.0, MAX_VPP) * ramp


def _scope_capture(p: _Planned, tb, amp, draws, *, n_times: int, div_s: float, pre_div: float,
                   trigger_v: float):
    """Peak-detect acquisition of both electrode channels; t = 0 at the trigger burst."""
    rng = p.rng
    vq = electrode_vpp(amp, draws["skin_q"], rng)
    vh = electrode_vpp(amp * p.trial.ratio, draws["skin_h"], rng)
    hit = np.nonzero(vq / 2 >= trigger_v)[0]
    t_trig = float(tb[hit[0]] if hit.size else tb[0])
    window = 10 * div_s
    dt_s = window / n_times
    t0 = -pre_div * div_s
    noise = draws["scope_noise_v"]
    c1 = peak_detect(t0, dt_s, n_times, tb - t_trig, vq, noise_sd_v=noise, rng=rng)
    c2 = peak_detect(t0, dt_s, n_times, tb - t_trig, vh, noise_sd_v=noise * 0.5, rng=rng)
    return t_trig, t0, dt_s, c1, c2, vq


def _leg_truth(leg: ShankParams) -> dict:
    """Return a knee leg as truth.json records it: its parameters and its rest angle, deg."""
    return {**leg.to_dict(), "rest_angle_deg": math.degrees(rest_angle_rad(leg))}


def _write_session(root: Path, s: SessionDef, trials: list[_Planned], result, cols: np.ndarray,
                   leg: ShankParams | ArmParams, gon: Goniometer, draws: dict, seed: int,
                   cohort: str) -> Path:
    folder = root / s.volunteer / s.name
    agonist, antagonist = MUSCLES[s.joint]
    elbow = s.joint == "elbow"

    def plant_at(theta_deg, fatigue=1.0, ratio=0.0, limb=leg):
        if elbow:
            return arm_linear_plant(theta_deg, limb, fatigue=fatigue, triceps_ratio=ratio)
        return linearise(limb, theta_deg, fatigue=fatigue, ham_ratio=ratio).to_dict()

    folder.mkdir(parents=True, exist_ok=True)
    names = {**writers.DEFAULT_COLUMNS, **(s.columns or {})}
    manifest_trials, truth_trials = [], []
    for p, c in zip(trials, cols, strict=True):
        tr = p.trial
        n = p.n_rows
        t = np.round(np.arange(n) * p.ts_s, 3)  # exactly the times the log holds
        counts = result.counts[:n, c]
        angle_meas = counts * gon.deg_per_count
        out = result.out_vpp[:n, c]
        u = result.u[:n, c]
        stim = (np.arange(n) >= p.k_on) & (np.arange(n) < p.k_on + p.n_stim)
        ant = np.round(out * tr.ratio, 2)
        setpoint = np.full(n, tr.target_deg if tr.kind == "closed_loop" else 0.0)
        log_name = f"{tr.id}_log.csv"
        comments = ()
        if s.comments:
            comments = (f"FES controller log; volunteer {s.volunteer}; trial {tr.id}",
                        f"Kc={tr.kc} Tc={tr.tc} Ts={p.ts_s} s" if tr.kind == "closed_loop"
                        else f"open-loop test, {p.v_ol:.0f} Vpp for {tr.stim_s:.0f} s")
        writers.write_controller_log(
            folder / log_name, t_s=t,
            angle=counts + gon.zero_count if s.angle_unit == "counts" else angle_meas,
            command_vpp=out, setpoint_deg=setpoint, antagonist_vpp=ant, stim=stim,
            columns=names, sep=s.sep, decimal=s.decimal, angle_unit=s.angle_unit,
            comments=comments)
        t_on, t_off = stimulation_window(t, stim, out)
        tb, amp = _bursts(p, u)
        entry = {"id": tr.id, "kind": tr.kind, "muscles": tr.muscles}
        truth = {"id": tr.id, "kind": tr.kind, "source_test": tr.source_test,
                 "start": p.start.isoformat(), "log_period_s": p.ts_s, "stim_on_s": t_on,
                 "stim_off_s": t_off, "stim_duration_s": tr.stim_s,
                 "fatigue_start": p.f0, "fatigue_end": p.f_end,
                 "latency_s": p.latency_s, "total_delay_s": p.latency_s + p.leg.emd_s,
                 # The recording's onset threshold, which the EMD truth uses (emd_threshold).
                 "emd_threshold_deg": emd_threshold(t, angle_meas, t_on)}
        if tr.leg is not None:  # the trial ran a leg of its own, not the session's "leg"
            truth.update(own_leg=True, leg=_leg_truth(p.leg))
        if tr.kind == "closed_loop":
            entry.update(target_deg=tr.target_deg, antagonist_ratio=tr.ratio,
                         controller={"type": "pi", "kc": tr.kc, "tc": tr.tc})
            if MANIFEST_PI_FORM[s.law] is not None:
                entry["controller"]["form"] = MANIFEST_PI_FORM[s.law]
            scope_name = f"{tr.id}_scope.csv"
            # the capture (10 divisions, one before the trigger) covers the whole stimulation
            div_s = (20.0 if tr.stim_s > 85 else 10.0 if tr.stim_s > 45
                     else 4.0 if s.scope_times <= 10000 else 5.0)
            t_trig, t0, dt_s, c1, c2, vq = _scope_capture(
                p, tb, amp, draws, n_times=s.scope_times, div_s=div_s, pre_div=1.0,
                trigger_v=1.0)
            t_scope = t0 + dt_s * np.arange(s.scope_times)
            writers.write_rohde_schwarz_csv(
                folder / scope_name, t_s=t_scope, channels={"C1": c1, "C2": c2},
                max_first=p.rng.random(s.scope_times) < 0.5)
            entry["scope"] = {"file": scope_name, "format": "rohde_schwarz",
                              "channels": {"C1": agonist, "C2": antagonist}}
            metrics = trial_metrics(t, result.angle_true_deg[:n, c], out, tr.target_deg, t_on,
                                    t_off, recorded_deg=angle_meas, envelope_t_s=tb,
                                    envelope_vpp=vq)
            # the rise of the true electrode envelope (what the scope measures), kept apart from
            # the log-based metrics that the accuracy comparisons iterate over
            truth["measured"] = {"delta_v_vpp": metrics.pop("delta_v_measured_vpp"),
                                 "source": "electrode envelope (burst amplitudes x skin scale)"}
            truth["metrics"] = metrics
            truth["plant_at_target"] = plant_at(tr.target_deg, p.f0, tr.ratio, p.leg)
            if not elbow:
                truth["physical"] = physical_truth(p.leg, tr.target_deg, latency_s=p.latency_s,
                                                   fatigue=p.f0, ham_ratio=tr.ratio)
        else:
            scope_name = f"{tr.id}_CH1.CSV"
            n_pairs = 1250
            t_trig, t0, dt_s, c1, _, _ = _scope_capture(p, tb, amp, draws, n_times=n_pairs,
                                                         div_s=1.0, pre_div=1.0, trigger_v=1.0)
            step = 50.0 / 25  # 8-bit scope: 25 levels per division at 50 V/div
            interleaved = np.empty(2 * n_pairs)
            interleaved[0::2] = quantise(np.clip(c1[0], -250, 250), step)
            interleaved[1::2] = quantise(np.clip(c1[1], -250, 250), step)
            writers.write_tektronix_csv(
                folder / scope_name, samples=interleaved, sample_interval_s=dt_s / 2,
                trigger_point=int(round(-t0 / (dt_s / 2))), vertical_scale_v=50.0,
                horizontal_scale_s=1.0, serial=draws["tek_serial"])
            entry["scope"] = {"file": scope_name, "format": "tektronix",
                              "channels": {"CH1": agonist}}
            rel = result.angle_true_deg[:n, c] - result.angle_true_deg[0, c]
            truth["open_loop_vpp"] = p.v_ol
            truth["metrics"] = {"emd_s": open_loop_emd(t, result.angle_true_deg[:n, c], out,
                                                         t_on, t_off, recorded_deg=angle_meas)}
            truth["first_order"] = fit_first_order_truth(t, out, rel)
            truth[f"plant_at_{OL_TARGET_DEG[s.joint]:.0f}deg"] = plant_at(OL_TARGET_DEG[s.joint],
                                                                       p.f0, limb=p.leg)
            if not elbow:
                # the operating point of the open-loop test: the angle its amplitude holds
                theta_op = equilibrium_angle_deg(p.v_ol, p.leg, fatigue=p.f0)
                if math.isnan(theta_op):  # held beyond the horizontal: no small-signal point
                    theta_op = OL_TARGET_DEG[s.joint]
                truth["physical"] = physical_truth(p.leg, theta_op, latency_s=p.latency_s,
                                                   fatigue=p.f0)
        entry["log"] = log_name
        entry["start"] = p.start
        truth["scope"] = {"file": scope_name, "t0_trial_s": t_trig, "alignment_offset_s": t_trig,
                          "first_burst_trial_s": float(tb[0]), "dt_s": dt_s,
                          f"skin_scale_{agonist}": draws["skin_q"],
                          f"skin_scale_{antagonist}": draws["skin_h"],
                          "noise_sd_v": draws["scope_noise_v"]}
        truth["slips"] = [{"t_s": float(t[e["row"]]), "offset_deg": e["offset_deg"]}
                          for e in p.slips]
        truth["command_saturated_fraction"] = float(np.mean(u[stim] > MAX_VPP)) if stim.any() else 0.0
        manifest_trials.append(entry)
        truth_trials.append(truth)

    manifest = {"schema": "fes-session/1", "volunteer": s.volunteer, "date": s.date,
                "side": s.side, "joint": s.joint, "condition": s.condition}
    if s.angle_unit == "counts":
        manifest["goniometer"] = {"deg_per_count": gon.deg_per_count, "zero_count": gon.zero_count}
    manifest["stimulator"] = {"max_vpp": MAX_VPP, "burst_hz": int(BURST_HZ), "pulse_us": int(PULSE_US)}
    if s.declare_dialect or s.columns:
        lf = {"sep": s.sep, "decimal": s.decimal, "angle_unit": s.angle_unit}
        if s.columns:
            lf["columns"] = dict(s.columns)
        manifest["log_format"] = lf
    manifest["trials"] = manifest_trials
    writers.write_session_toml(folder / "session.toml", manifest, comments=(
        f"Simulated session ({cohort} cohort, seed {seed}); ground truth in truth.json",))
    truth_doc = {
        "schema": SIM_VERSION, "cohort": cohort, "seed": seed, "volunteer": s.volunteer,
        "session": s.name, "date_assigned": s.date_assigned,
        "integration": {"dt_s": 1e-3, "drive_update_s": 1e-2, "method": "semi-implicit Euler"},
        **({"arm": leg.to_dict(), "plant_fresh_at_45deg": plant_at(45.0)} if elbow else
           {"leg": _leg_truth(leg),
            "plant_fresh_at_30deg": plant_at(30.0)}),
        "goniometer": {**gon.to_dict(), "quantisation_step_deg": gon.deg_per_count},
        "stimulator": {"max_vpp": MAX_VPP, "burst_hz": BURST_HZ, "pulse_us": PULSE_US,
                       "ramp_s": draws["ramp_s"], "law": s.law,
                       "controller": f"{_LAW_TEXT[s.law]} Tustin, no anti-windup"},
        "noise": {"angle_noise_sd_deg": gon.noise_sd_deg,
                  "quantisation_step_deg": gon.deg_per_count,
                  "voltage_noise_sd_v": draws["scope_noise_v"]},
        "trials": truth_trials,
    }
    writers.write_json(folder / "truth.json", truth_doc)
    return folder


def simulate_cohort(cohort: str, out_dir, *, seed: int = 0, law: str | None = None) -> list[Path]:
    """Write a simulated cohort of session folders under ``out_dir``.

    Parameters
    ----------
    cohort : {"souza2019", "souza2019-trials", "example", "elbow"}
        ``souza2019``: the 46 trials of Souza (2019), 11 volunteers, each session opening with
        its open-loop test, each leg calibrated to its trials; ``souza2019-trials``: the same
        protocol with every trial on a leg of its own, calibrated to that trial
        (docs/simulation.md, "A leg per trial"); ``example``: 2 volunteers, one session each (open-loop test and two
        closed-loop trials); ``elbow``: 2 volunteers, one arm session each (biceps open-loop
        step, PI trials with the biceps and with biceps + triceps; :func:`elbow_protocol`).
    out_dir : path-like
        Root folder; ``<volunteer>/<session>/`` folders are created in it.
    seed : int
        Seed of every random draw (identical seeds give byte-identical files).
    law : {"ip", "pi", "isa"}, optional
        Control law of the stimulator (:data:`pipeline.simulate.stimulator.CONTROL_LAWS`), for
        the souza2019 cohorts only: their legs are the ones calibrated under that law. Default:
        the law the calibration selected (:func:`pipeline.simulate.twin.twin_default_law`); the
        other cohorts run the printed I-P law.

    Returns
    -------
    list of Path
        The session folders written, in protocol order.
    """
    if cohort not in COHORTS:
        raise ValueError(f"cohort must be one of {COHORTS}, got {cohort!r}")
    if law is not None and cohort not in SOUZA2019_COHORTS:
        raise ValueError(f"law applies to the souza2019 cohorts only, got cohort {cohort!r}")
    if law is not None and law not in CONTROL_LAWS:
        raise ValueError(f"law must be one of {CONTROL_LAWS}, got {law!r}")
    if cohort in SOUZA2019_COHORTS:
        per_trial = cohort == "souza2019-trials"
        law = twin_default_law(per_trial) if law is None else law
        sessions = souza2019_protocol(law=law, legs=twin_legs(law, per_trial),
                                      ramp_s=twin_ramp_s(per_trial))
    else:
        sessions = {"example": example_protocol, "elbow": elbow_protocol}[cohort]()
    return write_sessions(sessions, out_dir, seed=seed, cohort=cohort)


def write_sessions(sessions: list[SessionDef], out_dir, *, seed: int, cohort: str) -> list[Path]:
    """Simulate and write the given sessions (any protocol) under ``out_dir``.

    See :func:`simulate_cohort`. A session's files depend only on its own definition and the seed;
    the sessions must share one joint (one batch integrates one plant model).
    """
    joints = {s.joint for s in sessions}
    if len(joints) != 1:
        raise ValueError(f"write_sessions: the sessions mix joints {sorted(joints)}; "
                         "simulate each joint in its own call")
    planned, draws = _plan(sessions, int(seed))
    limbs = [p.leg for p in planned]
    plant = ElbowBatch([a.plant for a in limbs]) if joints == {"elbow"} else KneeBatch(limbs)
    result = run_batch(plant, _batch(planned))
    root = Path(out_dir)
    folders = []
    for si, s in enumerate(sessions):
        cols = np.array([i for i, p in enumerate(planned) if p.session == si])
        leg, gon, d = draws[si]
        vfolder = root / s.volunteer
        vfolder.mkdir(parents=True, exist_ok=True)
        writers.write_volunteer_toml(vfolder / "volunteer.toml", {
            "id": s.volunteer, "condition": s.condition,
            "notes": f"simulated ({cohort} cohort, seed {seed})"})
        folders.append(_write_session(root, s, [planned[i] for i in cols], result, cols, leg, gon,
                                      d, int(seed), cohort))
    return folders

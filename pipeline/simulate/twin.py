"""The souza2019 twin: each source leg (volunteer x side) with its calibrated parameters.

The eight parameters of :data:`TWIN_PARAMS` are fitted per leg by
:mod:`pipeline.simulate.calibrate` (``python -m pipeline.simulate.calibrate``) to that leg's rows
of ``souza2019_tests.csv`` and ship as package data (``data/souza2019_twin.json``), one set per
control law. Everything else about a twin leg is fixed (:data:`TWIN_FIXED`): the Ferrarin-Pedotti
anthropometry and elasticity, the fatigue recovery, the hamstrings, the force variability. A seed changes the instruments (goniometer noise, slips,
electrode skin scale, scope noise), the stimulator latency and the force fluctuation, not the leg:
the twin is calibrated trial by trial, so its legs are not redrawn.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

from pipeline.simulate.leg import ShankParams

__all__ = ["TWIN_PARAMS", "TWIN_FIXED", "twin_leg", "twin_legs", "twin_default_law", "TWIN_TRIALS_DATA",
           "twin_ramp_s", "leg_key", "trial_key", "trial_key_leg", "leg_params", "TWIN_DATA"]

#: The fitted parameters: the gain (torque at full recruitment and the recruitment span, i.e.
#: saturation minus threshold: together they set N m per V), activation time constant,
#: physiological delay, recruitment threshold, damping, fatigue time constant and fatigue floor
#: (the fraction of the force left after long stimulation: it bounds how far the voltage must
#: climb to hold the angle).
TWIN_PARAMS = ("m_max_nm", "v_span_vpp", "tau_act_s", "emd_s", "v_th_vpp", "b_nms",
               "fatigue_tau_s", "fatigue_min")
#: Parameters held fixed on every twin leg (ShankParams names).
TWIN_FIXED = {"recovery_tau_s": 650.0,
              "c_ham_nm_per_vpp": 0.08, "b_cc_s_per_rad": 0.6, "force_cv": 0.02,
              "force_tau_s": 1.0}
#: Package data file holding the fitted legs.
TWIN_DATA = "data/souza2019_twin.json"
#: Package data file of the per-trial twin (the ``souza2019-trials`` cohort): every source trial
#: on a leg of its own (:func:`trial_key`), beside the session legs its open-loop tests run
#: (``calibrate --per-trial``; docs/simulation.md, "A leg per trial").
TWIN_TRIALS_DATA = "data/souza2019_twin_trials.json"


def leg_key(volunteer_no: int, side: str) -> str:
    """Key of a source leg in the twin data, e.g. ``"V01_right"``."""
    return f"V{volunteer_no:02d}_{side}"


def trial_key(leg: str, test: int) -> str:
    """Key of a per-trial leg in a legs dict, beside the leg keys, e.g. ``"V02_right#8"``.

    A legs dict (:func:`pipeline.simulate.cohorts.souza2019_protocol`) may hold, beside each leg
    key (:func:`leg_key`), the parameters of one source test's own leg under this key: that
    closed-loop trial then runs its own leg, the rest of its session the leg key's.

    Parameters
    ----------
    leg : str
        The source leg's key, e.g. ``"V02_right"``.
    test : int
        The source test's number (``souza2019_tests.csv``), e.g. 8.
    """
    return f"{leg}#{int(test)}"


def trial_key_leg(key: str) -> str | None:
    """Return the leg key of a trial key (:func:`trial_key`), or None for any other key.

    The one reader of the trial-key format, beside its one writer, :func:`trial_key`.
    """
    leg, sep, _test = key.rpartition("#")
    return leg if sep else None


def twin_leg(params: dict) -> ShankParams:
    """Build a twin leg from its fitted :data:`TWIN_PARAMS` (the rest from :data:`TWIN_FIXED`)."""
    missing = [k for k in TWIN_PARAMS if k not in params]
    if missing:
        raise ValueError(f"twin leg parameters miss {missing}")
    own = {k: float(params[k]) for k in TWIN_PARAMS if k != "v_span_vpp"}
    return ShankParams(**own, **TWIN_FIXED,
                       v_sat_vpp=float(params["v_th_vpp"]) + float(params["v_span_vpp"]))


@lru_cache(maxsize=2)
def _data(per_trial: bool = False) -> dict:
    name = TWIN_TRIALS_DATA if per_trial else TWIN_DATA
    text = resources.files("pipeline.simulate").joinpath(name).read_text(encoding="utf-8")
    return json.loads(text)


def twin_default_law(per_trial: bool = False) -> str:
    """Return the control law the calibration found to explain the source best (the cohort default).

    ``per_trial``: of the per-trial twin (:data:`TWIN_TRIALS_DATA`) instead of the per-leg one.
    """
    return str(_data(per_trial)["selected_law"])


def twin_ramp_s(per_trial: bool = False) -> float:
    """Return the pulse generator's start ramp of the calibrated twin, s (package data ``ramp_s``).

    One stimulator and one firmware, so one ramp for every session of the twin. The source
    says the DAC ramps up at the start of stimulation but gives no duration (the example cohort
    draws 0.6-1.5 s); the legs are calibrated at this ramp (``calibrate --ramp-s``), and the
    ramp changes what the fit makes of the legs (docs/simulation.md, "The stimulator's start
    ramp"). ``per_trial``: the per-trial twin's.
    """
    return float(_data(per_trial)["ramp_s"])


def twin_legs(law: str, per_trial: bool = False) -> dict[str, dict]:
    """Fitted parameters per leg key under ``law`` (``{"V01_right": {...}, ...}``).

    ``per_trial``: the per-trial twin's, whose dict also holds one key per source trial
    (:func:`trial_key`).
    """
    laws = _data(per_trial)["laws"]
    if law not in laws:
        raise ValueError(f"no calibrated twin legs for law {law!r} in "
                         f"{TWIN_TRIALS_DATA if per_trial else TWIN_DATA}; calibrated: "
                         f"{sorted(laws)}")
    return leg_params(laws[law])


def leg_params(fit: dict) -> dict[str, dict]:
    """Leg key -> parameters of one law's fit in a twin JSON (``doc["laws"][law]``).

    The fit holds ``legs`` -> leg key -> ``{"params": {...}, ...}`` (scores, profiles beside).
    """
    return {k: v["params"] for k, v in fit["legs"].items()}

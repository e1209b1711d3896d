"""The analysis parameters: every threshold and convention, with its default.

Kept apart from :mod:`pipeline.analyze` so the runner and the CLI can compute and validate the
analyze stage's config slice (part of its cache key) without importing the numerical stack.
"""

from __future__ import annotations

import copy
from typing import Any

#: Defaults of :func:`pipeline.analysis.slips.detect_slips` (documented there).
SLIP_DEFAULTS = {"window_rows": 8, "z_min": 10.0, "min_step_deg": 0.5, "fit_rms_factor": 2.6,
                 "r_floor_deg2": 0.005, "degree": 1}

_DEFAULTS: dict[str, dict[str, Any]] = {
    "metrics": {
        "settling_band": 0.05,
        "rise_limits": [0.1, 0.9],
        "emd_min_deg": 0.5,
        "emd_sigma_mult": 3.0,
        "emd_hold_s": 0.2,
        "baseline_s": 0.5,
        "steady_window_s": 2.0,
        # First-peak overshoot (the source's UM): a peak ends once the angle falls this fraction
        # of the target below it. Late oscillation: a stay in the band this long is "settled".
        "first_peak_drop": 0.05,
        "settled_hold_s": 2.0,
        # The capture's first burst refines the log's onset only inside [row - early log periods,
        # row + late burst periods]: the stimulator fires within one burst period of the row that
        # switches it on, so a later "first" burst means the ramp's first bursts went undetected.
        "onset_refine_early_periods": 1.0,
        "onset_refine_late_bursts": 1.0,
    },
    "smoothing": {"model": "cv", "method": "auto"},
    "identify": {
        "delay_bounds_s": [0.0, 2.0],
        "rise_divisor": 2.2,
        "kp_variant": "plateau",
        "arx_na": [1, 2, 3, 4],
        "arx_nb": [1, 2, 3, 4],
        "arx_nk": list(range(1, 11)),
        "arx_criterion": "aic",
        "arx_delay_convention": "nk = total input delay in samples (MATLAB)",
        "fit_pct_definition": "100 (1 - ||y - yhat|| / ||y - mean y||), simulation",
    },
    "design": {
        "pm_deg": [45.0, 50.0, 55.0, 60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0],
        "wc_tp": [1.5, 2.0, 2.5, 3.0, 3.5, 4.0],
        "kc_max": 4.0,
        "pi_form": "C(s) = Kc (Tc s + 1)/s, I-P discrete law (Tustin)",
        # Design on the session plant with its delay (issue 15); False: the source's delay-free
        # formulas (margins still reported on the delayed plant, labelled delay-free).
        "design_with_delay": True,
    },
    # Suspected goniometer slips are flagged (pipeline/analysis/slips.py), never corrected.
    "slips": SLIP_DEFAULTS,
    "replay": {
        "anti_windup": False,
        "pi_form": "ip",
        "overshoot_max_deg": 2.0,
    },
}


def default_params() -> dict:
    """Every threshold and convention the analysis uses (the cache key's config slice).

    Returns a fresh deep copy, so callers may modify it.
    """
    return copy.deepcopy(_DEFAULTS)


def resolve_params(overrides: dict | None = None) -> dict:
    """:func:`default_params` with ``overrides`` applied section by section, validated.

    Parameters
    ----------
    overrides : dict, optional
        ``{section: {key: value}}``, e.g. ``{"identify": {"delay_bounds_s": [0.0, 6.0]}}``
        (what ``fes run --params FILE.toml`` reads).

    Raises
    ------
    ValueError
        An unknown section or key, named with the allowed ones.
    """
    out = default_params()
    for section, values in (overrides or {}).items():
        if section not in out or not isinstance(values, dict):
            raise ValueError(f"unknown analysis parameter section {section!r}; "
                             f"expected one of {sorted(out)}")
        unknown = set(values) - set(out[section])
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)} in section {section!r}; "
                             f"expected some of {sorted(out[section])}")
        out[section].update(values)
    return out

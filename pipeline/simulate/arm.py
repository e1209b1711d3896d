"""Ground-truth arm for elbow sessions: a Barbosa (2014) plant plus what a session needs around it.

:class:`pipeline.simulate.elbow.ElbowParams` is the black-box plant (mA to deg); a simulated
session also needs the stimulator-to-muscle delay, fatigue and force variability, which the source
does not quantify ("fatigue after 26 s", section 4 of ``barbosa2014-elbow.md``). :class:`ArmParams`
carries them with the same names as :class:`pipeline.simulate.leg.ShankParams`, so the fatigue
laws of :mod:`pipeline.simulate.leg` and the batch engine apply unchanged. Biceps voltage above
threshold moves the arm; the triceps subtracts (``ElbowParams.triceps_gain``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from pipeline.simulate.elbow import ElbowParams

__all__ = ["ArmParams", "arm_equilibrium_vpp", "arm_linear_plant"]


@dataclass(frozen=True)
class ArmParams:
    """One simulated arm.

    Attributes
    ----------
    plant : ElbowParams
        Barbosa transfer function, threshold, electrode load, triceps gain.
    emd_s : float
        Physiological delay between a burst and the plant input, s (Table 4's tau: 0.2-0.5 s).
    fatigue_min, fatigue_tau_s, recovery_tau_s : float
        Fatigue law of :func:`pipeline.simulate.leg.fatigue_factor` (fraction left, time
        constants of fatigue during stimulation and recovery at rest, s).
    force_cv, force_tau_s : float
        Relative standard deviation and correlation time of the biceps drive fluctuation.
    """

    plant: ElbowParams
    emd_s: float = 0.3
    fatigue_min: float = 0.5
    fatigue_tau_s: float = 100.0
    recovery_tau_s: float = 600.0
    force_cv: float = 0.03
    force_tau_s: float = 1.0

    def __post_init__(self):
        if not (0.0 < self.fatigue_min <= 1.0):
            raise ValueError(f"fatigue_min must be in (0, 1], got {self.fatigue_min}")
        for name in ("emd_s", "fatigue_tau_s", "recovery_tau_s", "force_tau_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ArmParams.{name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        """Return the fields as a plain dict (JSON-ready)."""
        return asdict(self)


def arm_equilibrium_vpp(theta_rel_deg: float, arm: ArmParams, *, fatigue: float = 1.0) -> float:
    """Biceps-only amplitude (Vpp) whose steady state is ``theta_rel_deg`` above rest."""
    p = arm.plant
    i_eff_ma = theta_rel_deg / (p.dc_gain_deg_per_ma * fatigue)
    return 2.0 * p.load_kohm * (i_eff_ma + p.i_th_ma)


def arm_linear_plant(theta_rel_deg: float, arm: ArmParams, *, fatigue: float = 1.0,
                     triceps_ratio: float = 0.0) -> dict:
    """Small-signal plant from agonist Vpp to elbow angle around ``theta_rel_deg``.

    Returns
    -------
    dict
        ``kp_deg_per_v`` (static gain, deg/Vpp, the triceps share included when its own voltage
        is above threshold), ``wn_rad_s``, ``zeta``, ``delay_s``, ``v_eq_vpp`` and the printed
        coefficients ``b, a2, a1, a0`` (mA to deg).
    """
    p = arm.plant
    v_eq = arm_equilibrium_vpp(theta_rel_deg, arm, fatigue=fatigue)
    gain = fatigue
    tri_above = triceps_ratio * v_eq / (2 * p.load_kohm) > p.i_th_ma
    if tri_above:
        # The equilibrium with the triceps on is higher; solve the linear balance for it.
        denom = fatigue - triceps_ratio * p.triceps_gain
        v_eq = 2 * p.load_kohm * (theta_rel_deg / p.dc_gain_deg_per_ma
                                  + p.i_th_ma * (fatigue - p.triceps_gain)) / denom
        gain = denom
    kp = p.dc_gain_deg_per_ma * gain / (2 * p.load_kohm)
    return {"kp_deg_per_v": kp, "wn_rad_s": p.wn_rad_s, "zeta": p.zeta,
            "delay_s": arm.emd_s, "v_eq_vpp": v_eq, "triceps_above_threshold": bool(tri_above),
            "b": p.b, "a2": p.a2, "a1": p.a1, "a0": p.a0, "tau_dominant_s": _dominant_tau(p)}


def _dominant_tau(p: ElbowParams) -> float:
    """Slowest time constant of the plant (1/|Re| of its slowest pole), s."""
    disc = p.a1 ** 2 - 4 * p.a2 * p.a0
    if disc >= 0:
        slow = (-p.a1 + math.sqrt(disc)) / (2 * p.a2)
        return -1.0 / slow
    return 2 * p.a2 / p.a1

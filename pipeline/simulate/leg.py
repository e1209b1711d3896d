"""Ground-truth knee: Ferrarin-Pedotti shank, muscle activation, recruitment, EMD, fatigue.

Conventions (``knee-ferrarin-pedotti-lqr.md``): ``theta_v`` is the shank angle from the vertical in
radians, extension positive; the knee angle is ``theta_v + pi/2``. The shank obeys

    J theta_v'' = -m g l sin(theta_v) - lam e^{-E theta_v} e^{-E pi/2} (theta_v + pi/2 - varpi)
                  - (B + b_cc a_h) theta_v' + M_q - M_h

(eq. 27 of the note, with the damping sign of eq. 27, not the typo of eq. 24). The active torques
follow first-order activation ``tau_act M' = -M + drive(t - emd_s)``, with the quadriceps drive
``m_max_nm * f(t) * rec(V)``: a recruitment curve ``rec`` that is zero below ``v_th_vpp`` and
saturates at ``v_sat_vpp`` (cubic smoothstep in between), times a fatigue factor ``f`` that decays
during stimulation towards ``fatigue_min`` with time constant ``fatigue_tau_s`` and recovers at rest
with ``recovery_tau_s``. The hamstrings (antagonist) give ``c_ham_nm_per_vpp`` N m per Vpp of their
own voltage and stiffen the joint with co-contraction damping ``b_cc`` per N m of their torque.

Where the source parameters are changed, the change is deliberate: the nominal damping
B = 0.27 N m s/rad gives a damping ratio near 0.08 at 30 deg, with which every recorded Souza (2019)
PI setting would oscillate; a strapped, harnessed leg with a goniometer on it is damped more, so
volunteers draw B between about 2 and 4.5 N m s/rad. The activation time constant ranges up to
about 5 s (Ferrarin & Pedotti: 0.951 s): the source's own tuning rule gives ``Tc <= Tp``, and its
Tc reach 8.8-10 s, so the plants it identified were that slow. In the souza2019 twin, whose
stimulator ramps its amplitude up over a start ramp the source does not give, the fitted
activation constants of 5-8 s stand for the ramp and the muscle together: fitted at a ramp of
2.5 s or more, their median falls to 0.45-0.79 s (docs/simulation.md, "The stimulator's start
ramp").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

G_MS2 = 9.8  # the value that reproduces the note's Ma0 = 4.6068 N m

__all__ = ["ShankParams", "LinearPlant", "recruitment", "recruitment_slope", "static_torque_nm",
           "rest_angle_rad", "equilibrium_vpp", "equilibrium_angle_deg", "linearise",
           "physical_truth", "fatigue_factor", "fatigue_after_rest"]


@dataclass(frozen=True)
class ShankParams:
    """Parameters of one simulated leg (see the module docstring for the equations).

    Attributes
    ----------
    j_kgm2, m_kg, l_m : float
        Shank-foot inertia about the knee, mass, distance knee to centre of mass.
    b_nms : float
        Viscous damping, N m s/rad.
    lam_nm, e_per_rad, varpi_rad : float
        Passive elastic torque coefficients (lambda, E, varpi of the note).
    tau_act_s : float
        Muscle activation time constant, s.
    emd_s : float
        Physiological electromechanical delay between a burst and its torque, s.
    m_max_nm : float
        Quadriceps torque at full recruitment, N m.
    v_th_vpp, v_sat_vpp : float
        Recruitment threshold and saturation, electrode Vpp.
    fatigue_min : float
        Fraction of ``m_max_nm`` left after long stimulation.
    fatigue_tau_s, recovery_tau_s : float
        Time constants of fatigue during stimulation and of recovery at rest, s.
    c_ham_nm_per_vpp : float
        Hamstring torque per Vpp of hamstring voltage.
    b_cc_s_per_rad : float
        Extra damping per N m of hamstring torque (co-contraction), N m s/rad per N m.
    force_cv, force_tau_s : float
        Physiological force variability: relative standard deviation and correlation time of the
        quadriceps force (an Ornstein-Uhlenbeck factor ``1 + x(t)`` on the drive).
    """

    j_kgm2: float = 0.362
    m_kg: float = 4.37
    l_m: float = 0.238
    b_nms: float = 1.5
    lam_nm: float = 41.208
    e_per_rad: float = 2.024
    varpi_rad: float = 2.918
    tau_act_s: float = 0.951
    emd_s: float = 0.08
    m_max_nm: float = 12.0
    v_th_vpp: float = 40.0
    v_sat_vpp: float = 220.0
    fatigue_min: float = 0.5
    fatigue_tau_s: float = 150.0
    recovery_tau_s: float = 600.0
    c_ham_nm_per_vpp: float = 0.08
    b_cc_s_per_rad: float = 0.6
    force_cv: float = 0.04
    force_tau_s: float = 1.0

    def __post_init__(self):
        for name in ("j_kgm2", "m_kg", "l_m", "tau_act_s", "m_max_nm", "fatigue_tau_s",
                     "recovery_tau_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ShankParams.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.v_th_vpp < self.v_sat_vpp:
            raise ValueError(f"need 0 <= v_th_vpp < v_sat_vpp, got {self.v_th_vpp}, {self.v_sat_vpp}")
        if not 0 < self.fatigue_min <= 1:
            raise ValueError(f"fatigue_min must be in (0, 1], got {self.fatigue_min}")

    @property
    def mgl_nm(self) -> float:
        """Gravity torque coefficient m g l, N m."""
        return self.m_kg * G_MS2 * self.l_m

    @property
    def lam_eff_nm(self) -> float:
        """Elastic coefficient lambda e^{-E pi/2}: the elastic coefficient once the knee angle is written in theta_v."""
        return self.lam_nm * math.exp(-self.e_per_rad * math.pi / 2)

    def to_dict(self) -> dict:
        """Return the fields as a plain dict (JSON-ready)."""
        return asdict(self)


def recruitment(v_vpp, v_th_vpp, v_sat_vpp):
    """Fraction of the muscle recruited at electrode amplitude ``v_vpp`` (cubic smoothstep).

    Zero below ``v_th_vpp``, one above ``v_sat_vpp``; broadcasts over arrays.
    """
    x = np.clip((np.asarray(v_vpp, float) - v_th_vpp) / (v_sat_vpp - v_th_vpp), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def recruitment_slope(v_vpp, v_th_vpp, v_sat_vpp):
    """Slope of :func:`recruitment`, d rec / dV, per Vpp."""
    span = v_sat_vpp - v_th_vpp
    x = np.clip((np.asarray(v_vpp, float) - v_th_vpp) / span, 0.0, 1.0)
    return 6.0 * x * (1.0 - x) / span


def static_torque_nm(theta_v_rad, p: ShankParams):
    """Torque an extensor must supply to hold ``theta_v_rad`` still (gravity minus elasticity)."""
    th = np.asarray(theta_v_rad, float)
    return (p.mgl_nm * np.sin(th)
            + p.lam_eff_nm * np.exp(-p.e_per_rad * th) * (th + math.pi / 2 - p.varpi_rad))


def static_stiffness(theta_v_rad, p: ShankParams):
    """Return the shank's stiffness about a held angle, N m/rad (d static_torque_nm / d theta).

    Broadcasts over arrays of angles.
    """
    th = np.asarray(theta_v_rad, float)
    ex = np.exp(-p.e_per_rad * th)
    return (p.mgl_nm * np.cos(th)
            + p.lam_eff_nm * ex * (1.0 - p.e_per_rad * (th + math.pi / 2 - p.varpi_rad)))


def rest_angle_rad(p: ShankParams) -> float:
    """Passive rest angle theta_v (no active torque); 0.1495 rad for the nominal leg."""
    from scipy.optimize import brentq

    return float(brentq(lambda th: float(static_torque_nm(th, p)), -0.5, 1.2))


def equilibrium_vpp(theta_rel_deg: float, p: ShankParams, *, fatigue: float = 1.0,
                    ham_ratio: float = 0.0) -> float:
    """Steady agonist amplitude that holds the knee ``theta_rel_deg`` above its rest angle.

    Returns ``nan`` when the leg cannot get there below ``v_sat_vpp``.
    """
    from scipy.optimize import brentq

    th = rest_angle_rad(p) + math.radians(theta_rel_deg)
    need = float(static_torque_nm(th, p))

    def resid(v):
        return (p.m_max_nm * fatigue * float(recruitment(v, p.v_th_vpp, p.v_sat_vpp))
                - p.c_ham_nm_per_vpp * ham_ratio * v - need)

    if resid(p.v_sat_vpp) < 0:
        return float("nan")
    return float(brentq(resid, p.v_th_vpp, p.v_sat_vpp))


def equilibrium_angle_deg(v_vpp: float, p: ShankParams, *, fatigue: float = 1.0,
                          ham_ratio: float = 0.0) -> float:
    """Steady knee angle above rest, degrees, that a constant agonist amplitude ``v_vpp`` holds.

    Returns ``nan`` when that torque would hold the shank above the horizontal.
    """
    from scipy.optimize import brentq

    active = (p.m_max_nm * fatigue * float(recruitment(v_vpp, p.v_th_vpp, p.v_sat_vpp))
              - p.c_ham_nm_per_vpp * ham_ratio * v_vpp)
    rest = rest_angle_rad(p)
    lo, hi = rest - 0.5, math.pi / 2  # from below rest up to the shank horizontal

    def resid(th):
        return float(static_torque_nm(th, p)) - active

    if resid(hi) < 0:
        return float("nan")  # the muscle holds more than the horizontal shank needs
    return math.degrees(brentq(resid, lo, hi) - rest)


@dataclass(frozen=True)
class LinearPlant:
    """Small-signal model of the leg around an operating angle (angle per agonist Vpp).

    ``G(s) = kp e^{-delay s} / ((tp s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))``; the shank's second-order
    part is faster than the activation, so ``kp e^{-delay s}/(tp s + 1)`` is its first-order
    approximation. ``kp_secant_deg_per_v`` is angle over voltage from rest (what a step from zero
    shows, threshold included).
    """

    theta_rel_deg: float
    v_eq_vpp: float
    kp_deg_per_v: float
    kp_secant_deg_per_v: float
    tp_s: float
    delay_s: float
    wn_rad_s: float
    zeta: float

    def to_dict(self) -> dict:
        """Return the fields as a plain dict (JSON-ready)."""
        return asdict(self)


def linearise(p: ShankParams, theta_rel_deg: float, *, fatigue: float = 1.0,
              ham_ratio: float = 0.0) -> LinearPlant:
    """Jacobian linearisation of the leg at ``theta_rel_deg`` above rest (not the note's secant)."""
    v_eq = equilibrium_vpp(theta_rel_deg, p, fatigue=fatigue, ham_ratio=ham_ratio)
    th = rest_angle_rad(p) + math.radians(theta_rel_deg)
    k = float(static_stiffness(th, p))
    if math.isnan(v_eq):
        dm_dv = float("nan")
    else:
        dm_dv = (p.m_max_nm * fatigue * float(recruitment_slope(v_eq, p.v_th_vpp, p.v_sat_vpp))
                 - p.c_ham_nm_per_vpp * ham_ratio)
    ham_torque = p.c_ham_nm_per_vpp * ham_ratio * (v_eq if not math.isnan(v_eq) else 0.0)
    b = p.b_nms + p.b_cc_s_per_rad * ham_torque
    wn = math.sqrt(k / p.j_kgm2)
    return LinearPlant(
        theta_rel_deg=float(theta_rel_deg), v_eq_vpp=v_eq,
        kp_deg_per_v=math.degrees(dm_dv / k),
        kp_secant_deg_per_v=theta_rel_deg / v_eq,
        tp_s=p.tau_act_s, delay_s=p.emd_s, wn_rad_s=wn, zeta=b / (2 * math.sqrt(k * p.j_kgm2)))


def physical_truth(p: ShankParams, theta_rel_deg: float, *, latency_s: float,
                   fatigue: float = 1.0, ham_ratio: float = 0.0) -> dict:
    """Physical delay, gain and time constant of the leg at an operating angle (truth.json).

    ``delay_s`` is the whole transport delay from a logged command to torque onset (stimulator
    latency + physiological EMD); ``kp_deg_per_v`` the tangent small-signal gain at the operating
    point, ``kp_secant_deg_per_v`` angle over amplitude from rest; ``tp_s`` the activation time
    constant (the linear plant's dominant pole) and ``tp_equivalent_s = tp_s + 2 zeta / wn`` the
    first-order time constant with the same mean residence time as the linear plant (activation in
    series with the shank's second order), the value a first-order-plus-delay fit aims at.
    """
    lin = linearise(p, theta_rel_deg, fatigue=fatigue, ham_ratio=ham_ratio)
    return {"operating_point_deg": float(theta_rel_deg), "fatigue": float(fatigue),
            "v_eq_vpp": lin.v_eq_vpp, "delay_s": float(latency_s + p.emd_s),
            "emd_s": p.emd_s, "latency_s": float(latency_s), "activation_tau_s": p.tau_act_s,
            "kp_deg_per_v": lin.kp_deg_per_v, "kp_secant_deg_per_v": lin.kp_secant_deg_per_v,
            "tp_s": lin.tp_s, "tp_equivalent_s": lin.tp_s + 2.0 * lin.zeta / lin.wn_rad_s,
            "wn_rad_s": lin.wn_rad_s, "zeta": lin.zeta}


def fatigue_factor(t_stim_s, f0: float, p: ShankParams):
    """Fatigue factor after ``t_stim_s`` seconds of continuous stimulation, from ``f0``."""
    return p.fatigue_min + (f0 - p.fatigue_min) * np.exp(-np.asarray(t_stim_s, float) / p.fatigue_tau_s)


def fatigue_after_rest(f_end: float, rest_s: float, p: ShankParams) -> float:
    """Fatigue factor after ``rest_s`` seconds without stimulation (exponential recovery to 1)."""
    return 1.0 - (1.0 - f_end) * math.exp(-rest_s / p.recovery_tau_s)


class KneeBatch:
    """Batched knee plant for :func:`pipeline.simulate.engine.run_batch`, one leg per trial.

    State: ``theta_v`` (rad), its rate (rad/s) and the two activation torques (N m), integrated
    with semi-implicit Euler (the activation exactly, as a first-order hold of its input).
    """

    def __init__(self, legs: list[ShankParams]):
        def col(name):
            return np.array([getattr(p, name) for p in legs], float)

        self.legs = tuple(legs)
        self.inv_j = 1.0 / col("j_kgm2")
        self.mgl = np.array([p.mgl_nm for p in legs])
        self.lam_eff = np.array([p.lam_eff_nm for p in legs])
        self.e = col("e_per_rad")
        self.varpi_v = col("varpi_rad") - math.pi / 2
        self.b = col("b_nms")
        self.b_cc = col("b_cc_s_per_rad")
        self.tau = col("tau_act_s")
        self.m_max = col("m_max_nm")
        self.v_th = col("v_th_vpp")
        self.v_sat = col("v_sat_vpp")
        self.c_ham = col("c_ham_nm_per_vpp")
        self.theta = np.array([rest_angle_rad(p) for p in legs])
        self.omega = np.zeros(len(legs))
        self.m_q = np.zeros(len(legs))
        self.m_h = np.zeros(len(legs))
        self._alpha_dt = None

    def angle_deg(self) -> np.ndarray:
        """Shank angle from the vertical, degrees (the goniometer adds its mounting offset)."""
        return np.degrees(self.theta)

    def drive(self, agonist_vpp, antagonist_vpp, fatigue):
        """Steady torques the two muscles head for at these amplitudes, N m."""
        return (self.m_max * fatigue * recruitment(agonist_vpp, self.v_th, self.v_sat),
                self.c_ham * antagonist_vpp)

    def step(self, drive_q, drive_h, dt_s: float) -> None:
        if self._alpha_dt != dt_s:
            self._alpha = np.exp(-dt_s / self.tau)
            self._alpha_dt = dt_s
        a = self._alpha
        self.m_q = drive_q + (self.m_q - drive_q) * a
        self.m_h = drive_h + (self.m_h - drive_h) * a
        th = self.theta
        acc = (self.m_q - self.m_h - self.mgl * np.sin(th)
               - self.lam_eff * np.exp(-self.e * th) * (th - self.varpi_v)
               - (self.b + self.b_cc * self.m_h) * self.omega) * self.inv_j
        self.omega = self.omega + dt_s * acc
        self.theta = th + dt_s * self.omega

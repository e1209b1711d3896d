"""Simulation-error fits of continuous plants on one or several trials of a session.

One plant from several experiments (the request SIPPY, sysidentpy and nfoursid users make, and what
MATLAB's ``merge`` does): the residual is the concatenation of every experiment's simulation
error, each experiment simulated **from its own initial conditions** (at rest at its own
pre-stimulus baseline: ``y_deg`` is relative to it) and never continued from the previous one.
Every experiment is discretised exactly under the zero-order hold, fractional delays included
(:func:`pipeline.identify.plant.zoh_delay_filter`, the same modified z-transform as
:func:`pipeline.identify.first_order.simulate_first_order`), once per distinct sample period.

Model classes (``model``):

* ``"first_order"``: ``kp e^{-delay s}/(tp s + 1)``;
* ``"second_order"``: ``kp e^{-delay s}/(s^2/wn^2 + 2 zeta s/wn + 1)`` (Barbosa 2014);
* ``"third_order"``: ``kp e^{-delay s}/((tp s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))``, a first-order
  activation before a (lightly damped) limb (Ferrarin & Pedotti's knee);
* ``"hammerstein"``: a dead zone below ``threshold_vpp`` (optional fixed saturation) before a
  first-, second- or third-order linear part (``linear=``);
* ``"recruitment"``: a smooth recruitment curve from ``threshold_vpp`` to a fitted
  ``saturation_vpp`` (cubic smoothstep) before the linear part.

``drift=True`` adds a relative gain trend per minute of stimulation, ``gain_trend_per_min``: the
input reaching the dynamics is scaled by ``1 + gain_trend_per_min * tau(t)`` with ``tau`` the
stimulation time (minutes, ``u > u_on_vpp``) accumulated through the session up to that sample
(``Experiment.stim_before_s`` carries it from trial to trial). Fatigue acts on the muscle force,
before the limb's dynamics, so the scaling is on the input side.

Least squares (``scipy.optimize.least_squares``, trust region within bounds, through
:func:`pipeline.identify.lsq.least_squares`: a difference step that does not vanish at a
parameter near 0) starts from a grid;
the parameter covariance is ``sigma^2 (J^T J)^-1`` from the Jacobian at the optimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal

from .arx import _ONE_BLAS_THREAD
from .lsq import least_squares
from .plant import (
    FirstOrderPlant,
    HammersteinPlant,
    Plant,
    RecruitmentPlant,
    SecondOrderPlant,
    ThirdOrderPlant,
    recruitment_curve,
)
from .validation import fit_percent

__all__ = ["Experiment", "PlantFit", "as_experiments", "covariance", "fit_hammerstein", "fit_pooled",
           "jacobian",
           "fit_second_order", "simulate_experiments"]

MODELS = ("first_order", "second_order", "third_order", "hammerstein", "recruitment")
#: The models with a static input nonlinearity before a linear part (``linear=``).
NONLINEAR = ("hammerstein", "recruitment")
#: The linear classes, by name (a Hammerstein model's ``linear=`` is one of them).
LINEAR = {"first_order": FirstOrderPlant, "second_order": SecondOrderPlant,
          "third_order": ThirdOrderPlant}


@dataclass(frozen=True)
class Experiment:
    """One trial's input and output on a uniform grid, for identification.

    Attributes
    ----------
    u_vpp : ndarray of shape (n_samples,)
        Agonist amplitude, Vpp, zero-order held.
    y_deg : ndarray of shape (n_samples,)
        Angle relative to the pre-stimulus baseline, degrees (the **recorded** angle or a causal
        filter of it; see :mod:`pipeline.identify.delay_arx` for why never the RTS-smoothed one
        for ARX).
    dt_s : float
        Sample period, s.
    label : str
        The trial id (for tables).
    stim_before_s : float
        Stimulation time of the session before this record starts, s (the drift clock).
    """

    u_vpp: np.ndarray
    y_deg: np.ndarray
    dt_s: float
    label: str = ""
    stim_before_s: float = 0.0

    def __post_init__(self):
        u = np.asarray(self.u_vpp, dtype=float)
        y = np.asarray(self.y_deg, dtype=float)
        if u.ndim != 1 or y.ndim != 1 or u.size != y.size:
            raise ValueError(f"experiment {self.label!r}: u_vpp and y_deg must be 1-D of one "
                             f"length, got shapes {u.shape} and {y.shape}")
        if u.size < 5:
            raise ValueError(f"experiment {self.label!r}: need at least 5 samples, got {u.size}")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise ValueError(f"experiment {self.label!r}: u_vpp and y_deg must be finite")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"experiment {self.label!r}: dt_s must be > 0 s, got {self.dt_s}")
        if not self.stim_before_s >= 0:
            raise ValueError(f"experiment {self.label!r}: stim_before_s must be >= 0 s")
        object.__setattr__(self, "u_vpp", u)
        object.__setattr__(self, "y_deg", y)

    def stim_clock_min(self, u_on_vpp: float = 0.0) -> np.ndarray:
        """Session stimulation time before each sample's hold period ends, minutes."""
        on = (self.u_vpp > u_on_vpp).astype(float)
        return (self.stim_before_s + self.dt_s * np.cumsum(on)) / 60.0

    @property
    def stim_s(self) -> float:
        """Stimulation time inside this record (``u > 0``), s."""
        return float(self.dt_s * np.count_nonzero(self.u_vpp > 0.0))


def as_experiments(data, dt_s: float | None = None) -> list[Experiment]:
    """One Experiment, a list of them, or ``(u, y)`` / ``(u, y, dt)`` tuples, as a list."""
    if isinstance(data, Experiment):
        return [data]
    items = list(data)
    if not items:
        raise ValueError("no experiments to fit")
    out = []
    for i, e in enumerate(items):
        if isinstance(e, Experiment):
            out.append(e)
        elif len(e) == 3 or (len(e) == 2 and dt_s is not None):
            out.append(Experiment(e[0], e[1], float(e[2] if len(e) == 3 else dt_s), label=str(i)))
        else:
            raise ValueError(f"experiment {i}: expected an Experiment or (u, y, dt_s), got "
                             f"{type(e).__name__} of length {len(e)}")
    return out


@dataclass(frozen=True)
class PlantFit:
    """A simulation-error fit on one or several experiments.

    Attributes
    ----------
    plant : Plant or None
        The fitted plant (parameters, covariance, SEs); None when nothing could be fitted
        (reason in ``reasons["plant"]``).
    model : str
        ``"first_order"``, ``"second_order"`` or ``"hammerstein"``.
    fit_pct : float or None
        Simulation fit percent over every experiment's samples together.
    fit_pct_by_experiment : tuple of (label, float or None)
        Each experiment's own simulation fit percent.
    sigma_deg : float
        Residual standard deviation, degrees (``sqrt(RSS / (N - p))``).
    n_samples, n_experiments : int
    gain_trend_per_min, gain_trend_se_per_min : float or None
        With ``drift=True``: the relative gain change per minute of stimulation and its SE.
    success : bool
        The optimiser's convergence flag.
    message : str
    warnings : tuple of str
        Estimates at a bound, poor fit, optimiser trouble.
    reasons : dict
    params : dict
        Every bound and convention used.
    """

    plant: Plant | None
    model: str
    fit_pct: float | None
    fit_pct_by_experiment: tuple
    sigma_deg: float
    n_samples: int
    n_experiments: int
    gain_trend_per_min: float | None = None
    gain_trend_se_per_min: float | None = None
    success: bool = False
    message: str = ""
    warnings: tuple[str, ...] = ()
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain-JSON form: the plant's fields with SEs, fit percents, warnings."""
        out = {} if self.plant is None else self.plant.to_dict()
        out.update({"model": self.model, "fit_pct": self.fit_pct,
                    "fit_pct_by_trial": {k: v for k, v in self.fit_pct_by_experiment},
                    "sigma_deg": self.sigma_deg, "n_samples": self.n_samples,
                    "n_trials": self.n_experiments, "warnings": list(self.warnings),
                    "reasons": dict(self.reasons)})
        if self.gain_trend_per_min is not None:
            out["gain_trend_per_min"] = self.gain_trend_per_min
            out["gain_trend_se_per_min"] = self.gain_trend_se_per_min
        return out


def simulate_experiments(plant: Plant, experiments, *, drift_per_min: float = 0.0,
                         u_on_vpp: float = 0.0) -> list[np.ndarray]:
    """Each experiment's simulated angle from rest (one discretisation per sample period).

    Parameters
    ----------
    plant : Plant
        Any plant of :mod:`pipeline.identify.plant`.
    experiments : list of Experiment
    drift_per_min : float, default 0.0
        Relative gain trend per minute of stimulation (see the module docstring).
    u_on_vpp : float, default 0.0
        Stimulation counts as on where ``u > u_on_vpp`` (drift clock).

    Returns
    -------
    list of ndarray
    """
    exps = as_experiments(experiments)
    nonlinear = isinstance(plant, HammersteinPlant)
    lin = plant.linear if nonlinear else plant
    filters = {}
    out = []
    for e in exps:
        key = round(e.dt_s, 12)
        if key not in filters:
            filters[key] = lin.filter(e.dt_s)
        u = plant.effective_input(e.u_vpp) if nonlinear else e.u_vpp
        if drift_per_min:
            u = u * (1.0 + drift_per_min * e.stim_clock_min(u_on_vpp))
        out.append(signal.lfilter(*filters[key], u))
    return out


# ---- model parameterisation ---------------------------------------------------------------------

def _linear_names(linear: str) -> tuple[str, ...]:
    return LINEAR[linear].names


def _build(model: str, linear: str, theta, saturation_vpp):
    """Plant from a parameter vector (no covariance); drift parameters are not part of it."""
    nl = len(_linear_names(linear))
    lin = LINEAR[linear](*(float(v) for v in theta[:nl]))
    if model == "hammerstein":
        return HammersteinPlant(lin, float(theta[nl]), saturation_vpp=saturation_vpp)
    if model == "recruitment":
        return RecruitmentPlant(lin, float(theta[nl]), saturation_vpp=float(theta[nl + 1]))
    return lin


def _bounds(model, linear, exps, p):
    lo_d, hi_d = p["delay_bounds_s"]
    hi_d = min(hi_d, min(e.dt_s * (e.u_vpp.size - 3) for e in exps))
    lo, hi = [-np.inf], [np.inf]
    if linear == "first_order":
        lo += [p["tp_bounds_s"][0], lo_d]
        hi += [p["tp_bounds_s"][1], hi_d]
    elif linear == "third_order":
        lo += [p["tp_bounds_s"][0], p["wn_bounds_rad_s"][0], p["zeta_bounds"][0], lo_d]
        hi += [p["tp_bounds_s"][1], p["wn_bounds_rad_s"][1], p["zeta_bounds"][1], hi_d]
    else:
        lo += [p["wn_bounds_rad_s"][0], p["zeta_bounds"][0], lo_d]
        hi += [p["wn_bounds_rad_s"][1], p["zeta_bounds"][1], hi_d]
    if model in NONLINEAR:
        u_max = max(float(np.max(e.u_vpp)) for e in exps)
        lo.append(0.0)
        hi.append(max(min(p["threshold_max_vpp"], 0.9 * u_max), 1e-6))
    if model == "recruitment":  # full recruitment anywhere above the largest input's tenth
        lo.append(0.1 * u_max)
        hi.append(p["saturation_max_vpp"])
    if p["drift"]:
        lo.append(-p["drift_max_per_min"])
        hi.append(p["drift_max_per_min"])
    return np.array(lo), np.array(hi)


def _unit_gain_fit(plants, exps, delays):
    """Best candidate by RSS with the gain solved in closed form, over candidates x delays.

    ``plants`` are ``(plant at zero delay and unit gain, theta)`` pairs; a whole-sample delay
    only shifts each experiment's response, so every delay of ``delays`` (s, rounded to each
    experiment's samples) costs a correlation, not a simulation. Returns theta with its gain and
    delay (the last linear parameter) filled in.
    """
    best = (math.inf, None)
    yy = sum(float(e.y_deg @ e.y_deg) for e in exps)
    for plant, theta in plants:
        gy = np.zeros(delays.size)
        gg = np.zeros(delays.size)
        for e, g in zip(exps, simulate_experiments(plant, exps), strict=True):
            n = g.size
            m = np.minimum(np.round(delays / e.dt_s).astype(int), n - 1)
            # sum_k g[k - m] y[k] for every m at once; sum of g^2 over the first n - m samples.
            xc = np.correlate(e.y_deg, g, mode="full")[n - 1:]
            gy += xc[m]
            gg += np.concatenate([[0.0], np.cumsum(g * g)])[n - m]
        ok = gg > 0
        if not ok.any():
            continue
        rss = np.where(ok, yy - gy * gy / np.where(ok, gg, 1.0), np.inf)
        i = int(np.argmin(rss))
        if rss[i] < best[0]:
            t = theta.copy()
            t[0], t[-1] = gy[i] / gg[i], delays[i]
            best = (rss[i], t)
    return best[1]


def _delay_grid(exps, lo_d, hi_d, n_delays):
    dt = min(e.dt_s for e in exps)
    step = max(dt, (hi_d - lo_d) / n_delays)
    return np.unique(np.concatenate([np.arange(lo_d, hi_d + 1e-12, step), [hi_d]]))


def _grid_first_order(exps, lo, hi, p):
    delays = _delay_grid(exps, lo[2], hi[2], p["grid_delays"])
    tps = np.geomspace(lo[1], hi[1], p["grid_tps"])
    cands = [(FirstOrderPlant(1.0, tp, 0.0), np.array([1.0, tp, 0.0])) for tp in tps]
    return _unit_gain_fit(cands, exps, delays)


def _grid_second_order(fo_theta, exps, lo, hi):
    """Second-order start around a first-order one: (zeta, wn) candidates, delays near its."""
    tp, d = fo_theta[1], fo_theta[2]
    cands = []
    for zeta in (0.3, 0.5, 0.8, 1.2, 2.0):
        for c in (0.5, 1.0, 2.0):
            wn = float(np.clip(c * (2.0 * zeta) / tp, lo[1], hi[1]))
            z = float(np.clip(zeta, lo[2], hi[2]))
            cands.append((SecondOrderPlant(1.0, wn, z, 0.0), np.array([1.0, wn, z, 0.0])))
    delays = np.unique(np.clip(d + np.arange(-0.4, 0.1001, min(e.dt_s for e in exps)),
                               lo[3], hi[3]))
    return _unit_gain_fit(cands, exps, delays)


def _grid_third_order(fo_theta, exps, lo, hi):
    """Third-order start around a first-order one: activation near its Tp, a limb resonance.

    The first-order fit's time constant is the slow activation's (the limb's resonance adds
    little to it), so the candidates keep Tp (and half and twice it) and scan the limb's
    (wn, zeta) over resonances from 1 to 8 rad/s, lightly to well damped.
    """
    tp, d = fo_theta[1], fo_theta[2]
    cands = []
    for c in (0.5, 1.0, 2.0):
        t = float(np.clip(c * tp, lo[1], hi[1]))
        for wn in (1.0, 2.0, 4.0, 8.0):
            for zeta in (0.1, 0.3, 0.7):
                w = float(np.clip(wn, lo[2], hi[2]))
                z = float(np.clip(zeta, lo[3], hi[3]))
                cands.append((ThirdOrderPlant(1.0, t, w, z, 0.0), np.array([1.0, t, w, z, 0.0])))
    delays = np.unique(np.clip(d + np.arange(-0.4, 0.1001, min(e.dt_s for e in exps)),
                               lo[4], hi[4]))
    return _unit_gain_fit(cands, exps, delays)


def _residuals(theta, model, linear, exps, y_all, p):
    nl = len(_linear_names(linear)) + (model in NONLINEAR) + (model == "recruitment")
    try:
        plant = _build(model, linear, theta, p["saturation_vpp"])
    except ValueError:
        return np.full(y_all.size, 1e6)
    drift = float(theta[nl]) if p["drift"] else 0.0
    sims = simulate_experiments(plant, exps, drift_per_min=drift, u_on_vpp=p["u_on_vpp"])
    return np.concatenate(sims) - y_all


def _start(model, linear, exps, lo, hi, p, start):
    """Return the start: given, or from the grid (and the linear fit for Hammerstein)."""
    if start is not None:
        x0 = np.asarray(start, dtype=float)
    else:
        # The recruitment curve's dynamics start from the step trials alone when there are any:
        # a static curve maps a one-level input to another one-level input, so a step's shape is
        # the linear part's whatever the curve. A linear fit through a steep curve on every trial
        # (the curve's slope changing along the closed-loop ones) came out with the delay at 0
        # and Tp twice the truth, from where the fit kept a threshold at 0 Vpp.
        lin_exps = exps
        if model == "recruitment":
            lin_exps = [e for e in exps if _one_level(e.u_vpp)] or exps
        # the first-order grid on the first order's own bounds (Tp, delay), whatever the model
        fo_lo, fo_hi = _bounds("first_order", "first_order", lin_exps, dict(p, drift=False))
        x0 = _grid_first_order(lin_exps, fo_lo, fo_hi, p)
        if linear == "second_order":
            x0 = _grid_second_order(x0, lin_exps, lo, hi)
        elif linear == "third_order":
            x0 = _grid_third_order(x0, lin_exps, lo, hi)
        if model in NONLINEAR:
            x0 = _threshold_start(x0, linear, exps, hi, p)
        if model == "recruitment":
            x0 = _curve_start(x0, linear, exps, lo, hi)
    if p["drift"] and x0.size < lo.size:
        x0 = np.append(x0, 0.0)
    return np.clip(x0, lo, hi)


def _one_level(u_vpp: np.ndarray) -> bool:
    """Return True for a step: the input takes one nonzero value (and is zero elsewhere)."""
    on = u_vpp[u_vpp != 0.0]
    return on.size > 0 and bool(np.all(on == on[0]))


def _threshold_start(lin_theta, linear, exps, hi, p):
    """Threshold grid with the linear dynamics fixed and the gain solved in closed form."""
    lin = _build(linear, linear, np.concatenate([[1.0], lin_theta[1:]]), None)
    nl = len(lin_theta)
    best = (math.inf, None)
    yy = sum(float(e.y_deg @ e.y_deg) for e in exps)
    for th in np.arange(0.0, hi[nl] + 1e-9, p["threshold_grid_vpp"]):
        h = HammersteinPlant(lin, float(th), saturation_vpp=p["saturation_vpp"])
        sims = simulate_experiments(h, exps)
        gg = sum(float(g @ g) for g in sims)
        gy = sum(float(g @ e.y_deg) for g, e in zip(sims, exps, strict=True))
        if gg > 0 and yy - gy * gy / gg < best[0]:
            best = (yy - gy * gy / gg, np.append(np.concatenate([[gy / gg], lin_theta[1:]]), th))
    return best[1] if best[1] is not None else np.append(lin_theta, 0.0)


def _curve_start(theta, linear, exps, lo, hi):
    """Start the recruitment curve: the dead zone's threshold, a saturation from a grid.

    Each candidate saturation (1.5, 2, 3 and 5 times the largest input, within bounds) keeps the
    linear dynamics and the threshold, with the gain solved in closed form; every candidate's
    curve output is filtered in one call per experiment. Saturations inside the trials' input
    range (with a threshold grid) were tried and are not used: the steep synthetic curves they
    were for are recovered once the dynamics start from the step trials (100 of 100, spans 25-80
    Vpp), and on the simulated elbow session E02 they found a curve saturating at 54.7 Vpp that
    tops out at 43.3 deg where a trial held 47 deg (the saturation probably standing in for the
    fatigue).
    """
    nl = len(_linear_names(linear))
    lin = _build(linear, linear, np.concatenate([[1.0], theta[1:nl]]), None)
    th = float(theta[nl])
    u_max = max(float(np.max(e.u_vpp)) for e in exps)
    sat = np.clip(u_max * np.array([1.5, 2.0, 3.0, 5.0]), max(lo[-1], th + 1.0), hi[-1])
    gg = np.zeros(sat.size)
    gy = np.zeros(sat.size)
    filters = {}
    for e in exps:
        key = round(e.dt_s, 12)
        if key not in filters:
            filters[key] = lin.filter(e.dt_s)
        g = signal.lfilter(*filters[key], recruitment_curve(e.u_vpp, th, sat[:, None]), axis=1)
        gg += np.einsum("ij,ij->i", g, g)
        gy += g @ e.y_deg
    rss = np.where(gg > 0, -gy * gy / np.where(gg > 0, gg, 1.0), np.inf)
    i = int(np.argmin(rss))
    if not np.isfinite(rss[i]):
        return np.append(theta, max(2.0 * u_max, th + 1.0))
    return np.concatenate([[gy[i] / gg[i]], theta[1:nl], [th, sat[i]]])


def _fit_params(model, linear, drift, **kw) -> dict:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if linear not in LINEAR:
        raise ValueError(f"linear must be one of {tuple(LINEAR)}, got {linear!r}")
    lo_d, hi_d = (float(v) for v in kw["delay_bounds_s"])
    if not 0.0 <= lo_d <= hi_d:
        raise ValueError(f"delay_bounds_s must satisfy 0 <= low <= high, got "
                         f"{kw['delay_bounds_s']}")
    kw["delay_bounds_s"] = (lo_d, hi_d)
    return dict(kw, model=model, linear=linear if model in NONLINEAR else model,
                drift=bool(drift), initial_state="each trial at rest at its own baseline",
                input_hold="zero-order hold, exact discretisation (modified z-transform)",
                fit_pct="simulation, NRMSE over all trials' samples together")


def _warnings(theta, names, lo, hi, res, fit, p):
    out = []
    for i, n in enumerate(names):
        span = hi[i] - lo[i]
        if math.isfinite(span) and span > 0:
            at_lo = theta[i] - lo[i] <= p["bound_tol"] * span and not (n == "delay_s"
                                                                        and lo[i] == 0.0)
            at_hi = hi[i] - theta[i] <= p["bound_tol"] * span
            if at_lo or at_hi:
                out.append(f"{n} = {theta[i]:.4g} at its {'lower' if at_lo else 'upper'} bound")
    if fit is not None and fit < p["poor_fit_pct"]:
        out.append(f"poor fit: {fit:.1f} % < poor_fit_pct={p['poor_fit_pct']}")
    if not res.success:
        out.append(f"optimiser did not converge: {res.message}")
    return out


@_ONE_BLAS_THREAD
def fit_pooled(experiments, model: str = "first_order", *, linear: str = "first_order",
               drift: bool = False, delay_bounds_s=(0.0, 2.0), tp_bounds_s=(1e-3, 60.0),
               wn_bounds_rad_s=(0.01, 100.0), zeta_bounds=(0.05, 10.0),
               threshold_max_vpp: float = 120.0, threshold_grid_vpp: float = 2.5,
               saturation_vpp: float | None = None, saturation_max_vpp: float = 2000.0,
               drift_max_per_min: float = 2.0,
               u_on_vpp: float = 0.0, grid_delays: int = 40, grid_tps: int = 30,
               bound_tol: float = 1e-3, poor_fit_pct: float = 50.0, start=None) -> PlantFit:
    """Fit one plant to one or several experiments by simulation-error least squares.

    Parameters
    ----------
    experiments : Experiment or list of Experiment or list of (u, y, dt_s)
        The trials, each simulated from rest at its own baseline.
    model : {"first_order", "second_order", "third_order", "hammerstein", "recruitment"}, default "first_order"
    linear : {"first_order", "second_order", "third_order"}, default "first_order"
        The Hammerstein model's linear part (ignored otherwise).
    drift : bool, default False
        Also fit ``gain_trend_per_min`` (module docstring).
    delay_bounds_s : (float, float), default (0.0, 2.0)
        Dead time bounds, s.
    tp_bounds_s : (float, float), default (1e-3, 60.0)
        First-order time constant bounds, s.
    wn_bounds_rad_s : (float, float), default (0.01, 100.0)
        Second-order natural frequency bounds, rad/s.
    zeta_bounds : (float, float), default (0.05, 10.0)
        Damping ratio bounds (overdamped allowed).
    threshold_max_vpp : float, default 120.0
        Upper bound of the recruitment threshold, Vpp (also at most 0.9 of the largest input).
    threshold_grid_vpp : float, default 2.5
        Step of the threshold starting grid, Vpp.
    saturation_vpp : float or None, default None
        Fixed saturation of the Hammerstein input, Vpp.
    saturation_max_vpp : float, default 2000.0
        Upper bound of the recruitment curve's fitted saturation, Vpp (its lower bound is a
        tenth of the largest input).
    drift_max_per_min : float, default 2.0
        Bound on ``|gain_trend_per_min|``.
    u_on_vpp : float, default 0.0
        Stimulation is on where ``u > u_on_vpp`` (drift clock).
    grid_delays, grid_tps : int, default 40 and 30
        First-order starting grid (delays at least one sample apart, Tp log-spaced).
    bound_tol : float, default 1e-3
        An estimate within this fraction of its bound range from a bound gets a warning.
    poor_fit_pct : float, default 50.0
        Below this simulation fit percent the result carries a warning.
    start : array_like, optional
        Starting parameter vector instead of the grid (names order, drift last).

    Returns
    -------
    PlantFit
    """
    exps = as_experiments(experiments)
    p = _fit_params(model, linear, drift, delay_bounds_s=delay_bounds_s,
                    tp_bounds_s=tuple(tp_bounds_s), wn_bounds_rad_s=tuple(wn_bounds_rad_s),
                    zeta_bounds=tuple(zeta_bounds), threshold_max_vpp=threshold_max_vpp,
                    threshold_grid_vpp=threshold_grid_vpp, saturation_vpp=saturation_vpp,
                    saturation_max_vpp=saturation_max_vpp,
                    drift_max_per_min=drift_max_per_min, u_on_vpp=u_on_vpp,
                    grid_delays=grid_delays, grid_tps=grid_tps, bound_tol=bound_tol,
                    poor_fit_pct=poor_fit_pct)
    linear = p["linear"]
    y_all = np.concatenate([e.y_deg for e in exps])
    n = y_all.size
    labels = [e.label for e in exps]
    if not any(np.any(e.u_vpp != 0.0) for e in exps):
        why = "input is zero throughout: nothing to identify"
        return PlantFit(None, model, None, tuple((k, None) for k in labels), math.nan, n,
                        len(exps), message=why, reasons={"plant": why, "fit_pct": why}, params=p)
    lo, hi = _bounds(model, linear, exps, p)
    names = list(_linear_names(linear)) + (["threshold_vpp"] if model in NONLINEAR else [])
    names += ["saturation_vpp"] if model == "recruitment" else []
    names += ["gain_trend_per_min"] if p["drift"] else []
    x0 = _start(model, linear, exps, lo, hi, p, start)
    res = least_squares(_residuals, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                        rel_step=1e-6, args=(model, linear, exps, y_all, p))
    theta = res.x
    dof = n - theta.size
    sigma2 = 2.0 * res.cost / dof if dof > 0 else math.nan
    jac = jacobian(lambda x: _residuals(x, model, linear, exps, y_all, p), theta, hi)
    cov, reasons = covariance(jac, sigma2), {}
    if cov is None:
        reasons["cov"] = "Jacobian rank deficient at the optimum: parameters not identifiable"
    k_plant = len(names) - p["drift"]
    plant = _build(model, linear, theta, saturation_vpp)
    if cov is not None:
        plant = replace(plant, cov=cov[:k_plant, :k_plant])
    sims = np.split(res.fun + y_all, np.cumsum([e.y_deg.size for e in exps])[:-1])
    by_exp = []
    for e, s in zip(exps, sims, strict=True):
        v = fit_percent(e.y_deg, s)
        by_exp.append((e.label, v if math.isfinite(v) else None))
    fit = fit_percent(y_all, res.fun + y_all)
    fit = fit if math.isfinite(fit) else None
    if fit is None:
        reasons["fit_pct"] = "output constant: fit percent undefined"
    trend = trend_se = None
    if p["drift"]:
        trend = float(theta[-1])
        trend_se = None if cov is None else float(math.sqrt(max(cov[-1, -1], 0.0)))
    return PlantFit(plant=plant, model=model, fit_pct=fit, fit_pct_by_experiment=tuple(by_exp),
                    sigma_deg=math.sqrt(sigma2) if math.isfinite(sigma2) else math.nan,
                    n_samples=n, n_experiments=len(exps), gain_trend_per_min=trend,
                    gain_trend_se_per_min=trend_se, success=bool(res.success),
                    message=str(res.message),
                    warnings=tuple(_warnings(theta, names, lo, hi, res, fit, p)),
                    reasons=reasons, params=p)


def jacobian(fun, x: np.ndarray, hi: np.ndarray, *, rel_step: float = 1e-6) -> np.ndarray:
    """Forward-difference Jacobian of ``fun`` at ``x``, stepping inwards at a bound.

    The covariance is computed from this rather than from ``least_squares``'s last Jacobian,
    which holds a zero column for a parameter that ends at a bound (a threshold at 0 Vpp).
    """
    f0 = fun(x)
    jac = np.empty((f0.size, x.size))
    for i in range(x.size):
        h = rel_step * max(1.0, abs(x[i]))
        if x[i] + h > hi[i]:
            h = -h
        xi = x.copy()
        xi[i] += h
        jac[:, i] = (fun(xi) - f0) / h
    return jac


def covariance(jac: np.ndarray, sigma2: float, *, cond_max: float = 1e8) -> np.ndarray | None:
    """``sigma2 (J^T J)^-1``, or None when J is rank deficient.

    The rank test is on the column-normalised Jacobian (its condition number at most
    ``cond_max``), so parameters in different units (deg/Vpp, s, Vpp) do not fail it by scale.
    """
    if not math.isfinite(sigma2):
        return None
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0):
        return None
    scaled = jac / norms
    if np.linalg.cond(scaled) > cond_max:
        return None
    inv = np.linalg.inv(scaled.T @ scaled)
    return sigma2 * inv / np.outer(norms, norms)


def fit_second_order(experiments, **kwargs) -> PlantFit:
    """Fit ``K e^{-theta s}/(s^2/wn^2 + 2 zeta s/wn + 1)`` by simulation error (see :func:`fit_pooled`).

    Parameters
    ----------
    experiments : Experiment or list of Experiment or list of (u, y, dt_s)
        One trial or several (pooled, each from its own initial conditions).
    **kwargs
        Keywords of :func:`fit_pooled`.

    Returns
    -------
    PlantFit
        ``.plant`` is a :class:`pipeline.identify.plant.SecondOrderPlant` with covariance.
    """
    return fit_pooled(experiments, "second_order", **kwargs)


def fit_hammerstein(experiments, *, linear: str = "first_order", **kwargs) -> PlantFit:
    """Fit a dead zone below ``threshold_vpp`` then linear dynamics (see :func:`fit_pooled`).

    The threshold is identifiable only when the trials drive the muscle at several amplitudes
    (closed-loop trials do; one open-loop step confounds it with the gain).

    Parameters
    ----------
    experiments : Experiment or list of Experiment or list of (u, y, dt_s)
    linear : {"first_order", "second_order"}, default "first_order"
    **kwargs
        Keywords of :func:`fit_pooled` (``saturation_vpp`` fixes a saturation).

    Returns
    -------
    PlantFit
        ``.plant`` is a :class:`pipeline.identify.plant.HammersteinPlant`; its covariance holds
        the threshold's (``se["threshold_vpp"]``).
    """
    return fit_pooled(experiments, "hammerstein", linear=linear, **kwargs)

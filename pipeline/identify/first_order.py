"""First-order-plus-dead-time plant from an open-loop (or any) record.

Two estimates, both reported (DOMAIN.md section 3):

* **The source's rule** (Souza 2019, section 4.10, eqs. 59-60 corrected): ``Kp = delta_theta /
  delta_V`` between the pre-stimulus level and the plateau at the end of stimulation, and
  ``Tp = (t90 - t10) / 2.2`` from the 10 % and 90 % crossings of delta_theta (the printed eq. 59
  divides an angle by 2.2: a typo). A ramping stimulator folds its ramp into this Tp, and the rule
  has no dead time.
* **A simulation-error least-squares fit** of ``G(s) = Kp e^{-theta s} / (Tp s + 1)`` driven by the
  actual zero-order-held input. The discretisation is exact for any delay, fractional ones
  included: with ``theta = (m + f) dt`` (integer m, 0 <= f < 1), the modified z-transform gives::

      y[k] = alpha y[k-1] + b1 u[k-1-m] + b2 u[k-2-m],   alpha = exp(-dt/Tp)
      b1 = Kp (1 - exp(-(1-f) dt/Tp)),  b2 = Kp (exp(-(1-f) dt/Tp) - alpha)

  which is continuous in theta, so ``scipy.optimize.least_squares`` refines (Kp, Tp, theta) within
  bounds after a grid search over (theta, Tp) with Kp solved in closed form.

Conventions: the amplitude at a time is that of the log row containing it (``u[k]`` holds from
``t[k]`` to ``t[k+1]``); the plant is at rest (y = 0, u = 0) before the first sample, so ``y`` must
be the angle relative to the pre-stimulus baseline. Irregular sampling is resampled onto a uniform
grid first (u zero-order held, y linearly interpolated) and the result says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from .lsq import least_squares
from .plant import FirstOrderPlant
from .validation import fit_percent

__all__ = ["FirstOrderFit", "fit_first_order", "simulate_first_order"]


@dataclass(frozen=True)
class FirstOrderFit:
    """First-order-plus-dead-time plant ``Kp e^{-delay s} / (Tp s + 1)``.

    Attributes
    ----------
    kp : float or None
        Static gain of the least-squares fit, deg/Vpp (output units per input unit).
    tp : float or None
        Time constant of the fit, s.
    delay : float or None
        Dead time of the fit, s (within ``params["delay_bounds_s"]``).
    fit_pct : float or None
        Simulation fit percent of the least-squares model, ``100 (1 - ||y - yhat|| /
        ||y - mean y||)`` over all samples.
    kp_rule, tp_rule : float or None
        The source's rule: ``delta_theta / delta_v`` (deg/Vpp) and ``(t90 - t10) / rise_divisor``
        (s).
    rule_fit_pct : float or None
        Simulation fit percent of ``kp_rule / (tp_rule s + 1)`` (no delay, as the source) on the
        same input.
    t10_s, t90_s : float or None
        Crossing times of 10 % and 90 % of delta_theta, s after stimulation onset.
    delta_theta_deg, delta_v_vpp : float or None
        Plateau changes used by the rule.
    stim_on_s, stim_off_s : float or None
        Times (in the caller's time base) of the first and last samples with ``u > u_on_vpp``.
    cov : ndarray of shape (3, 3) or None
        Asymptotic covariance of (kp, tp, delay) from the Jacobian at the optimum.
    dt_s : float
        Uniform sample period the fit ran at, s.
    n_samples : int
    resampled : bool
        True when the input times were irregular and were resampled onto a uniform grid.
    success : bool
        Whether the optimiser reported convergence.
    message : str
    reasons : dict
        Why each None value is None.
    warnings : tuple of str
        Fit quality findings (estimate at a bound, poor fit).
    params : dict
        Every threshold and convention used.
    """

    kp: float | None
    tp: float | None
    delay: float | None
    fit_pct: float | None
    kp_rule: float | None
    tp_rule: float | None
    rule_fit_pct: float | None
    t10_s: float | None
    t90_s: float | None
    delta_theta_deg: float | None
    delta_v_vpp: float | None
    stim_on_s: float | None
    stim_off_s: float | None
    cov: np.ndarray | None
    dt_s: float
    n_samples: int
    resampled: bool
    success: bool
    message: str
    reasons: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("kp", "tp", "delay", "fit_pct", "kp_rule", "tp_rule", "rule_fit_pct"):
            v = getattr(self, name)
            if v is None and name not in self.reasons:
                raise ValueError(f"{name} is None without a reason")
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be finite or None, got {v}")
        for name in ("fit_pct", "rule_fit_pct"):
            v = getattr(self, name)
            if v is not None and v > 100.0 + 1e-9:
                raise ValueError(f"{name} must be <= 100, got {v}")
        if self.tp is not None and not self.tp > 0:
            raise ValueError(f"tp must be > 0, got {self.tp}")
        if self.delay is not None:
            lo, hi = self.params.get("delay_bounds_s", (0.0, math.inf))
            if not lo - 1e-12 <= self.delay <= hi + 1e-12:
                raise ValueError(f"delay {self.delay} outside delay_bounds_s {(lo, hi)}")
        if self.cov is not None and self.cov.shape != (3, 3):
            raise ValueError(f"cov must have shape (3, 3), got {self.cov.shape}")

    @property
    def plant(self) -> FirstOrderPlant | None:
        """The fitted plant as a :class:`pipeline.identify.plant.FirstOrderPlant` (None unfitted)."""
        if self.kp is None:
            return None
        return FirstOrderPlant(self.kp, self.tp, self.delay, cov=self.cov)

    def to_dict(self) -> dict:
        """Plain-JSON form matching the ``first_order`` object of ``analysis.json``."""
        se = dict.fromkeys(("kp_deg_per_v", "tp_s", "delay_s")) if self.plant is None \
            else self.plant.se
        return {"kp_deg_per_v": self.kp, "tp_s": self.tp, "delay_s": self.delay,
                "kp_se_deg_per_v": se["kp_deg_per_v"], "tp_se_s": se["tp_s"],
                "delay_se_s": se["delay_s"],
                "fit_pct": self.fit_pct, "kp_rule_deg_per_v": self.kp_rule,
                "tp_rule_s": self.tp_rule, "rule_fit_pct": self.rule_fit_pct,
                "t10_s": self.t10_s, "t90_s": self.t90_s, "reasons": dict(self.reasons),
                "warnings": list(self.warnings)}


def simulate_first_order(u, kp: float, tp: float, delay_s: float, dt_s: float) -> np.ndarray:
    """Exact sampled response of ``kp e^{-delay s}/(tp s + 1)`` to a zero-order-held input.

    Parameters
    ----------
    u : array_like of shape (n_samples,)
        Input, held from each sample to the next; zero before the first sample.
    kp : float
        Gain, output units per input unit.
    tp : float
        Time constant, s (> 0).
    delay_s : float
        Dead time, s (>= 0, fractional multiples of ``dt_s`` allowed).
    dt_s : float
        Sample period, s.

    Returns
    -------
    ndarray of shape (n_samples,)
        Output at the sample instants, starting from rest.
    """
    u = np.asarray(u, dtype=float)
    steps = delay_s / dt_s
    m = int(math.floor(steps + 1e-12))
    f = max(steps - m, 0.0)
    alpha = math.exp(-dt_s / tp)
    late = math.exp(-(1.0 - f) * dt_s / tp)
    b = np.zeros(m + 3)
    b[m + 1] = kp * (1.0 - late)
    b[m + 2] = kp * (late - alpha)
    return signal.lfilter(b, [1.0, -alpha], u)


def _check_arrays(t_s, u_vpp, y_deg):
    arrays = []
    for name, v in (("t_s", t_s), ("u_vpp", u_vpp), ("y_deg", y_deg)):
        a = np.asarray(v, dtype=float)
        if a.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite (no NaN or inf)")
        arrays.append(a)
    t, u, y = arrays
    if not t.size == u.size == y.size:
        raise ValueError(f"t_s, u_vpp and y_deg must have the same length, got {t.size}, "
                         f"{u.size} and {y.size}")
    if t.size < 5:
        raise ValueError(f"need at least 5 samples, got {t.size}")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"t_s must be strictly increasing (sample {k + 1} is not after {k})")
    return t, u, y


def _uniform(t, u, y, rtol):
    """Uniform grid at the median period: as is when already uniform, else resampled."""
    d = np.diff(t)
    dt = float(np.median(d))
    if np.max(np.abs(d - dt)) <= rtol * dt:
        return t, u, y, dt, False
    grid = t[0] + dt * np.arange(int(math.floor((t[-1] - t[0]) / dt + 1e-9)) + 1)
    held = np.searchsorted(t, grid, side="right") - 1
    return grid, u[held], np.interp(grid, t, y), dt, True


def _crossing_time(t, y, level, rising):
    """First time ``y`` reaches ``level`` (linear interpolation between samples); must be hit."""
    hit = y >= level if rising else y <= level
    k = int(np.argmax(hit))
    if k == 0:
        return float(t[0])
    y0, y1 = y[k - 1], y[k]
    return float(t[k - 1] + (level - y0) / (y1 - y0) * (t[k] - t[k - 1]))


def _rule(t, u, y, p):
    """Apply the source's Kp and Tp rule; return the values dict and the reasons dict."""
    out = dict.fromkeys(("kp_rule", "tp_rule", "t10_s", "t90_s", "delta_theta_deg",
                         "delta_v_vpp", "stim_on_s", "stim_off_s"))
    reasons = {}
    on = u > p["u_on_vpp"]
    if not on.any():
        reasons["kp_rule"] = reasons["tp_rule"] = (
            f"no stimulation: u never exceeds u_on_vpp={p['u_on_vpp']}")
        return out, reasons
    k_on = int(np.argmax(on))
    k_off = int(on.size - 1 - np.argmax(on[::-1]))
    out["stim_on_s"], out["stim_off_s"] = float(t[k_on]), float(t[k_off])
    pre = (t < t[k_on]) & (t >= t[k_on] - p["baseline_s"])
    theta0 = float(np.mean(y[pre])) if pre.any() else 0.0
    v0 = float(np.mean(u[pre])) if pre.any() else 0.0
    plateau = (t > t[k_off] - p["plateau_s"]) & (t <= t[k_off]) & (t >= t[k_on])
    d_theta = float(np.mean(y[plateau])) - theta0
    d_v = float(np.mean(u[plateau])) - v0
    out["delta_theta_deg"], out["delta_v_vpp"] = d_theta, d_v
    if abs(d_v) <= 1e-12:
        reasons["kp_rule"] = "no voltage change between the pre-stimulus level and the plateau"
    elif d_theta == 0.0:
        reasons["kp_rule"] = "no angle change between the pre-stimulus level and the plateau"
    else:
        scale = 0.8 if p["kp_variant"] == "rise" else 1.0
        out["kp_rule"] = scale * d_theta / d_v
    if d_theta == 0.0:
        reasons["tp_rule"] = "no angle change, no 10-90 % rise"
        return out, reasons
    # The plateau lies inside the stimulated segment, so both levels are always reached there.
    rising = d_theta > 0
    seg = slice(k_on, k_off + 1)
    t10 = _crossing_time(t[seg], y[seg], theta0 + 0.1 * d_theta, rising)
    t90 = _crossing_time(t[seg], y[seg], theta0 + 0.9 * d_theta, rising)
    out["t10_s"], out["t90_s"] = t10 - t[k_on], t90 - t[k_on]
    if t90 > t10:
        out["tp_rule"] = (t90 - t10) / p["rise_divisor"]
    else:
        reasons["tp_rule"] = ("the angle is already past 90 % of its change at stimulation onset "
                              "(no rise to time)")
    return out, reasons


def _grid_start(u, y, dt, lo_d, hi_d, lo_tp, hi_tp, n_delay, n_tp):
    """Best (kp, tp, delay) on a grid, kp by linear least squares for each (tp, delay)."""
    delays = np.unique(np.concatenate([np.arange(lo_d, hi_d + 1e-12, max(dt, (hi_d - lo_d)
                                                                           / n_delay)), [hi_d]]))
    tps = np.geomspace(lo_tp, hi_tp, n_tp)
    best = (math.inf, 0.0, tps[0], delays[0])
    yy = float(y @ y)
    for d in delays:
        for tp in tps:
            g = simulate_first_order(u, 1.0, tp, d, dt)
            gg = float(g @ g)
            if gg == 0.0:
                continue
            gy = float(g @ y)
            rss = yy - gy * gy / gg
            if rss < best[0]:
                best = (rss, gy / gg, tp, d)
    return best[1:]


def _check_options(lo_d, hi_d, lo_tp, hi_tp, kp_variant, rise_divisor, plateau_s, baseline_s):
    if not 0.0 <= lo_d <= hi_d:
        raise ValueError(f"delay_bounds_s must satisfy 0 <= low <= high, got {(lo_d, hi_d)}")
    if not 0.0 < lo_tp < hi_tp:
        raise ValueError(f"tp_bounds_s must satisfy 0 < low < high, got {(lo_tp, hi_tp)}")
    if kp_variant not in ("plateau", "rise"):
        raise ValueError(f"kp_variant must be 'plateau' or 'rise', got {kp_variant!r}")
    if not rise_divisor > 0:
        raise ValueError(f"rise_divisor must be > 0, got {rise_divisor}")
    if not plateau_s > 0:
        raise ValueError(f"plateau_s must be > 0 s, got {plateau_s}")
    if not baseline_s >= 0:
        raise ValueError(f"baseline_s must be >= 0 s, got {baseline_s}")


def _bound_warnings(delay, tp, delay_bounds, tp_bounds, bound_tol) -> list[str]:
    (lo_d, hi_d), (lo_tp, hi_tp) = delay_bounds, tp_bounds
    out = []
    span_d, span_tp = hi_d - lo_d, math.log(hi_tp / lo_tp)
    if span_d > 0 and hi_d - delay <= bound_tol * span_d:
        out.append(f"delay at its upper bound {hi_d:.3g} s: widen delay_bounds_s")
    if lo_d > 0 and span_d > 0 and delay - lo_d <= bound_tol * span_d:
        out.append(f"delay at its lower bound {lo_d:.3g} s")
    if math.log(hi_tp / tp) <= bound_tol * span_tp or math.log(tp / lo_tp) <= bound_tol * span_tp:
        out.append(f"Tp {tp:.3g} s at a bound of tp_bounds_s={(lo_tp, hi_tp)}")
    return out


def fit_first_order(t_s, u_vpp, y_deg, *, delay_bounds_s=(0.0, 2.0), tp_bounds_s=(1e-3, 60.0),
                    u_on_vpp: float = 0.0, baseline_s: float = 0.5, plateau_s: float = 0.5,
                    rise_divisor: float = 2.2, kp_variant: str = "plateau",
                    uniform_rtol: float = 1e-3, grid_delays: int = 40, grid_tps: int = 30,
                    bound_tol: float = 1e-3, poor_fit_pct: float = 50.0) -> FirstOrderFit:
    """Fit ``Kp e^{-delay s} / (Tp s + 1)`` by simulation error, and apply the source's rule.

    Parameters
    ----------
    t_s : array_like of shape (n_samples,)
        Sample times, s, strictly increasing (irregular sampling is resampled).
    u_vpp : array_like of shape (n_samples,)
        Input amplitude, Vpp (commanded, or the measured envelope), zero-order held; ramps and
        saturation are fine, it is used as recorded.
    y_deg : array_like of shape (n_samples,)
        Angle relative to the pre-stimulus baseline, degrees (Kalman-smoothed).
    delay_bounds_s : (float, float), default (0.0, 2.0)
        Bounds on the dead time, s; the lower bound must be >= 0.
    tp_bounds_s : (float, float), default (1e-3, 60.0)
        Bounds on the time constant, s.
    u_on_vpp : float, default 0.0
        Stimulation is "on" where ``u_vpp > u_on_vpp`` (rule only).
    baseline_s : float, default 0.5
        Pre-onset window for the rule's initial levels (0 angle and 0 V when there is none).
    plateau_s : float, default 0.5
        Window ending at the last stimulated sample over which the rule's final angle and voltage
        are averaged.
    rise_divisor : float, default 2.2
        The rule's ``Tp = (t90 - t10) / rise_divisor`` (the source's 2.2; ln 9 = 2.197 is exact
        for a first-order step).
    kp_variant : {"plateau", "rise"}, default "plateau"
        ``"plateau"``: Kp = full angle change / full voltage change (recommended reading of
        eq. 60); ``"rise"``: the literal "(10 % a 90 %)" reading, 0.8 times that.
    uniform_rtol : float, default 1e-3
        Sampling counts as uniform when every interval is within this fraction of the median.
    grid_delays, grid_tps : int, default 40 and 30
        Size of the starting grid (delays at least one sample apart, Tp log-spaced).
    bound_tol : float, default 1e-3
        An estimate within this fraction of the bound range from a bound gets a warning
        (a zero delay at a zero lower bound is not flagged).
    poor_fit_pct : float, default 50.0
        Below this simulation fit percent the result carries a warning.

    Returns
    -------
    FirstOrderFit
    """
    t, u, y = _check_arrays(t_s, u_vpp, y_deg)
    lo_d, hi_d = (float(v) for v in delay_bounds_s)
    lo_tp, hi_tp = (float(v) for v in tp_bounds_s)
    _check_options(lo_d, hi_d, lo_tp, hi_tp, kp_variant, rise_divisor, plateau_s, baseline_s)
    params = {"delay_bounds_s": (lo_d, hi_d), "tp_bounds_s": (lo_tp, hi_tp),
              "u_on_vpp": u_on_vpp, "baseline_s": baseline_s, "plateau_s": plateau_s,
              "rise_divisor": rise_divisor, "kp_variant": kp_variant,
              "uniform_rtol": uniform_rtol, "grid_delays": grid_delays, "grid_tps": grid_tps,
              "bound_tol": bound_tol, "poor_fit_pct": poor_fit_pct,
              "initial_state": "rest (y = 0, u = 0 before the first sample)",
              "input_hold": "zero-order hold, exact discretisation (modified z-transform)",
              "fit_pct": "simulation, NRMSE over all samples"}
    t, u, y, dt, resampled = _uniform(t, u, y, uniform_rtol)
    params["dt_s"] = dt
    rule, reasons = _rule(t, u, y, params)
    warnings = []

    rule_fit = None
    if rule["kp_rule"] is not None and rule["tp_rule"] is not None:
        v = fit_percent(y, simulate_first_order(u, rule["kp_rule"], rule["tp_rule"], 0.0, dt))
        rule_fit = v if math.isfinite(v) else None
        if rule_fit is None:
            reasons["rule_fit_pct"] = "output constant: fit percent undefined"
    else:
        reasons["rule_fit_pct"] = "rule Kp or Tp unavailable"

    kp = tp = delay = fit = cov = None
    success, message = False, ""
    hi_d_eff = min(hi_d, dt * (t.size - 3))
    if not np.any(u != 0.0):
        message = "input is zero throughout: nothing to identify"
        for k in ("kp", "tp", "delay", "fit_pct"):
            reasons[k] = message
    elif lo_d > hi_d_eff:
        message = f"delay lower bound {lo_d} s exceeds the record length"
        for k in ("kp", "tp", "delay", "fit_pct"):
            reasons[k] = message
    else:
        x0 = _grid_start(u, y, dt, lo_d, hi_d_eff, lo_tp, hi_tp, grid_delays, grid_tps)

        def resid(p):
            return simulate_first_order(u, p[0], p[1], p[2], dt) - y

        res = least_squares(resid, x0, bounds=([-np.inf, lo_tp, lo_d], [np.inf, hi_tp, hi_d_eff]),
                            method="trf", x_scale="jac", rel_step=1e-6)
        kp, tp, delay = (float(v) for v in res.x)
        success, message = bool(res.success), str(res.message)
        v = fit_percent(y, y + res.fun)
        fit = v if math.isfinite(v) else None
        if fit is None:
            reasons["fit_pct"] = "output constant: fit percent undefined"
        elif fit < poor_fit_pct:
            warnings.append(f"poor first-order fit: {fit:.1f} % < poor_fit_pct={poor_fit_pct}")
        jtj = res.jac.T @ res.jac
        dof = t.size - 3
        if dof > 0 and np.linalg.cond(jtj) < 1e12:
            cov = (2.0 * res.cost / dof) * np.linalg.inv(jtj)
        warnings += _bound_warnings(delay, tp, (lo_d, hi_d_eff), (lo_tp, hi_tp), bound_tol)
        if not success:
            warnings.append(f"optimiser did not converge: {message}")

    return FirstOrderFit(kp=kp, tp=tp, delay=delay, fit_pct=fit, kp_rule=rule["kp_rule"],
                         tp_rule=rule["tp_rule"], rule_fit_pct=rule_fit, t10_s=rule["t10_s"],
                         t90_s=rule["t90_s"], delta_theta_deg=rule["delta_theta_deg"],
                         delta_v_vpp=rule["delta_v_vpp"], stim_on_s=rule["stim_on_s"],
                         stim_off_s=rule["stim_off_s"], cov=cov, dt_s=dt, n_samples=t.size,
                         resampled=resampled, success=success, message=message, reasons=reasons,
                         warnings=tuple(warnings), params=params)

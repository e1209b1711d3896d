"""The controller read back from a closed-loop log: Kc, Tc and the set-point weight, with CIs.

With integral gain ``Ki``, proportional gain ``Kp`` and set-point weight ``b`` the Tustin
incremental PI law is (DOMAIN.md section 5)::

    u[k] - u[k-1] = Ki (Ts/2) (e[k] + e[k-1]) + Kp (b (r[k] - r[k-1]) - (y[k] - y[k-1])),  e = r - y

linear in ``(Ki, Kp, Kp b)``. The controller starts at rest at the stimulation onset (its output
0, its past angle the onset angle, its past setpoint ``r_before``: 0 when it is switched on with
the stimulation, its memory zeroed, as the simulator's stimulator; or the setpoint logged just
before the onset), so the law summed from the onset reads, at every row k::

    u[k] = Ki I[k] - Kp y[k] + (Kp b) (r[k] - r_before),   I[k] = (Ts/2) sum_{j<=k} (e[j] + e[j-1])

with ``y`` the angle relative to the onset row (the source's relative angle). Least squares on
the rows whose logged command is the law's own output (strictly inside ``(0, max_vpp)``, after the
start ramp) recovers the three gains with their covariance; summing keeps the chain through rows
the clip or the ramp hide (the law has no anti-windup: its memory is its own output). The three
readings of the source's ``(Kc, Tc)`` are

* ``"ip"``    (b = 0, the printed law):    ``Ki = Kc``,      ``Kp = Kc Tc``
* ``"error"`` (b = 1):                      ``Ki = Kc``,      ``Kp = Kc Tc``
* ``"isa"``   (b = 1, ``Kc (1 + 1/(Tc s))``): ``Ki = Kc / Tc``, ``Kp = Kc``

``b`` separates the first from the other two only where the setpoint steps after the controller
started: with a zeroed memory the first row is such a step (the b = 1 laws kick by ``Kp r``);
with the logged setpoint remembered and held, the I-P and error-based laws are the same
controller, and the fit says so. The error-based and ISA readings are one law read two ways,
told apart by which one the manifest's numbers match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from pipeline.constants import DEFAULT_MAX_VPP
from pipeline.params import ReadbackParams

__all__ = ["ControllerFit", "ControllerMismatchWarning", "fit_controller"]

#: The defaults are the ``[readback]`` analysis parameters'.
_DEFAULTS = ReadbackParams()


class ControllerMismatchWarning(UserWarning):
    """The controller read back from a log disagrees with the manifest beyond its CI."""


@dataclass(frozen=True)
class ControllerFit:
    """Result of :func:`fit_controller`.

    Attributes
    ----------
    form : {"ip", "error", "isa"} or None
        The reading chosen (None when the fit failed; see ``reasons``).
    kc, tc : float or None
        The controller's settings in that reading, Vpp/(deg s) and s (ISA: Vpp/deg and s).
    kc_ci, tc_ci : tuple of float or None
        Their confidence intervals (delta method), same units.
    b : float or None
        Set-point weight (None where the setpoint never steps after the onset: not identifiable).
    b_ci : tuple of float or None
    ki, kp : float or None
        Integral (Vpp/(deg s)) and proportional (Vpp/deg) gains.
    readings : dict
        ``{form: {"kc", "tc"}}`` for every form the data do not exclude.
    n_rows : int
        Rows used.
    rms_residual_vpp : float or None
        RMS of the least-squares residual, Vpp.
    warnings : tuple of str
        Disagreements with the manifest beyond the CI (empty without a manifest).
    reasons : dict
        Why a value is None, or how the form was chosen.
    params : dict
    """

    form: str | None
    kc: float | None
    tc: float | None
    kc_ci: tuple[float, float] | None
    tc_ci: tuple[float, float] | None
    b: float | None
    b_ci: tuple[float, float] | None
    ki: float | None
    kp: float | None
    readings: dict
    n_rows: int
    rms_residual_vpp: float | None
    warnings: tuple[str, ...] = ()
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return the JSON-ready ``controller_fit`` object of a trial."""
        out = {k: getattr(self, k) for k in ("form", "kc", "tc", "b", "ki", "kp", "n_rows",
                                              "rms_residual_vpp")}
        for k in ("kc_ci", "tc_ci", "b_ci"):
            out[k] = None if getattr(self, k) is None else list(getattr(self, k))
        out.update(readings={k: dict(v) for k, v in self.readings.items()},
                   warnings=list(self.warnings), reasons=dict(self.reasons),
                   params=dict(self.params))
        return out


def _failed(why: str, n_rows: int, params: dict) -> ControllerFit:
    keys = ("form", "kc", "tc", "kc_ci", "tc_ci", "b", "b_ci", "ki", "kp", "rms_residual_vpp")
    return ControllerFit(**dict.fromkeys(keys), readings={}, n_rows=n_rows,
                         reasons={k: why for k in keys}, params=params)


def _regressors(angle, setpoint, stim, h, r_before=None):
    """Onset index, the summed-law regressors (n, 3) and the relative angle, from the onset on."""
    on = np.flatnonzero(stim)
    k0 = int(on[0])
    if r_before is None:
        r_before = float(setpoint[k0 - 1]) if k0 > 0 else float(setpoint[k0])
    y = angle[k0:] - angle[k0]
    r = setpoint[k0:]
    e = r - y
    e_prev = np.concatenate([[r_before], e[:-1]])   # the past angle at the onset is the onset's
    integral = h * np.cumsum(e + e_prev)
    return k0, np.column_stack([integral, -y, r - r_before])


def _delta_ci(value, grad, cov, q):
    se = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return (value - q * se, value + q * se)


def fit_controller(t_s, command_vpp, angle_deg, setpoint_deg, *, stim=None,
                   max_vpp: float = DEFAULT_MAX_VPP, skip_s: float = _DEFAULTS.skip_s,
                   manifest: dict | None = None,
                   confidence: float = _DEFAULTS.confidence,
                   manifest_rel_tol: float = _DEFAULTS.manifest_rel_tol,
                   min_rows: int = _DEFAULTS.min_rows,
                   min_r2: float = _DEFAULTS.min_r2,
                   reference_before_deg: float | None = None) -> ControllerFit:
    """Read the PI controller back from one closed-loop log (module docstring for the law).

    Parameters
    ----------
    t_s : array_like of shape (n,)
        Log row times, s (uniform: the control period is their median step).
    command_vpp : array_like of shape (n,)
        Logged command (what the stimulator put out), Vpp.
    angle_deg : array_like of shape (n,)
        Logged angle the controller read, degrees (any offset: it is taken relative to the onset).
    setpoint_deg : array_like of shape (n,)
        Logged setpoint, degrees.
    stim : array_like of bool, optional
        Rows with stimulation on (default: command > 0); the first one is the onset.
    max_vpp : float, default 242.0
        Output clip; rows at either limit are not the law's output and are left out.
    skip_s : float, default 2.0
        Rows before ``onset + skip_s`` are left out (the stimulator's start ramp scales the
        output there: up to 1.5 s in the simulator, not stated by the source); the sum still runs
        through them.
    manifest : dict, optional
        The manifest's ``{"type": "pi", "kc", "tc"[, "form"]}``: chooses between the error-based
        and ISA readings and is checked against the fit.
    confidence : float, default 0.95
        Confidence level of the intervals.
    manifest_rel_tol : float, default 0.02
        Relative difference below which the manifest agrees whatever the CI (manifests print two
        or three significant digits).
    min_rows : int, default 10
        Fewest usable rows for a fit.
    min_r2 : float, default 0.99
        Least share of the command's variance the law must explain: a log whose command is the
        controller's own output is explained to rounding, anything less is not this law.
    reference_before_deg : float, optional
        The setpoint the controller remembers from before the onset: 0.0 for a controller
        switched on with the stimulation, its memory zeroed (``[replay] setpoint_before_onset =
        "zero"``, the simulator's stimulator); None (default) the setpoint logged just before
        the onset.

    Returns
    -------
    ControllerFit
        Also usable without a manifest (``fes init`` reading a log's controller): the form is
        then the I-P law where b is near 0 or not identifiable, else the error-based reading.
    """
    t = np.asarray(t_s, float)
    u = np.asarray(command_vpp, float)
    y = np.asarray(angle_deg, float)
    r = np.asarray(setpoint_deg, float)
    on = (u > 0) if stim is None else np.asarray(stim, bool)
    params = {"confidence": confidence, "manifest_rel_tol": manifest_rel_tol,
              "min_rows": min_rows, "min_r2": min_r2, "max_vpp": float(max_vpp), "skip_s": float(skip_s),
              "law": "Tustin PI summed from the onset; rows with the command strictly inside "
                     "(0, max_vpp) after the ramp"}
    if not (t.shape == u.shape == y.shape == r.shape == on.shape) or t.ndim != 1:
        raise ValueError("t_s, command_vpp, angle_deg, setpoint_deg and stim must be 1-D arrays "
                         "of one length")
    if not on.any():
        return _failed("no row with stimulation on", 0, params)
    dt = float(np.median(np.diff(t)))
    k0, phi = _regressors(y, r, on, dt / 2.0, reference_before_deg)
    params["reference_before_deg"] = reference_before_deg
    u_on, t_on = u[k0:], t[k0:] - t[k0]
    use = on[k0:] & (u_on > 0) & (u_on < max_vpp) & (t_on >= skip_s - 1e-9) & np.all(
        np.isfinite(phi), axis=1) & np.isfinite(u_on)
    # the law is summed from the onset: once stimulation stops the controller is reset
    stop = np.flatnonzero(~on[k0:])
    if stop.size:
        use[stop[0]:] = False
    n = int(use.sum())
    if n < min_rows:
        return _failed(f"{n} usable rows (command inside (0, {max_vpp:g}) Vpp after the ramp), "
                       f"fewer than {min_rows}", n, params)
    step = bool(np.ptp(phi[use, 2]) > 0 or np.any(phi[use, 2] != 0))
    cols = [0, 1, 2] if step else [0, 1]
    x, target = phi[use][:, cols], u_on[use]
    theta, *_ = np.linalg.lstsq(x, target, rcond=None)
    resid = target - x @ theta
    dof = max(n - len(cols), 1)
    s2 = float(resid @ resid) / dof
    cov = s2 * np.linalg.pinv(x.T @ x)
    q = float(stats.t.ppf(0.5 + confidence / 2, dof))
    spread = float(np.sum((target - target.mean()) ** 2))
    r2 = 1.0 - float(resid @ resid) / spread if spread > 0 else 0.0
    params["r2"] = r2
    if r2 < min_r2:
        return _failed(f"the PI law explains {100 * r2:.1f} % of the command's variance (< "
                       f"{100 * min_r2:g} %): not this controller's output", n, params)
    return _readings(theta, cov, q, step, manifest, manifest_rel_tol, n,
                     float(np.sqrt(np.mean(resid ** 2))), params)


def _readings(theta, cov, q, step, manifest, rel_tol, n, rms, params) -> ControllerFit:
    """Return the three readings, the chosen form, its CIs and the manifest check."""
    ki, kp = float(theta[0]), float(theta[1])
    reasons = {}
    if not (ki > 0 and kp > 0):
        return _failed(f"the fitted gains are not positive (Ki = {ki:.3g}, Kp = {kp:.3g}): not a "
                       "PI law on these rows", n, params)
    b = b_ci = None
    if step:
        kpb = float(theta[2])
        b = kpb / kp
        b_ci = _delta_ci(b, np.array([0.0, -kpb / kp ** 2, 1.0 / kp]), cov, q)
    else:
        reasons["b"] = ("the setpoint does not change after the onset: b is not identifiable "
                        "(the I-P and error-based laws are the same controller here)")
    tc_kc = kp / ki
    pad = cov if cov.shape[0] == 3 else np.pad(cov, (0, 1))
    readings = {"ip": {"kc": ki, "tc": tc_kc}, "error": {"kc": ki, "tc": tc_kc},
                "isa": {"kc": kp, "tc": tc_kc}}
    grads = {"ip": (np.array([1.0, 0, 0]), np.array([-kp / ki ** 2, 1 / ki, 0])),
             "isa": (np.array([0, 1.0, 0]), np.array([-kp / ki ** 2, 1 / ki, 0]))}
    grads["error"] = grads["ip"]
    if b is not None:   # b decides I-P against the other two
        drop = ("error", "isa") if abs(b) < abs(b - 1.0) else ("ip",)
        readings = {k: v for k, v in readings.items() if k not in drop}
    else:
        readings.pop("error")  # the same controller as "ip" here
    form, why = _choose(readings, manifest)
    reasons["form"] = why
    kc, tc = readings[form]["kc"], readings[form]["tc"]
    gk, gt = grads[form]
    kc_ci, tc_ci = _delta_ci(kc, gk, pad, q), _delta_ci(tc, gt, pad, q)
    fit = ControllerFit(form=form, kc=kc, tc=tc, kc_ci=kc_ci, tc_ci=tc_ci, b=b, b_ci=b_ci,
                        ki=ki, kp=kp, readings=readings, n_rows=n, rms_residual_vpp=rms,
                        reasons=reasons, params=params)
    return _checked(fit, manifest, rel_tol)


def _choose(readings: dict, manifest: dict | None) -> tuple[str, str]:
    """Return the reading closest to the manifest (log distance), or the default without one."""
    if manifest and manifest.get("type") == "pi" and len(readings) > 1:
        kc, tc = float(manifest["kc"]), float(manifest["tc"])
        dist = {f: abs(math.log(v["kc"] / kc)) + abs(math.log(v["tc"] / tc))
                for f, v in readings.items()}
        form = min(dist, key=dist.get)
        return form, f"the reading closest to the manifest's Kc, Tc among {sorted(readings)}"
    form = next(f for f in ("ip", "error", "isa") if f in readings)
    return form, ("the only reading left" if len(readings) == 1 else
                  f"no manifest to choose among {sorted(readings)}: the first of ip, error, isa")


def _checked(fit: ControllerFit, manifest: dict | None, rel_tol: float) -> ControllerFit:
    """Add a warning for every manifest value outside the fit's CI (and beyond ``rel_tol``)."""
    if not manifest or manifest.get("type") != "pi":
        return fit
    out = []
    for name, ci in (("kc", fit.kc_ci), ("tc", fit.tc_ci)):
        stated, got = float(manifest[name]), getattr(fit, name)
        if not (ci[0] <= stated <= ci[1]) and abs(stated - got) > rel_tol * abs(stated):
            out.append(f"the log's controller has {name} = {got:.4g} ({100 * fit.params['confidence']:g} "
                       f"% CI {ci[0]:.4g} to {ci[1]:.4g}) read as {fit.form}, the manifest says "
                       f"{stated:.4g}")
    stated_form = manifest.get("form")
    if stated_form and stated_form != fit.form and stated_form in ("ip", "error", "isa") and (
            fit.b is not None or {stated_form, fit.form} != {"ip", "error"}):
        out.append(f"the log's controller reads as the {fit.form} form, the manifest says "
                   f"{stated_form}")
    if not out:
        return fit
    from dataclasses import replace

    return replace(fit, warnings=tuple(out))

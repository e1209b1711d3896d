"""Discrete closed-loop replay of a controller against a plant, with the stimulator's constraints.

Timing at sample k (period ``dt_s``, the trial's log period): the angle ``y[k]`` is measured, the
controller computes its output ``v[k]`` from ``r[k], y[k]`` and its memory, the stimulator applies
``u[k] = clip(v[k], 0, ceiling[k]) * ramp_gain[k]`` during ``[t_k, t_k+1)``, and the plant receives
``u[k - n_delay]`` (zero before the start).  So a discrete plant must be strictly proper.

Controllers (all run as one RST recursion ``S(q^-1) v = T(q^-1) r - R(q^-1) y``; the loop starts
at rest: past outputs 0, past angles the first angle, past setpoints ``reference_before_deg``):

* ``{"type": "pi", "kc", "tc"}``: ``C(s) = Kc (Tc s + 1)/s`` discretised with Tustin
  (:func:`pi_polynomials`).  ``pi_form="ip"`` (default) is the source's law, the setpoint entering
  only through the integrator::

      v[k] = v[k-1] + Kc (Ts/2)(r[k] + r[k-1]) - Kc (Ts/2 + Tc) y[k] + Kc (Tc - Ts/2) y[k-1]

  ``"error"`` applies the same C(z) to ``e = r - y``; ``"isa"`` reads (Kc, Tc) as ``Kc (1 + 1/(Tc s))``.
* ``{"type": "rst", "r", "s", "t"}``: ascending powers of q^-1 (:mod:`pipeline.design.rst`).
* ``{"type": "lqr", "k", "n"}``: ``v = n r - k x`` on the state of a ``control.StateSpace`` plant
  (full state, no observer, as in the sources; :mod:`pipeline.design.lqr`).

Without anti-windup (the source has none) the recursion remembers its own unclipped output ``v``,
so it winds up while the output is saturated; with ``anti_windup=True`` it remembers the clipped
output instead (Landau & Zito's anti-windup for RST; for the incremental PI this is clamping).
"""

from __future__ import annotations

import math
import operator
import sys
import types
from collections import deque
from dataclasses import dataclass, field

import control as ct
import numpy as np

from pipeline.constants import DEFAULT_MAX_VPP

__all__ = ["ReplayResult", "replay", "pi_polynomials", "PiCandidate", "PiRecommendation",
           "recommend_pi"]

PI_FORMS = ("ip", "error", "isa")


@dataclass(frozen=True)
class ReplayResult:
    """Closed-loop trajectory from :func:`replay`.

    Attributes
    ----------
    t_s : ndarray of shape (n_samples,)
        Sample times from 0, s.
    reference_deg : ndarray of shape (n_samples,)
        Setpoint, degrees.
    angle_deg : ndarray of shape (n_samples,)
        Plant output (measured angle), degrees; NaN after a divergence.
    command_vpp : ndarray of shape (n_samples,)
        Agonist amplitude the stimulator puts out (after clipping and ramp), Vpp.
    controller_output_vpp : ndarray of shape (n_samples,)
        Controller output before the stimulator's limits, Vpp.
    antagonist_vpp : ndarray of shape (n_samples,)
        Antagonist amplitude, ``antagonist_ratio * command_vpp``, Vpp.
    saturated : ndarray of bool, shape (n_samples,)
        True where the controller output was outside ``[0, ceiling]``.
    success : bool
        False if the loop diverged (non-finite angle); the arrays are then NaN from there on.
    message : str
    params : dict
        Every keyword used, the delay in samples and the controller.
    """

    t_s: np.ndarray
    reference_deg: np.ndarray
    angle_deg: np.ndarray
    command_vpp: np.ndarray
    controller_output_vpp: np.ndarray
    antagonist_vpp: np.ndarray
    saturated: np.ndarray
    success: bool
    message: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.t_s.ndim != 1 or self.t_s.size == 0:
            raise ValueError(f"t_s must be a non-empty 1-D array, got shape {self.t_s.shape}")
        if self.t_s.size > 1 and not np.all(np.diff(self.t_s) > 0):
            raise ValueError("t_s must be strictly increasing")
        for name in ("reference_deg", "angle_deg", "command_vpp", "controller_output_vpp",
                     "antagonist_vpp", "saturated"):
            if getattr(self, name).shape != self.t_s.shape:
                raise ValueError(f"{name} does not match the time vector: shape "
                                 f"{getattr(self, name).shape}, expected {self.t_s.shape}")
        if self.saturated.dtype != bool:
            raise ValueError(f"saturated must be a bool array, got {self.saturated.dtype}")


def pi_polynomials(kc: float, tc: float, *, dt_s: float, form: str = "ip"):
    """The discrete PI law as RST polynomials ``(r, s, t)``, ascending powers of q^-1.

    Tustin, ``s = (2/Ts)(1 - q^-1)/(1 + q^-1)``, ``S = 1 - q^-1`` in every form:

    * ``"ip"``:    ``T = Kc Ts/2 (1 + q^-1)``, ``R = Kc (Tc + Ts/2) - Kc (Tc - Ts/2) q^-1``
    * ``"error"``: ``T = R = Kc (Tc + Ts/2) - Kc (Tc - Ts/2) q^-1``
    * ``"isa"``:   ``T = R = Kc (1 + Ts/(2 Tc)) - Kc (1 - Ts/(2 Tc)) q^-1``

    Parameters
    ----------
    kc : float
        Integral gain, Vpp/(deg s) (``"isa"``: proportional gain, Vpp/deg).
    tc : float
        Zero time constant (``"isa"``: integral time), s, > 0.
    dt_s : float
        Control period, s.
    form : {"ip", "error", "isa"}
    """
    if form not in PI_FORMS:
        raise ValueError(f"pi_form must be one of {PI_FORMS}, got {form!r}")
    for name, v in (("kc", kc), ("tc", tc), ("dt_s", dt_s)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"PI {name} must be a finite number > 0, got {v!r}")
    h = dt_s / 2.0
    s = np.array([1.0, -1.0])
    if form == "isa":
        r = kc * np.array([1.0 + h / tc, -(1.0 - h / tc)])
        return r, s, r.copy()
    r = kc * np.array([tc + h, -(tc - h)])
    t = kc * h * np.array([1.0, 1.0]) if form == "ip" else r.copy()
    return r, s, t


def _controller(controller: dict, dt_s: float, pi_form: str):
    """Normalise a controller dict to ``("rst", r, s, t)`` or ``("lqr", k, n)``."""
    if not isinstance(controller, dict) or "type" not in controller:
        raise ValueError(f"controller must be a dict with a 'type' key, got {controller!r}")
    kind = controller["type"]
    if kind == "pi":
        missing = {"kc", "tc"} - set(controller)
        if missing:
            raise ValueError(f"PI controller needs keys kc and tc; missing {sorted(missing)}")
        return ("rst", *pi_polynomials(float(controller["kc"]), float(controller["tc"]),
                                       dt_s=dt_s, form=pi_form))
    if kind == "rst":
        missing = {"r", "s", "t"} - set(controller)
        if missing:
            raise ValueError(f"RST controller needs keys r, s, t; missing {sorted(missing)}")
        r, s, t = (np.atleast_1d(np.asarray(controller[k], dtype=float)) for k in "rst")
        for name, arr in (("r", r), ("s", s), ("t", t)):
            if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"RST {name} must be a non-empty finite 1-D sequence")
        if s[0] == 0:
            raise ValueError("RST s[0] must be non-zero (the law divides by it)")
        return "rst", r, s, t
    if kind == "lqr":
        missing = {"k", "n"} - set(controller)
        if missing:
            raise ValueError(f"LQR controller needs keys k and n; missing {sorted(missing)}")
        k = np.asarray(controller["k"], dtype=float).ravel()
        return "lqr", k, float(controller["n"])
    raise ValueError(f"controller type must be 'pi', 'rst' or 'lqr', got {kind!r}")


class _LinearPlant:
    """Discrete strictly proper SISO state-space update in numpy."""

    def __init__(self, plant, dt_s: float):
        if not plant.issiso():
            raise ValueError("plant must be SISO (one input: agonist amplitude, one output: angle)")
        if plant.isctime() or plant.dt is True or not math.isclose(plant.dt, dt_s, rel_tol=1e-9):
            raise ValueError(f"plant must be discrete with dt == dt_s = {dt_s} s, got dt = "
                             f"{plant.dt!r} (discretise with control.c2d or pipeline.identify)")
        sys = plant if isinstance(plant, ct.StateSpace) else ct.ss(plant)
        self.a, self.b = np.asarray(sys.A, float), np.asarray(sys.B, float)[:, 0]
        self.c = np.asarray(sys.C, float)[0]
        if np.any(np.asarray(sys.D) != 0):
            raise ValueError("plant must be strictly proper (D = 0): the angle measured at a "
                             "sample cannot depend on the command computed from it")
        self.is_state_space = isinstance(plant, ct.StateSpace)
        self.x = np.zeros(self.a.shape[0])


def _is_leg(plant) -> bool:
    return callable(getattr(plant, "reset", None)) and callable(getattr(plant, "step", None))


def replay(plant, controller: dict, reference_deg, *, dt_s: float, max_vpp: float = DEFAULT_MAX_VPP,
           anti_windup: bool = False, ramp_vpp_per_s: float | None = None,
           ramp_s: float | None = None, antagonist_ratio: float = 0.0,
           input_delay_s: float = 0.0, y0_deg: float = 0.0, pi_form: str = "ip",
           reference_before_deg: float | None = None) -> ReplayResult:
    """Run ``controller`` in closed loop with ``plant`` at the log period.

    Parameters
    ----------
    plant : control.TransferFunction or control.StateSpace, or leg object
        Discrete SISO plant from agonist amplitude (Vpp) to angle (degrees) with ``dt == dt_s``
        and no direct feed-through (e.g. ``pipeline.identify.convert.first_order_to_tf``), or an
        object with ``reset()`` and ``step(u_vpp) -> angle_deg`` that applies ``u_vpp`` for one
        period and returns the angle at its end (called ``step(u_vpp, antagonist_vpp=...)`` when
        ``antagonist_ratio > 0``); its angles are relative to the reset position, so the angle
        at sample 0 is 0.
    controller : dict
        ``{"type": "pi", "kc", "tc"}``, ``{"type": "rst", "r", "s", "t"}`` or
        ``{"type": "lqr", "k", "n"}`` (module docstring).
    reference_deg : array_like of shape (n_samples,)
        Setpoint at each sample, degrees (same frame as the angle).
    dt_s : float
        Sample period, s.
    max_vpp : float, default :data:`pipeline.constants.DEFAULT_MAX_VPP` (242 Vpp)
        Stimulator saturation (transformer limit), Vpp.
    anti_windup : bool, default False
        Controller memory holds the clipped output instead of its own (the source has none).
    ramp_vpp_per_s : float, optional
        Start ramp as a ceiling ``min(max_vpp, ramp_vpp_per_s * t)``; counts as saturation.
    ramp_s : float, optional
        Start ramp as the pulse generator's DAC gain ``min(1, t / ramp_s)`` multiplying the clipped
        output (``pipeline.simulate.stimulator.output_vpp``); not a saturation.
    antagonist_ratio : float, default 0.0
        Antagonist amplitude as a fraction of the agonist's, in [0, 1].  Linear plants take only
        the agonist; the antagonist is recorded (and passed to leg objects).
    input_delay_s : float, default 0.0
        Extra transport delay before the plant, s; must be a whole number of samples.
    y0_deg : float, default 0.0
        Angle offset added to a linear plant's output (the angle at rest without stimulation);
        must be 0 for leg objects, whose ``reset()`` sets their start.
    pi_form : {"ip", "error", "isa"}, default "ip"
        Discrete PI structure for ``"pi"`` controllers (:func:`pi_polynomials`).
    reference_before_deg : float, optional
        Setpoint the controller remembers from before the first sample.  None (default) means
        ``reference_deg[0]``: the target is set before stimulation starts, as in the source's GUI
        and the simulator; 0.0 makes the setpoint a step at sample 0 (python-control's
        zero-initial-condition convention).  Past angles are the first angle, past outputs 0.

    Returns
    -------
    ReplayResult
    """
    dt_s = float(dt_s)
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a finite number > 0 s, got {dt_s!r}")
    ref = np.asarray(reference_deg, dtype=float)
    if ref.ndim != 1 or ref.size == 0 or not np.all(np.isfinite(ref)):
        raise ValueError(f"reference_deg must be a non-empty finite 1-D array, got shape "
                         f"{ref.shape}")
    if not (np.isfinite(max_vpp) and max_vpp > 0):
        raise ValueError(f"max_vpp must be > 0 Vpp, got {max_vpp!r}")
    if not 0.0 <= antagonist_ratio <= 1.0:
        raise ValueError(f"antagonist_ratio must be within [0, 1], got {antagonist_ratio!r}")
    for name, v in (("ramp_vpp_per_s", ramp_vpp_per_s), ("ramp_s", ramp_s)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be None or a finite number > 0, got {v!r}")
    n_delay = int(round(input_delay_s / dt_s))
    if input_delay_s < 0 or not math.isclose(n_delay * dt_s, input_delay_s, abs_tol=1e-9 * dt_s):
        raise ValueError(f"input_delay_s must be a non-negative whole number of samples of "
                         f"dt_s = {dt_s} s, got {input_delay_s!r}")
    kind, *law = _controller(controller, dt_s, pi_form)

    leg = lin = None
    if isinstance(plant, ct.LTI):
        lin = _LinearPlant(plant, dt_s)
        if kind == "lqr":
            if not lin.is_state_space or lin.a.shape[0] != law[0].size:
                raise ValueError(f"an LQR controller needs a control.StateSpace plant with "
                                 f"{law[0].size} states (the states its gain refers to)")
    elif _is_leg(plant):
        if kind == "lqr":
            raise ValueError("an LQR controller needs a control.StateSpace plant, not a leg object")
        if y0_deg != 0.0:
            raise ValueError("y0_deg must be 0 for a leg object (its reset() sets the start)")
        leg = plant
        leg.reset()
    else:
        raise TypeError(f"plant must be a discrete control.TransferFunction/StateSpace or an "
                        f"object with reset() and step(u_vpp); got {type(plant).__name__}")

    n = ref.size
    t_s = np.arange(n) * dt_s
    angle = np.full(n, np.nan)
    out = np.full(n, np.nan)
    cmd = np.full(n, np.nan)
    sat = np.zeros(n, dtype=bool)
    ceiling = np.full(n, float(max_vpp))
    if ramp_vpp_per_s is not None:
        ceiling = np.minimum(ceiling, ramp_vpp_per_s * t_s)
    gain = np.ones(n) if ramp_s is None else np.clip(t_s / ramp_s, 0.0, 1.0)
    if kind == "rst":
        # plain floats: the polynomials are short and numpy's per-call overhead would dominate
        r_poly, s_poly, t_poly = (arr.tolist() for arr in law)
        s0, s_tail = s_poly[0], s_poly[1:]
        r_before = ref[0] if reference_before_deg is None else float(reference_before_deg)
        r_mem = deque([r_before] * len(t_poly), maxlen=len(t_poly))   # r[k], r[k-1], ...
        y_mem = None  # filled with the first angle: the leg was at rest before the start
        v_mem = deque([0.0] * len(s_tail), maxlen=max(len(s_tail), 1))
    else:
        k_gain, n_ref = law
    ref_l, ceil_l, gain_l = ref.tolist(), ceiling.tolist(), gain.tolist()
    pipe = deque([0.0] * n_delay)
    y_next = 0.0
    success, message = True, "ok"
    with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported, not warned
        for k in range(n):
            y_k = float(lin.c @ lin.x) + y0_deg if leg is None else y_next
            if not math.isfinite(y_k):
                success = False
                message = f"the angle diverged (non-finite) at t = {t_s[k]:.6g} s"
                break
            angle[k] = y_k
            if kind == "rst":
                r_mem.appendleft(ref_l[k])
                if y_mem is None:
                    y_mem = deque([y_k] * len(r_poly), maxlen=len(r_poly))
                y_mem.appendleft(y_k)
                v = (sum(map(operator.mul, t_poly, r_mem)) - sum(map(operator.mul, r_poly, y_mem))
                     - sum(map(operator.mul, s_tail, v_mem))) / s0
            else:
                v = n_ref * ref_l[k] - float(k_gain @ lin.x)
            top = ceil_l[k]
            clipped = min(max(v, 0.0), top)
            sat[k] = v < 0.0 or v > top
            out[k] = v
            applied = clipped * gain_l[k]
            cmd[k] = applied
            if kind == "rst" and s_tail:
                v_mem.appendleft(clipped if anti_windup else v)
            pipe.append(applied)
            u_in = pipe.popleft()
            if leg is None:
                lin.x = lin.a @ lin.x + lin.b * u_in
            elif k + 1 < n:
                y_next = float(leg.step(u_in, antagonist_vpp=antagonist_ratio * u_in)
                               if antagonist_ratio > 0 else leg.step(u_in))
    params = {"dt_s": dt_s, "max_vpp": float(max_vpp), "anti_windup": bool(anti_windup),
              "ramp_vpp_per_s": ramp_vpp_per_s, "ramp_s": ramp_s,
              "antagonist_ratio": float(antagonist_ratio), "input_delay_s": float(input_delay_s),
              "input_delay_samples": n_delay, "y0_deg": float(y0_deg), "pi_form": pi_form,
              "reference_before_deg": reference_before_deg,
              "controller": {k: (np.asarray(v).tolist() if isinstance(v, (list, tuple, np.ndarray))
                                 else v) for k, v in controller.items()},
              "plant": "leg object" if leg is not None else type(plant).__name__}
    return ReplayResult(t_s=t_s, reference_deg=ref.copy(), angle_deg=angle, command_vpp=cmd,
                        controller_output_vpp=out, antagonist_vpp=antagonist_ratio * cmd,
                        saturated=sat, success=success, message=message, params=params)


@dataclass(frozen=True)
class PiCandidate:
    """One tuning-table row replayed against the plant, with its predicted metrics.

    ``band_entry_s`` (``settling_first_entry_s``: first entry into the settling band, i.e. the
    first passage of ``(1 - settling_band) * target`` for a response rising from rest), ``ppm_s``,
    ``overshoot_deg``, ``settling_s``, ``rise_time_s`` and ``steady_error_deg`` come from
    :func:`pipeline.analysis.metrics.response_metrics` on the replayed trajectory (None with the
    reason in ``reasons`` when not measurable); ``eligible`` says whether the row meets the bound.
    """

    pm_deg: float
    wc_tp: float
    kc: float
    tc: float
    kc_capped: bool
    band_entry_s: float | None
    ppm_s: float | None
    overshoot_deg: float | None
    settling_s: float | None
    rise_time_s: float | None
    steady_error_deg: float | None
    saturated_fraction: float
    eligible: bool
    reasons: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class PiRecommendation:
    """Result of :func:`recommend_pi`.

    Attributes
    ----------
    kc, tc : float or None
        Chosen setting (None when no row meets the criterion; see ``reason``).
    pm_deg, wc_tp : float or None
        Tuning-table coordinates of the chosen row.
    criterion : str
        The rule applied, with its bound.
    predicted : dict
        The chosen row's predicted ``band_entry_s``, ``ppm_s``, ``overshoot_deg``, ``settling_s``,
        ``rise_time_s``, ``steady_error_deg`` (empty when nothing is chosen).
    candidates : tuple of PiCandidate
        Every row, in table order.
    reason : str or None
        Why nothing was chosen.
    params : dict
    """

    kc: float | None
    tc: float | None
    pm_deg: float | None
    wc_tp: float | None
    criterion: str
    predicted: dict
    candidates: tuple[PiCandidate, ...]
    reason: str | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if (self.kc is None) != (self.tc is None) or ((self.kc is None) == (self.reason is None)):
            raise ValueError("PiRecommendation needs kc and tc together, or a reason for neither")

    def to_dict(self) -> dict:
        """The ``recommended`` object of analysis.json, plus every candidate."""
        return {"kc": self.kc, "tc": self.tc, "pm_deg": self.pm_deg, "wc_tp": self.wc_tp,
                "criterion": self.criterion, "predicted": dict(self.predicted),
                "reason": self.reason, "candidates": [c.to_dict() for c in self.candidates]}


def recommend_pi(plant, *, dt_s: float, target_deg: float, duration_s: float,
                 kp: float | None = None, tp: float | None = None, design=None,
                 max_vpp: float = DEFAULT_MAX_VPP, overshoot_max_deg: float = 2.0,
                 pre_stim_s: float = 1.0, metrics_kwargs: dict | None = None,
                 **replay_kwargs) -> PiRecommendation:
    """Replay every row of a PI tuning table against ``plant`` and pick one.

    Criterion: the fastest first passage of ``(1 - settling_band) * target`` (smallest
    ``band_entry_s``; a noise-free well-damped response approaches the target itself only
    asymptotically, so its ``ppm_s`` is undefined) among rows with ``overshoot_deg <=
    overshoot_max_deg`` (a row that never reaches the target has no overshoot); ties go to the
    smaller overshoot, then the smaller Kc.  The replay starts at rest with a step setpoint ``target_deg`` at t = 0 (the
    stimulation onset) held for ``duration_s``; ``pre_stim_s`` of the rest angle is prepended so
    the metrics' baseline window sees the leg at rest, as in a recorded trial.

    Parameters
    ----------
    plant
        As for :func:`replay`.
    dt_s : float
        Log period, s.
    target_deg : float
        Setpoint, degrees above rest, > 0.
    duration_s : float
        Stimulation time, s.
    kp, tp : float, optional
        First-order plant (deg/Vpp, s) for ``design_pi(kp, tp)`` when ``design`` is None.
    design : PiDesign, optional
        Table to replay (default: ``design_pi(kp, tp)`` with its defaults).
    max_vpp : float, default :data:`pipeline.constants.DEFAULT_MAX_VPP` (242 Vpp)
    overshoot_max_deg : float, default 2.0
        Overshoot bound of the criterion, degrees.
    pre_stim_s : float, default 1.0
        Rest before onset given to the metrics, s.
    metrics_kwargs : dict, optional
        Extra keywords for ``response_metrics`` (thresholds; ``settling_band``, default 0.05, also
        sets the passage level of the criterion).
    **replay_kwargs
        ``anti_windup``, ``ramp_vpp_per_s``, ``ramp_s``, ``antagonist_ratio``, ``input_delay_s``,
        ``y0_deg``, ``pi_form`` for :func:`replay`.

    Returns
    -------
    PiRecommendation
    """
    from pipeline.analysis.metrics import response_metrics
    from pipeline.design.pi import design_pi

    if design is None:
        if kp is None or tp is None:
            raise ValueError("recommend_pi needs design= or both kp= and tp=")
        design = design_pi(kp, tp)
    if not (np.isfinite(target_deg) and target_deg > 0):
        raise ValueError(f"target_deg must be > 0 degrees, got {target_deg!r}")
    if not (np.isfinite(duration_s) and duration_s > dt_s):
        raise ValueError(f"duration_s must exceed dt_s = {dt_s} s, got {duration_s!r}")
    if not (np.isfinite(overshoot_max_deg) and overshoot_max_deg >= 0):
        raise ValueError(f"overshoot_max_deg must be >= 0 degrees, got {overshoot_max_deg!r}")
    n = int(round(duration_s / dt_s))
    n_pre = max(int(round(pre_stim_s / dt_s)), 3)
    y0 = float(replay_kwargs.get("y0_deg", 0.0))
    t_pre = -dt_s * np.arange(n_pre, 0, -1)
    metrics_kwargs = dict(metrics_kwargs or {})
    band = float(metrics_kwargs.get("settling_band", 0.05))
    criterion = (f"fastest first passage of {100 * (1 - band):g} % of the target (min "
                 f"band_entry_s) among rows with overshoot_deg <= {overshoot_max_deg:g} deg "
                 "(no overshoot if the target is never reached); ties: smaller overshoot, then "
                 "smaller Kc")
    names = ("band_entry_s", "ppm_s", "overshoot_deg", "settling_s", "rise_time_s",
             "steady_error_deg")
    candidates = []
    for row in design.rows:
        res = replay(plant, {"type": "pi", "kc": row.kc, "tc": row.tc},
                     np.full(n, y0 + float(target_deg)), dt_s=dt_s, max_vpp=max_vpp,
                     **replay_kwargs)
        reasons = {}
        if res.success:
            angle = np.concatenate([np.full(n_pre, y0), res.angle_deg])
            # a replay is noise-free: the metrics use the angle itself as the smoothed angle
            m = response_metrics(np.concatenate([t_pre, res.t_s]), angle,
                                 np.concatenate([np.zeros(n_pre), res.command_vpp]),
                                 target_deg, 0.0, n * dt_s,
                                 **{"smoothed_deg": angle, **metrics_kwargs})
            values = {k: getattr(m, "settling_first_entry_s" if k == "band_entry_s" else k)
                      for k in names}
            reasons.update(m.reasons)
        else:
            values = dict.fromkeys(names)
            reasons["replay"] = res.message
        overshoot = 0.0 if values["ppm_s"] is None else values["overshoot_deg"]
        eligible = (values["band_entry_s"] is not None and overshoot is not None
                    and overshoot <= overshoot_max_deg)
        candidates.append(PiCandidate(pm_deg=row.pm_deg, wc_tp=row.wc_tp, kc=row.kc, tc=row.tc,
                                      kc_capped=row.kc_capped, saturated_fraction=float(
                                          np.mean(res.saturated)), eligible=eligible,
                                      reasons=reasons, **values))
    params = {"dt_s": dt_s, "target_deg": float(target_deg), "duration_s": float(duration_s),
              "max_vpp": float(max_vpp), "overshoot_max_deg": float(overshoot_max_deg),
              "pre_stim_s": n_pre * dt_s, "metrics_kwargs": metrics_kwargs,
              "replay": dict(replay_kwargs), "design": dict(design.params)}
    pool = [c for c in candidates if c.eligible]
    if not pool:
        return PiRecommendation(kc=None, tc=None, pm_deg=None, wc_tp=None, criterion=criterion,
                                predicted={}, candidates=tuple(candidates), params=params,
                                reason=f"no row reaches {target_deg:g} deg with overshoot <= "
                                       f"{overshoot_max_deg:g} deg within {duration_s:g} s")
    best = min(pool, key=lambda c: (c.band_entry_s, c.overshoot_deg or 0.0, c.kc))
    predicted = {k: getattr(best, k) for k in names}
    return PiRecommendation(kc=best.kc, tc=best.tc, pm_deg=best.pm_deg, wc_tp=best.wc_tp,
                            criterion=criterion, predicted=predicted,
                            candidates=tuple(candidates), params=params)


class _CallableModule(types.ModuleType):
    """``pipeline.replay`` is both this module (DESIGN.md section 2) and the function (section 7):
    importing the submodule makes the package attribute the module, so ``from pipeline import
    replay`` would return the module once anything imported ``pipeline.replay``. Calling the module
    runs :func:`replay`, so both readings of the contract work."""

    def __call__(self, *args, **kwargs):
        return replay(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule

"""Discrete closed-loop replay of a controller against a plant, with the stimulator's constraints.

Timing at sample k (period ``dt_s``, the trial's log period): the angle ``y[k]`` is measured, the
controller computes its output ``v[k]`` from ``r[k], y[k]`` and its memory, the stimulator applies
``u[k] = clip(v[k], lo, ceiling[k]) * ramp_gain[k]`` during ``[t_k, t_k+1)``, and the plant receives
``u[k - n_delay]`` (zero before the start).  So a discrete plant must be strictly proper.

The laws are the classes of :mod:`pipeline.controllers` (PI in three forms, RST, LQR), each run as
a batch recursion; the loop starts at rest: past outputs 0, past angles the first angle, past
setpoints ``reference_before_deg``.  :func:`replay_batch` runs a whole batch (every candidate on
every plant draw) in one loop over time, vectorised over the batch: the clip, the ramp and the
anti-windup are elementwise, so each element is the loop :func:`replay` runs alone (equal to
1e-9, tests/design/test_replay_batch.py).

Without anti-windup (the source has none) the recursion remembers its own unclipped output ``v``,
so it winds up while the output is saturated; with ``anti_windup=True`` it remembers the clipped
output instead (Landau & Zito's anti-windup for RST; for the incremental PI this is clamping).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.constants import DEFAULT_MAX_VPP
from pipeline.controllers import Controller, controller_from_spec, pi_polynomials

__all__ = ["ReplayResult", "BatchReplayResult", "PlantBatch", "replay", "replay_batch",
           "pi_polynomials", "controller_on_record", "start_ramp_s", "is_lti"]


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
        What the stimulator puts out (after clipping and ramp), in ``command_unit`` (Vpp for the
        amplitude laws; the LQR's pulse width in us).
    controller_output_vpp : ndarray of shape (n_samples,)
        Controller output before the stimulator's limits, ``command_unit``.
    antagonist_vpp : ndarray of shape (n_samples,)
        Antagonist amplitude, ``antagonist_ratio * command_vpp``, Vpp.
    saturated : ndarray of bool, shape (n_samples,)
        True where the controller output was outside the law's limits.
    success : bool
        False if the loop diverged (non-finite angle); the arrays are then NaN from there on.
    message : str
    params : dict
        Every keyword used, the delay in samples and the controller.
    command_unit : str
        ``"Vpp"`` or ``"us"`` (:attr:`pipeline.controllers.Controller.unit`).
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
    command_unit: str = "Vpp"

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


@dataclass(frozen=True)
class BatchReplayResult:
    """Trajectories of :func:`replay_batch`, batch axes first, time last.

    Attributes
    ----------
    t_s, reference_deg : ndarray of shape (n_samples,)
    angle_deg, command, controller_output : ndarray of shape (*batch, n_samples)
        As in :class:`ReplayResult` (``command`` in ``command_unit``); NaN after a divergence.
    saturated : ndarray of bool, shape (*batch, n_samples)
    success : ndarray of bool, shape batch
    diverged_s : ndarray of shape batch
        Time of the first non-finite angle, s (NaN where the loop stayed finite).
    command_unit : str
    params : dict
    """

    t_s: np.ndarray
    reference_deg: np.ndarray
    angle_deg: np.ndarray
    command: np.ndarray
    controller_output: np.ndarray
    saturated: np.ndarray
    success: np.ndarray
    diverged_s: np.ndarray
    command_unit: str = "Vpp"
    params: dict = field(default_factory=dict)


def is_lti(plant) -> bool:
    """Return True for a python-control LTI plant, which :func:`replay_batch` takes.

    A stepping plant of :mod:`pipeline.identify.plant`, whose nonlinearity or drift runs step by
    step, is replayed by :func:`replay` row by row.
    """
    import control as ct  # python-control only when an LTI plant is given

    return isinstance(plant, ct.LTI)


def _check_discrete(plant, dt_s: float):
    import control as ct

    if not plant.issiso():
        raise ValueError("plant must be SISO (one input: agonist amplitude, one output: angle)")
    if plant.isctime() or plant.dt is True or not math.isclose(plant.dt, dt_s, rel_tol=1e-9):
        raise ValueError(f"plant must be discrete with dt == dt_s = {dt_s} s, got dt = "
                         f"{plant.dt!r} (discretise with control.c2d or pipeline.identify)")
    if isinstance(plant, ct.StateSpace):
        if np.any(np.asarray(plant.D) != 0):
            raise ValueError("plant must be strictly proper (D = 0): the angle measured at a "
                             "sample cannot depend on the command computed from it")
        return "ss"
    num = np.atleast_1d(np.squeeze(np.asarray(plant.num[0][0], float)))
    den = np.atleast_1d(np.squeeze(np.asarray(plant.den[0][0], float)))
    if num.size >= den.size and np.any(num[: num.size - den.size + 1] != 0):
        raise ValueError("plant must be strictly proper (D = 0): the angle measured at a "
                         "sample cannot depend on the command computed from it")
    return "tf"


class PlantBatch:
    """Discrete SISO LTI plants of one period, simulated side by side.

    Transfer functions run as difference equations ``y[k] = -sum a_i y[k-i] + sum b_i w[k-i]``
    over the lags where some plant of the batch has a non-zero coefficient (so a long delay costs
    nothing and delays of any length share the batch); state spaces run as ``x[k+1] = A x[k] +
    B w[k]``, ``y = C x`` (what an LQR's state feedback needs). All plants of one batch are of
    one kind.

    Parameters
    ----------
    plants : sequence of control.TransferFunction or control.StateSpace
        Strictly proper, ``dt == dt_s``.
    dt_s : float
    """

    def __init__(self, plants, dt_s: float):
        plants = list(plants)
        if not plants:
            raise ValueError("PlantBatch needs at least one plant")
        kinds = {_check_discrete(p, dt_s) for p in plants}
        if len(kinds) != 1:
            raise ValueError("a PlantBatch holds transfer functions or state spaces, not both")
        self.kind = kinds.pop()
        self.size = len(plants)
        self.shape = (self.size,)
        if self.kind == "ss":
            nx = {p.nstates for p in plants}
            if len(nx) != 1:
                raise ValueError(f"state-space plants of one batch need one state count, got {nx}")
            self.n_states = nx.pop()
            self.a = np.stack([np.asarray(p.A, float) for p in plants])
            self.b = np.stack([np.asarray(p.B, float)[:, 0] for p in plants])
            self.c = np.stack([np.asarray(p.C, float)[0] for p in plants])
            return
        self.n_states = None
        coeffs = []
        for p in plants:
            den = np.atleast_1d(np.squeeze(np.asarray(p.den[0][0], float)))
            num = np.atleast_1d(np.squeeze(np.asarray(p.num[0][0], float)))
            num = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
            coeffs.append((den[1:] / den[0], num[1:]))
        order = max(a.size for a, _ in coeffs)
        # (order, size): row i multiplies the value i + 1 samples back
        self.a = np.stack([np.pad(a, (0, order - a.size)) for a, _ in coeffs], axis=-1)
        self.b = np.stack([np.pad(b, (0, order - b.size)) for _, b in coeffs], axis=-1)
        self.order = order

    def reset(self, shape) -> None:
        """Zero state; ``shape == ()`` runs one plant on Python floats."""
        one = tuple(shape) == ()
        if one and self.size != 1:
            raise ValueError("a batch of several plants needs a batch shape")
        if self.kind == "ss":
            self._a, self._b, self._c = ((m[0] for m in (self.a, self.b, self.c)) if one
                                         else (self.a, self.b, self.c))
            self.x = np.zeros(self.n_states if one else (*shape, self.n_states))
            return
        zero = 0.0 if one else np.zeros(shape)

        def terms(m):
            lags = np.flatnonzero(np.any(m != 0, axis=1))
            return [(int(i), float(m[i, 0]) if one else m[i]) for i in lags]
        self._a_terms, self._b_terms = terms(self.a), terms(self.b)
        self.y_hist = deque([zero] * self.order, maxlen=max(self.order, 1))
        self.w_hist = deque([zero] * self.order, maxlen=max(self.order, 1))

    def output(self):
        """Angle at this sample (before the offset)."""
        if self.kind == "ss":
            return self.x @ self._c if self.x.ndim == 1 else np.einsum("...i,...i->...",
                                                                        self._c, self.x)
        y = 0.0
        for i, c in self._b_terms:
            y = y + c * self.w_hist[i]
        for i, c in self._a_terms:
            y = y - c * self.y_hist[i]
        return y

    def state(self):
        """Plant state (state spaces only; None for transfer functions)."""
        return self.x if self.kind == "ss" else None

    def advance(self, y, w) -> None:
        """Take input ``w`` for one period (``y`` is this sample's output, before the offset)."""
        if self.kind == "ss":
            ax = (self._a @ self.x if self.x.ndim == 1
                  else np.einsum("...ij,...j->...i", self._a, self.x))
            self.x = ax + self._b * np.asarray(w)[..., None] if self.x.ndim > 1 \
                else ax + self._b * w
            return
        self.y_hist.appendleft(y)
        self.w_hist.appendleft(w)


class _LegPlant:
    """A leg object (``reset()``, ``step(u) -> angle``) as a batch of one."""

    kind, size, shape = "leg", 1, (1,)

    def __init__(self, leg, antagonist_ratio: float, n: int):
        self.leg, self.ratio, self.n, self.k = leg, antagonist_ratio, n, 0

    def reset(self, shape) -> None:  # noqa: ARG002 (always one leg)
        self.leg.reset()
        self.y, self.k = 0.0, 0

    def output(self):
        return self.y

    def state(self):
        return None

    def advance(self, y, w) -> None:  # noqa: ARG002
        self.k += 1
        if self.k < self.n:
            self.y = float(self.leg.step(w, antagonist_vpp=self.ratio * w) if self.ratio > 0
                           else self.leg.step(w))


def _is_leg(plant) -> bool:
    return callable(getattr(plant, "reset", None)) and callable(getattr(plant, "step", None))


@dataclass(frozen=True)
class _Loop:
    """Checked loop settings shared by :func:`replay` and :func:`replay_batch`."""

    dt_s: float
    ref: np.ndarray
    max_vpp: float
    anti_windup: bool
    ramp_vpp_per_s: float | None
    ramp_s: float | None
    antagonist_ratio: float
    n_delay: int
    y0_deg: float
    r_before: float


def _loop(dt_s, reference_deg, max_vpp, anti_windup, ramp_vpp_per_s, ramp_s, antagonist_ratio,
          input_delay_s, y0_deg, reference_before_deg) -> _Loop:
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
    r_before = ref[0] if reference_before_deg is None else float(reference_before_deg)
    return _Loop(dt_s, ref, float(max_vpp), bool(anti_windup), ramp_vpp_per_s, ramp_s,
                 float(antagonist_ratio), n_delay, float(y0_deg), float(r_before))


def _simulate(plant, law: Controller, loop: _Loop, shape):
    """Run the loop over time: ``shape == ()`` on floats, else on arrays of ``shape``.

    Returns arrays of shape ``(*shape, n)`` and the ``alive``/``diverged_s`` arrays of ``shape``.
    """
    n = loop.ref.size
    one = shape == ()
    t_s = np.arange(n) * loop.dt_s
    lo, hi = law.limits(loop.max_vpp)
    ceiling = np.full(n, hi)
    if loop.ramp_vpp_per_s is not None:
        ceiling = np.minimum(ceiling, loop.ramp_vpp_per_s * t_s / law.output_scale)
    gain = np.ones(n) if loop.ramp_s is None else np.clip(t_s / loop.ramp_s, 0.0, 1.0)
    angle, out, cmd = (np.full((n, *shape), np.nan) for _ in range(3))
    sat = np.zeros((n, *shape), dtype=bool)
    alive = np.ones(shape, dtype=bool)
    diverged = np.full(shape, np.nan)
    plant.reset(shape)
    pipe = deque([0.0 if one else np.zeros(shape)] * loop.n_delay)
    clip = _clip_float if one else _clip_array
    y_raw = plant.output()
    state = law.start(shape, dt_s=loop.dt_s, r_before=loop.r_before,
                      y_before=y_raw + loop.y0_deg)
    ref_l, ceil_l, gain_l = loop.ref.tolist(), ceiling.tolist(), gain.tolist()
    with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported, not warned
        for k in range(n):
            if k:
                y_raw = plant.output()
            y = y_raw + loop.y0_deg
            if one:
                if not math.isfinite(y):
                    alive[()], diverged[()] = False, t_s[k]
                    break
            elif not np.all(np.isfinite(y)):
                bad = alive & ~np.isfinite(y)
                diverged[bad] = t_s[k]
                alive &= ~bad
                if not alive.any():
                    break
            v = law.step(state, ref_l[k], y, plant.state())
            top = ceil_l[k]
            clipped = clip(v, lo, top)
            applied = clipped * gain_l[k]
            angle[k], out[k], cmd[k] = y, v, applied
            sat[k] = (v < lo) | (v > top)
            law.remember(state, v, clipped, loop.anti_windup)
            if loop.n_delay:
                pipe.append(applied)
                applied = pipe.popleft()
            plant.advance(y_raw, applied)
    if not one and not alive.all():  # NaN from each element's divergence on, as alone
        dead = t_s >= diverged[..., None]
        for arr in (angle, out, cmd):
            np.moveaxis(arr, 0, -1)[dead] = np.nan
        np.moveaxis(sat, 0, -1)[dead] = False
    def move(a):
        return np.moveaxis(a, 0, -1)
    return t_s, move(angle), move(cmd), move(out), move(sat), alive, diverged


def _clip_float(v, lo, hi):
    return min(max(v, lo), hi)


def _clip_array(v, lo, hi):
    return np.minimum(np.maximum(v, lo), hi)


def replay_batch(plants, controller, reference_deg, *, dt_s: float, max_vpp: float = DEFAULT_MAX_VPP,
                 anti_windup: bool = False, ramp_vpp_per_s: float | None = None,
                 ramp_s: float | None = None, antagonist_ratio: float = 0.0,
                 input_delay_s: float = 0.0, y0_deg: float = 0.0, pi_form: str = "ip",
                 reference_before_deg: float | None = None) -> BatchReplayResult:
    """Replay a batch of controllers on a batch of plants in one loop over time.

    Parameters
    ----------
    plants : PlantBatch or sequence of control.TransferFunction / control.StateSpace
        ``P`` discrete strictly proper plants (the last batch axis).
    controller : Controller or dict
        One law whose parameters may be arrays broadcasting against ``(P,)``, e.g.
        ``pipeline.controllers.stack(candidates)`` of batch shape ``(C, 1)``: the result then has
        batch shape ``(C, P)`` (every candidate on every plant).
    reference_deg, dt_s, max_vpp, anti_windup, ramp_vpp_per_s, ramp_s, antagonist_ratio, \
input_delay_s, y0_deg, pi_form, reference_before_deg
        As for :func:`replay` (one setpoint sequence and one set of limits for the batch; linear
        plants take only the agonist, so ``antagonist_ratio`` is only recorded).

    Returns
    -------
    BatchReplayResult
    """
    loop = _loop(dt_s, reference_deg, max_vpp, anti_windup, ramp_vpp_per_s, ramp_s,
                 antagonist_ratio, input_delay_s, y0_deg, reference_before_deg)
    law = controller_from_spec(controller, pi_form=pi_form)
    batch = plants if isinstance(plants, PlantBatch) else PlantBatch(plants, loop.dt_s)
    _check_law_plant(law, batch)
    shape = np.broadcast_shapes(law.batch_shape, batch.shape)
    t_s, angle, cmd, out, sat, alive, diverged = _simulate(batch, law, loop, shape)
    return BatchReplayResult(t_s=t_s, reference_deg=loop.ref.copy(), angle_deg=angle,
                             command=cmd * law.output_scale,
                             controller_output=out * law.output_scale, saturated=sat,
                             success=alive, diverged_s=diverged, command_unit=law.unit,
                             params={**_params(loop, law), "plants": batch.size})


def _check_law_plant(law: Controller, plant) -> None:
    if not law.needs_state:
        return
    if getattr(plant, "kind", None) != "ss" or plant.n_states != law.n_states:
        raise ValueError(f"an LQR controller needs a control.StateSpace plant with "
                         f"{law.n_states} states (the states its gain refers to)")


def _params(loop: _Loop, law: Controller) -> dict:
    return {"dt_s": loop.dt_s, "max_vpp": loop.max_vpp, "anti_windup": loop.anti_windup,
            "ramp_vpp_per_s": loop.ramp_vpp_per_s, "ramp_s": loop.ramp_s,
            "antagonist_ratio": loop.antagonist_ratio,
            "input_delay_s": loop.n_delay * loop.dt_s, "input_delay_samples": loop.n_delay,
            "y0_deg": loop.y0_deg, "reference_before_deg": loop.r_before,
            "controller": law.to_spec(), "limits": list(law.limits(loop.max_vpp)),
            "command_unit": law.unit}


def replay(plant, controller, reference_deg, *, dt_s: float, max_vpp: float = DEFAULT_MAX_VPP,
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
    controller : dict or Controller
        ``{"type": "pi", "kc", "tc"[, "form"]}``, ``{"type": "rst", "r", "s", "t"}``,
        ``{"type": "lqr", "k", "n"[, "pulse_unit_s", "max_pulse_us"]}`` or any law registered in
        :mod:`pipeline.controllers`.
    reference_deg : array_like of shape (n_samples,)
        Setpoint at each sample, degrees (same frame as the angle).
    dt_s : float
        Sample period, s.
    max_vpp : float, default :data:`pipeline.constants.DEFAULT_MAX_VPP` (242 Vpp)
        Stimulator saturation (transformer limit), Vpp; amplitude laws only (an LQR clips its
        pulse width to its own ``max_pulse_us``).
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
        Discrete PI structure for a ``"pi"`` spec without its own ``"form"``
        (:class:`pipeline.controllers.PiController`).
    reference_before_deg : float, optional
        Setpoint the controller remembers from before the first sample.  None (default) means
        ``reference_deg[0]``: the target is set before stimulation starts, as in the source's GUI
        and the simulator; 0.0 makes the setpoint a step at sample 0 (python-control's
        zero-initial-condition convention).  Past angles are the first angle, past outputs 0.

    Returns
    -------
    ReplayResult
    """
    loop = _loop(dt_s, reference_deg, max_vpp, anti_windup, ramp_vpp_per_s, ramp_s,
                 antagonist_ratio, input_delay_s, y0_deg, reference_before_deg)
    law = controller_from_spec(controller, pi_form=pi_form)
    if law.batch_shape not in ((), (1,)):
        raise ValueError(f"replay runs one controller; got a batch of shape {law.batch_shape} "
                         "(use replay_batch)")
    if is_lti(plant):
        stepper = PlantBatch([plant], loop.dt_s)
    elif _is_leg(plant):
        if loop.y0_deg != 0.0:
            raise ValueError("y0_deg must be 0 for a leg object (its reset() sets the start)")
        stepper = _LegPlant(plant, loop.antagonist_ratio, loop.ref.size)
    else:
        raise TypeError(f"plant must be a discrete control.TransferFunction/StateSpace or an "
                        f"object with reset() and step(u_vpp); got {type(plant).__name__}")
    _check_law_plant(law, stepper)
    t_s, angle, cmd, out, sat, alive, diverged = _simulate(stepper, law, loop, ())
    success = bool(alive)
    message = "ok" if success else f"the angle diverged (non-finite) at t = {float(diverged):.6g} s"
    cmd = cmd * law.output_scale
    # the form the law ran (the spec's own "form" wins over the pi_form default)
    params = {**_params(loop, law), "pi_form": getattr(law, "form", None),
              "pi_form_default": pi_form, "reference_before_given": reference_before_deg,
              "plant": "leg object" if stepper.kind == "leg" else type(plant).__name__}
    return ReplayResult(t_s=t_s, reference_deg=loop.ref.copy(), angle_deg=angle,
                        command_vpp=cmd, controller_output_vpp=out * law.output_scale,
                        antagonist_vpp=loop.antagonist_ratio * cmd, saturated=sat,
                        success=success, message=message, params=params,
                        command_unit=law.unit)


class _RecordedAngle:
    """A "leg" that ignores its input and returns a recorded angle, one sample per period."""

    def __init__(self, angle_deg: np.ndarray):
        self.angle, self.k = angle_deg, 0

    def reset(self) -> None:
        self.k = 0

    def step(self, u_vpp, antagonist_vpp=0.0) -> float:  # noqa: ARG002 (open loop)
        self.k += 1
        return float(self.angle[self.k])


def controller_on_record(controller, angle_deg, reference_deg, *, dt_s: float,
                         max_vpp: float = DEFAULT_MAX_VPP, anti_windup: bool = False,
                         pi_form: str = "ip",
                         reference_before_deg: float | None = None) -> ReplayResult:
    """Feed a recorded angle to ``controller`` open loop: what the law commands, row by row.

    The loop of :func:`replay` with the plant replaced by the record, so the law, its memory
    at the start (past angle the first angle, past output 0, past setpoint
    ``reference_before_deg``) and the clip are the replay's own. On a log written by the
    controller it names, the output reproduces the logged command to the log's rounding (after
    the start ramp, :func:`start_ramp_s`): the check that a replay runs the law that ran.

    Parameters
    ----------
    controller : dict or Controller
        As for :func:`replay`.
    angle_deg : array_like of shape (n_samples,)
        The angle the controller read at each row from its first one, degrees; taken relative
        to the first row (the source's controller sees the angle relative to the start).
    reference_deg, dt_s, max_vpp, anti_windup, pi_form, reference_before_deg
        As for :func:`replay`.

    Returns
    -------
    ReplayResult
        ``controller_output_vpp`` the law's unclipped output, ``command_vpp`` clipped (no ramp),
        ``angle_deg`` the record relative to its first row.
    """
    y = np.asarray(angle_deg, float)
    ref = np.asarray(reference_deg, float)
    if y.ndim != 1 or y.shape != ref.shape or not np.all(np.isfinite(y)):
        raise ValueError(f"angle_deg must be a finite 1-D array shaped like reference_deg "
                         f"{ref.shape}, got {y.shape}")
    return replay(_RecordedAngle(y - y[0]), controller, ref, dt_s=dt_s, max_vpp=max_vpp,
                  anti_windup=anti_windup, pi_form=pi_form,
                  reference_before_deg=reference_before_deg)


def start_ramp_s(command_vpp, law_vpp, dt_s: float, *, min_vpp: float = 5.0,
                 window_s: float = 5.0, rtol: float = 0.01) -> float | None:
    """Duration of the stimulator's start ramp read from a log, s (None: no ramp seen).

    The pulse generator's DAC gain rises as ``min(1, t/ramp_s)`` from the first stimulation
    row (``pipeline.simulate.stimulator.output_vpp``), so on a row of the ramp the logged
    command over the law's clipped output is ``t/ramp_s``. Each row within ``window_s`` of the
    start whose law output exceeds ``min_vpp`` (the log's rounding is then below 0.1 %) and
    whose ratio is below ``1 - rtol`` gives ``t/ratio``; the estimate is their median.

    Parameters
    ----------
    command_vpp : array_like of shape (n,)
        The logged command from the first stimulation row, Vpp.
    law_vpp : array_like of shape (n,)
        The law's clipped output on the same rows (:func:`controller_on_record`'s
        ``command_vpp``), Vpp.
    dt_s : float
        Row period, s (row k is at ``k dt_s`` from the start).
    min_vpp, window_s, rtol : float
        As above.

    Returns
    -------
    float or None
    """
    cmd = np.asarray(command_vpp, float)
    law = np.asarray(law_vpp, float)
    t = dt_s * np.arange(cmd.size)
    ok = (t > 0) & (t <= window_s) & (law > min_vpp) & np.isfinite(cmd)
    ratio = np.where(ok, cmd / np.where(ok, law, 1.0), np.nan)
    ramp = ok & (ratio > 0) & (ratio < 1.0 - rtol)
    if not ramp.any():
        return None
    return float(np.median(t[ramp] / ratio[ramp]))

"""Controller laws: one class per law, a registry keyed by the manifest's ``type``.

Every law is a :class:`Controller` with

* ``from_spec(spec)``: the class from a manifest/analysis dict (``{"type": "pi", "kc", "tc"}``),
  checked once, with a one-line error naming the key;
* ``to_spec()``: the dict back (JSON-ready);
* ``describe()``: one line for reports and the CLI;
* ``gains()``: the ``kc``/``tc`` a table shows (empty for laws that have none);
* a **batch** recursion ``start`` / ``step`` / ``remember`` over arrays of any shape: the
  parameters of one controller object may themselves be arrays (e.g. ``kc`` of shape
  ``(n_candidates, 1)``) that broadcast against a batch of plants (``(1, n_draws)``), so
  :func:`pipeline.replay.replay_batch` simulates every candidate on every plant in one loop over
  time.

The replay's timing: at sample k the law computes its unclipped output ``v[k] = step(state, r[k],
y[k], x[k])``; the stimulator clips it to ``limits`` and the replay calls ``remember(state, v,
clipped, anti_windup)`` so the law's memory holds its own output (no anti-windup, the source) or the
clipped one (anti-windup, Landau & Zito's form for RST; clamping for the incremental PI).

Adding a law: a subclass with ``type`` set, registered with :func:`register`; nothing else in the
pipeline branches on the type (tests/design/test_controllers.py adds a fake one).
"""

from __future__ import annotations

import operator
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = ["Controller", "PiController", "RstController", "LqrController", "CONTROLLERS",
           "register", "controller_from_spec", "table_gains", "stack", "pi_polynomials", "PI_FORMS",
           "LQR_MAX_PULSE_US"]

PI_FORMS = ("ip", "error", "isa")

#: Hypothetical pulse-width ceiling of an LQR replay, us (the LQR sources give none;
#: reference/notes/knee-ferrarin-pedotti-lqr.md uses 0-500 us as its illustrative limit).
LQR_MAX_PULSE_US = 500.0

CONTROLLERS: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make ``cls`` the law of ``spec["type"] == cls.type``."""
    if not isinstance(getattr(cls, "type", None), str):
        raise TypeError(f"{cls.__name__} needs a class attribute 'type' (str)")
    CONTROLLERS[cls.type] = cls
    return cls


def controller_from_spec(spec, *, pi_form: str | None = None) -> Controller:
    """Return the registered law for a controller dict (a :class:`Controller` as is).

    Parameters
    ----------
    spec : dict or Controller
        ``{"type": ..., ...}`` as in a session manifest or ``analysis.json``.
    pi_form : str, optional
        Default discrete form for a PI spec without its own ``"form"`` (the ``replay.pi_form``
        parameter).

    Raises
    ------
    ValueError
        Not a dict with a registered ``type``, or a missing or bad key (named).
    """
    if isinstance(spec, Controller):
        return spec
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"controller must be a dict with a 'type' key, got {spec!r}")
    cls = CONTROLLERS.get(spec["type"])
    if cls is None:
        raise ValueError(f"controller type must be one of {sorted(CONTROLLERS)}, got "
                         f"{spec['type']!r}")
    if pi_form is not None and cls is PiController and "form" not in spec:
        spec = {**spec, "form": pi_form}
    return cls.from_spec(spec)


def table_gains(spec) -> tuple[dict, str | None]:
    """Return the ``kc``/``tc`` a table shows for a trial's controller, or why they are empty.

    Parameters
    ----------
    spec : dict or None
        The trial's controller (None: open loop).

    Returns
    -------
    gains : dict
        ``{"kc", "tc"}`` (None where the law has no such setting).
    reason : str or None
        Why both are empty (open loop, or a law without Kc/Tc); None when the law has them.
    """
    if not spec:
        return {"kc": None, "tc": None}, "open loop: no controller"
    gains = controller_from_spec(spec).gains()
    if not gains:
        return {"kc": None, "tc": None}, f"{spec['type']} controller has no Kc/Tc"
    return {"kc": gains.get("kc"), "tc": gains.get("tc")}, None


def stack(controllers) -> Controller:
    """One batch controller from several of one type: parameters gain a leading axis.

    The result's batch shape is ``(len(controllers), 1)`` so it broadcasts against plants laid
    out along the second axis (candidates x plants).
    """
    items = list(controllers)
    if not items:
        raise ValueError("stack needs at least one controller")
    kinds = {type(c) for c in items}
    if len(kinds) != 1:
        raise ValueError(f"stack needs controllers of one type, got {sorted(k.type for k in kinds)}")
    return kinds.pop()._stack(items)


def _missing(spec: dict, keys, law: str) -> None:
    missing = [k for k in keys if k not in spec]
    if missing:
        raise ValueError(f"{law} controller needs keys {', '.join(keys)}; missing {missing}")


class Controller:
    """Base class of a controller law (see the module docstring for the protocol)."""

    type: ClassVar[str]
    #: Unit of the law's output (the stimulator's manipulated variable).
    unit: ClassVar[str] = "Vpp"
    #: True when the law feeds back the plant state (the replay needs a StateSpace plant).
    needs_state: ClassVar[bool] = False

    @classmethod
    def from_spec(cls, spec: dict) -> Controller:
        """Build from a dict (subclasses check their keys)."""
        raise NotImplementedError

    @classmethod
    def _stack(cls, items: list) -> Controller:
        raise NotImplementedError(f"{cls.__name__} cannot be stacked")

    def to_spec(self) -> dict:
        """JSON-ready dict with ``type`` (``from_spec(to_spec())`` is the same law)."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line naming the law and its settings."""
        raise NotImplementedError

    def gains(self) -> dict:
        """``{"kc", "tc"}`` for laws a tuning table describes; empty otherwise."""
        return {}

    #: Factor from the law's output (the plant's input unit) to :attr:`unit`.
    output_scale: float = 1.0

    def limits(self, max_vpp: float) -> tuple[float, float]:
        """Output range the stimulator enforces, in the plant's input unit."""
        return 0.0, float(max_vpp)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Shape the parameters broadcast to (``()`` for one controller)."""
        return ()

    def start(self, shape, *, dt_s: float, r_before, y_before):
        """Memory of a loop at rest; ``shape`` is the batch shape (``()``: one loop on floats)."""
        raise NotImplementedError

    def step(self, state, r, y, x=None):
        """Unclipped output at this sample from setpoint ``r``, angle ``y`` (and plant state)."""
        raise NotImplementedError

    def remember(self, state, v, clipped, anti_windup: bool) -> None:
        """Update the memory after the stimulator clipped ``v`` to ``clipped``."""


def pi_polynomials(kc, tc, *, dt_s: float, form: str = "ip"):
    """Return the discrete PI law as RST polynomials ``(r, s, t)``, ascending powers of q^-1.

    Tustin, ``s = (2/Ts)(1 - q^-1)/(1 + q^-1)``, ``S = 1 - q^-1`` in every form:

    * ``"ip"``:    ``T = Kc Ts/2 (1 + q^-1)``, ``R = Kc (Tc + Ts/2) - Kc (Tc - Ts/2) q^-1``
    * ``"error"``: ``T = R = Kc (Tc + Ts/2) - Kc (Tc - Ts/2) q^-1``
    * ``"isa"``:   ``T = R = Kc (1 + Ts/(2 Tc)) - Kc (1 - Ts/(2 Tc)) q^-1``

    Parameters
    ----------
    kc : float or ndarray
        Integral gain, Vpp/(deg s) (``"isa"``: proportional gain, Vpp/deg).
    tc : float or ndarray
        Zero time constant (``"isa"``: integral time), s, > 0.
    dt_s : float
        Control period, s.
    form : {"ip", "error", "isa"}

    Returns
    -------
    r, s, t : ndarray
        Shape ``(2, *broadcast(kc, tc).shape)``.
    """
    if form not in PI_FORMS:
        raise ValueError(f"pi_form must be one of {PI_FORMS}, got {form!r}")
    kc, tc = np.broadcast_arrays(np.asarray(kc, float), np.asarray(tc, float))
    for name, v in (("kc", kc), ("tc", tc), ("dt_s", np.asarray(dt_s, float))):
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise ValueError(f"PI {name} must be a finite number > 0, got {v.tolist()!r}")
    h = dt_s / 2.0
    s = np.stack([np.ones_like(kc), -np.ones_like(kc)])
    if form == "isa":
        r = np.stack([kc * (1.0 + h / tc), -kc * (1.0 - h / tc)])
        return r, s, r.copy()
    r = np.stack([kc * (tc + h), -kc * (tc - h)])
    t = np.stack([kc * h, kc * h]) if form == "ip" else r.copy()
    return r, s, t


def per_lag(p: np.ndarray, shape) -> list:
    """Coefficients ``p`` of shape ``(order + 1, *param_shape)`` as one entry per lag.

    ``shape == ()`` (one loop) gives Python floats, so a single replay runs on floats at the
    speed of a plain loop; otherwise arrays that broadcast to ``shape``. The recursions below
    use only ``+``, ``-``, ``*`` and ``/``, so the same code serves both.
    """
    if tuple(shape) == ():
        flat = np.asarray(p, float).reshape(p.shape[0], -1)
        if flat.shape[1] != 1:
            raise ValueError(f"one loop needs one controller, got parameters of shape {p.shape}")
        return flat[:, 0].tolist()
    return [np.asarray(c, float) for c in p]


def _dot(coeffs, values):
    return sum(map(operator.mul, coeffs, values))


class _RstState:
    def __init__(self, r, s, t, shape, r_before, y_before):
        self.r, self.t = per_lag(r, shape), per_lag(t, shape)
        s = per_lag(s, shape)
        self.s0, self.s_tail = s[0], s[1:]
        self.r_mem = deque([r_before] * len(self.t), maxlen=len(self.t))   # r[k], r[k-1], ...
        self.y_mem = deque([y_before] * len(self.r), maxlen=len(self.r))   # y[k], y[k-1], ...
        self.v_mem = deque([0.0] * len(self.s_tail), maxlen=max(len(self.s_tail), 1))


class _RstLaw(Controller):
    """The RST recursion ``S(q^-1) v = T(q^-1) r - R(q^-1) y`` every amplitude law runs."""

    def polynomials(self, dt_s: float):
        """``(r, s, t)`` at this period, shape ``(order + 1, *batch_shape)``."""
        raise NotImplementedError

    def start(self, shape, *, dt_s: float, r_before, y_before):
        return _RstState(*self.polynomials(dt_s), shape, r_before, y_before)

    def step(self, state, r, y, x=None):  # noqa: ARG002 (an output-feedback law ignores x)
        state.r_mem.appendleft(r)
        state.y_mem.appendleft(y)
        v = _dot(state.t, state.r_mem) - _dot(state.r, state.y_mem)
        if state.s_tail:
            v = v - _dot(state.s_tail, state.v_mem)
        return v / state.s0

    def remember(self, state, v, clipped, anti_windup: bool) -> None:
        if state.s_tail:
            state.v_mem.appendleft(clipped if anti_windup else v)


@register
class PiController(_RstLaw):
    """The source's PI ``C(s) = Kc (Tc s + 1)/s``, Tustin, in one of three discrete forms.

    ``form="ip"`` (default) is the printed law, the setpoint entering only through the
    integrator (set-point weight b = 0); ``"error"`` applies C to ``e = r - y`` (b = 1);
    ``"isa"`` reads (Kc, Tc) as ``Kc (1 + 1/(Tc s))`` (DOMAIN.md section 5); None (a manifest
    that does not say) runs the printed I-P law. With a setpoint held
    constant since before the start, ``"ip"`` and ``"error"`` give the same output: they differ by
    ``Kc Tc (r[k] - r[k-1])`` only.

    Parameters
    ----------
    kc : float or ndarray
        Integral gain, Vpp/(deg s) (``"isa"``: proportional gain, Vpp/deg), > 0.
    tc : float or ndarray
        Zero time constant (``"isa"``: integral time), s, > 0.
    form : {"ip", "error", "isa"} or None, default None
    """

    type = "pi"

    def __init__(self, kc, tc, form: str | None = None):
        if form is not None and form not in PI_FORMS:
            raise ValueError(f"pi_form must be one of {PI_FORMS}, got {form!r}")
        self.kc, self.tc = np.broadcast_arrays(np.asarray(kc, float), np.asarray(tc, float))
        for name, v in (("kc", self.kc), ("tc", self.tc)):
            if not (np.all(np.isfinite(v)) and np.all(v > 0)):
                raise ValueError(f"PI {name} must be a finite number > 0, got {v.tolist()!r}")
        #: The form as given (None: not stated, the printed I-P law applies).
        self.form_given = form
        self.form = form or "ip"

    @classmethod
    def from_spec(cls, spec: dict) -> PiController:
        """From ``{"type": "pi", "kc", "tc"[, "form"]}``."""
        _missing(spec, ("kc", "tc"), "PI")
        return cls(float(spec["kc"]), float(spec["tc"]), spec.get("form"))

    @classmethod
    def _stack(cls, items: list) -> PiController:
        forms = {c.form_given for c in items}
        if len(forms) != 1:
            raise ValueError(f"stacked PI controllers must share one form, got {sorted(forms)}")
        return cls(np.array([c.kc for c in items])[:, None], np.array([c.tc for c in items])[:, None],
                   forms.pop())

    @property
    def batch_shape(self):
        """Shape of the parameters."""
        return self.kc.shape

    def to_spec(self) -> dict:
        """Return the controller dict (see :meth:`Controller.to_spec`)."""
        spec = {"type": "pi", "kc": self.kc.tolist(), "tc": self.tc.tolist()}
        return spec if self.form_given is None else {**spec, "form": self.form_given}

    def describe(self) -> str:
        """Return one line naming the law and its settings."""
        law = "Kc (1 + 1/(Tc s))" if self.form == "isa" else "Kc (Tc s + 1)/s"
        where = {"ip": "I-P, setpoint through the integrator", "error": "on the error",
                 "isa": "ISA"}[self.form]
        return f"PI {law} ({where}), Kc = {_fmt(self.kc)}, Tc = {_fmt(self.tc)} s"

    def gains(self) -> dict:
        """Return ``{"kc", "tc"}``."""
        return {"kc": self.kc.tolist(), "tc": self.tc.tolist()}

    def polynomials(self, dt_s: float):
        """Return ``(r, s, t)`` at period ``dt_s``."""
        return pi_polynomials(self.kc, self.tc, dt_s=dt_s, form=self.form)


def _fmt(v: np.ndarray) -> str:
    return f"{float(v):.4g}" if v.ndim == 0 else f"{v.size} values"


def _poly(spec: dict, key: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(spec[key], dtype=float))
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError(f"RST {key} must be a non-empty finite 1-D sequence")
    return arr


@register
class RstController(_RstLaw):
    """RST law ``S v = T r - R y``, polynomials in ascending powers of q^-1 (Landau & Zito).

    Parameters
    ----------
    r, s, t : array_like
        Shape ``(order + 1,)`` or ``(order + 1, *batch_shape)``; ``s[0]`` non-zero.
    """

    type = "rst"

    def __init__(self, r, s, t):
        self.r, self.s, self.t = (np.asarray(p, float) for p in (r, s, t))
        if np.any(self.s[0] == 0):
            raise ValueError("RST s[0] must be non-zero (the law divides by it)")

    @classmethod
    def from_spec(cls, spec: dict) -> RstController:
        """From ``{"type": "rst", "r", "s", "t"}`` (lists, ascending powers of q^-1)."""
        _missing(spec, ("r", "s", "t"), "RST")
        return cls(*(_poly(spec, k) for k in "rst"))

    @classmethod
    def _stack(cls, items: list) -> RstController:
        def pad(name):
            n = max(getattr(c, name).shape[0] for c in items)
            return np.stack([np.pad(getattr(c, name), (0, n - getattr(c, name).shape[0]))
                             for c in items], axis=1)[:, :, None]
        return cls(pad("r"), pad("s"), pad("t"))

    @property
    def batch_shape(self):
        """Shape of the parameters."""
        return self.r.shape[1:]

    def to_spec(self) -> dict:
        """Return the controller dict (see :meth:`Controller.to_spec`)."""
        return {"type": "rst", "r": self.r.tolist(), "s": self.s.tolist(), "t": self.t.tolist()}

    def describe(self) -> str:
        """Return one line naming the law and its settings."""
        return (f"RST (S u = T r - R y), deg R = {self.r.shape[0] - 1}, "
                f"deg S = {self.s.shape[0] - 1}, deg T = {self.t.shape[0] - 1}")

    def polynomials(self, dt_s: float):  # noqa: ARG002 (designed at the log period already)
        """Return ``(r, s, t)`` as given (designed at the log period already)."""
        return self.r, self.s, self.t


@dataclass
class _LqrState:
    k: np.ndarray
    n: np.ndarray


@register
class LqrController(Controller):
    """State feedback ``P = n r - k x`` on a StateSpace plant whose input is a pulse width.

    The output is a pulse width (the Ferrarin & Pedotti shank model's input), not a voltage: it
    is clipped to ``[0, max_pulse_us]`` in microseconds, converted to the plant's input unit
    ``pulse_unit_s`` (1e-4 s for the printed B = 4.469, 1 s for G = 42 500 N m/s).

    Parameters
    ----------
    k : array_like of shape (n_states,)
        State-feedback gain, plant input units per state unit.
    n : float
        Reference gain.
    pulse_unit_s : float, default 1e-4
        The plant's input unit, s (``pipeline.design.lqr.shank_state_space(pulse_unit_s=...)``).
    max_pulse_us : float, default :data:`LQR_MAX_PULSE_US`
        Pulse-width ceiling, us.
    """

    type = "lqr"
    unit = "us"
    needs_state = True

    def __init__(self, k, n, *, pulse_unit_s: float = 1e-4, max_pulse_us: float = LQR_MAX_PULSE_US):
        self.k = np.asarray(k, float)
        self.n = np.asarray(n, float)
        if not (np.all(np.isfinite(self.k)) and np.all(np.isfinite(self.n))):
            raise ValueError("LQR gains k and n must be finite")
        for name, v in (("pulse_unit_s", pulse_unit_s), ("max_pulse_us", max_pulse_us)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"LQR {name} must be a finite number > 0, got {v!r}")
        self.pulse_unit_s, self.max_pulse_us = float(pulse_unit_s), float(max_pulse_us)
        self.output_scale = self.pulse_unit_s * 1e6

    @classmethod
    def from_spec(cls, spec: dict) -> LqrController:
        """From ``{"type": "lqr", "k", "n"[, "pulse_unit_s", "max_pulse_us"]}``."""
        _missing(spec, ("k", "n"), "LQR")
        return cls(np.asarray(spec["k"], float).ravel(), float(spec["n"]),
                   pulse_unit_s=float(spec.get("pulse_unit_s", 1e-4)),
                   max_pulse_us=float(spec.get("max_pulse_us", LQR_MAX_PULSE_US)))

    @property
    def n_states(self) -> int:
        """Number of plant states the gain refers to."""
        return self.k.shape[0]

    def to_spec(self) -> dict:
        """Return the controller dict (see :meth:`Controller.to_spec`)."""
        return {"type": "lqr", "k": self.k.tolist(), "n": self.n.tolist(),
                "pulse_unit_s": self.pulse_unit_s, "max_pulse_us": self.max_pulse_us}

    def describe(self) -> str:
        """Return one line naming the law and its settings."""
        return (f"LQR state feedback P = n r - k x ({self.n_states} states), pulse width "
                f"0-{self.max_pulse_us:g} us")

    def limits(self, max_vpp: float) -> tuple[float, float]:  # noqa: ARG002 (not a voltage)
        """Return the pulse-width range in the plant's input unit (``max_vpp`` does not apply)."""
        return 0.0, self.max_pulse_us * 1e-6 / self.pulse_unit_s

    def start(self, shape, *, dt_s: float, r_before, y_before):  # noqa: ARG002
        """Return the gains (state feedback has no memory)."""
        return _LqrState(k=self.k, n=float(self.n) if tuple(shape) == () else self.n)

    def step(self, state, r, y, x=None):  # noqa: ARG002 (full state feedback, y unused)
        """Return ``n r - k x``."""
        return state.n * r - x @ state.k

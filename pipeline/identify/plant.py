"""Identified plants as result objects: the interface design, replay and reports build on.

Every plant maps the agonist amplitude (Vpp, zero-order held at the log period) to the angle
relative to its pre-stimulus baseline (degrees), starting at rest. Each exposes

* its parameters by name (``.values``), their covariance (``.cov``, in the order of ``.names``)
  and standard errors (``.se``);
* ``delay_s``, the dead time in seconds;
* ``simulate(u_vpp, dt_s)``: the sampled response. For the continuous plants it is exact under a
  zero-order hold for any delay, fractional multiples of ``dt_s`` included (see
  :func:`zoh_delay_filter`);
* ``frequency_response(w_rad_s)``: the complex response, the delay included exactly
  (``e^{-j w delay}``, not a Padé approximation);
* ``sample(rng, n)``: ``n`` plants drawn from ``N(values, cov)`` (draws outside the parameter
  domain, e.g. a negative time constant or an unstable ARX, are redrawn);
* ``to_tf(dt_s)`` (linear plants) and ``stepper(dt_s)`` (every plant, an object with ``reset()``
  and ``step(u_vpp)`` as :func:`pipeline.replay.replay` accepts), for closed-loop replays.

Classes: :class:`FirstOrderPlant` ``K e^{-theta s}/(T s + 1)``, :class:`SecondOrderPlant`
``K e^{-theta s}/(s^2/wn^2 + 2 zeta s/wn + 1)``, :class:`ArxPlant` (MATLAB ``nk`` = total input
delay in samples; ``delay_s = (nk - 1) dt``, the dead time beyond the hold's one sample) and
:class:`HammersteinPlant` (a dead zone below ``threshold_vpp``, an optional fixed saturation, then
one of the continuous linear plants; :meth:`HammersteinPlant.linearise_at` gives the linear
plant the loop sees at an operating point, a :class:`Linearisation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar, NamedTuple

import control
import numpy as np
from scipy import linalg, signal

__all__ = ["ArxPlant", "FirstOrderPlant", "HammersteinPlant", "Linearisation", "Plant",
           "RecruitmentPlant", "SecondOrderPlant", "recruitment_curve", "zoh_delay_filter"]


def zoh_delay_filter(a_mat, b_vec, c_vec, delay_s: float, dt_s: float):
    """Exact discretisation of ``C (sI - A)^-1 B e^{-delay s}`` under a zero-order hold.

    With ``delay = (m + f) dt`` (integer ``m``, ``0 <= f < 1``) the delayed held input over the
    period ``[k dt, (k+1) dt)`` is ``u[k-m-1]`` for its first ``f dt`` and ``u[k-m]`` for the rest,
    so ``x[k+1] = Ad x[k] + G0 u[k-m] + G1 u[k-m-1]`` with ``Ad = e^{A dt}``,
    ``G0 = int_0^{(1-f)dt} e^{As} ds B`` and ``G1 = e^{A(1-f)dt} int_0^{f dt} e^{As} ds B`` (the
    modified z-transform); continuous in the delay, which is what lets a least-squares fit move it.

    Parameters
    ----------
    a_mat : array_like of shape (n, n)
    b_vec, c_vec : array_like of shape (n,)
    delay_s : float
        Dead time, s (>= 0).
    dt_s : float
        Sample period, s (> 0).

    Returns
    -------
    b, a : ndarray
        Filter coefficients in ascending powers of q^-1 (``scipy.signal.lfilter`` form), ``a[0] ==
        1`` and ``b[0] == 0`` (strictly proper: the angle at a sample does not see that sample's
        input).
    """
    if not delay_s >= 0:
        raise ValueError(f"delay_s must be >= 0 s, got {delay_s!r}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0 s, got {dt_s!r}")
    a_mat = np.atleast_2d(np.asarray(a_mat, dtype=float))
    n = a_mat.shape[0]
    b_vec = np.asarray(b_vec, dtype=float).reshape(n)
    c_vec = np.asarray(c_vec, dtype=float).reshape(n)
    steps = delay_s / dt_s
    m = int(math.floor(steps + 1e-9))
    f = min(max(steps - m, 0.0), 1.0)
    if n > 3:
        raise ValueError(f"zoh_delay_filter handles plants of order 1 to 3, got {n}")
    ad = _expm_small(a_mat, dt_s)
    e_late = _expm_small(a_mat, (1.0 - f) * dt_s)
    # int_0^tau e^{As} ds B = A^-1 (e^{A tau} - I) B (A is invertible: every pole is stable).
    g0 = np.linalg.solve(a_mat, (e_late - np.eye(n)) @ b_vec)
    g1 = e_late @ np.linalg.solve(a_mat, (_expm_small(a_mat, f * dt_s) - np.eye(n)) @ b_vec)
    den = (np.array([1.0, -ad[0, 0]]) if n == 1 else
           np.array([1.0, -(ad[0, 0] + ad[1, 1]), ad[0, 0] * ad[1, 1] - ad[0, 1] * ad[1, 0]])
           if n == 2 else np.real(np.poly(ad)))
    # C adj(zI - Ad) G via the characteristic polynomial (Faddeev-LeVerrier).
    num0, num1 = np.zeros(n + 1), np.zeros(n + 1)
    mk = np.eye(n)
    for k in range(1, n + 1):
        num0[k], num1[k] = c_vec @ mk @ g0, c_vec @ mk @ g1
        mk = ad @ mk + den[k] * np.eye(n)
    b = np.zeros(m + n + 2)
    b[m:m + n + 1] += num0
    b[m + 1:m + n + 2] += num1
    return b, den


def _expm_small(a_mat: np.ndarray, t: float) -> np.ndarray:
    """``e^{A t}`` of a 1x1 or 2x2 matrix in closed form (Cayley-Hamilton).

    For 2x2, with ``s = tr(A)/2`` and ``d = sqrt(s^2 - det A)`` (complex when underdamped),
    ``e^{At} = e^{st} (cosh(dt) I + sinh(dt)/d (A - sI))``; ``sinh(dt)/d -> t`` as ``d -> 0``
    (critical damping) is taken from its series. scipy's Padé ``expm`` costs ~100x more here, and
    the fits call this thousands of times.
    """
    if a_mat.shape[0] == 1:
        return np.exp(a_mat * t)
    if a_mat.shape[0] > 2:
        return linalg.expm(a_mat * t)
    s = 0.5 * (a_mat[0, 0] + a_mat[1, 1])
    det = a_mat[0, 0] * a_mat[1, 1] - a_mat[0, 1] * a_mat[1, 0]
    d = np.sqrt(complex(s * s - det))
    x = d * t
    ch = np.cosh(x)
    sh = t * (1.0 + x * x / 6.0 + x ** 4 / 120.0) if abs(x) < 1e-4 else np.sinh(x) / d
    out = math.exp(s * t) * (ch * np.eye(2) + sh * (a_mat - s * np.eye(2)))
    return out.real


def root_radius(a) -> float:
    """Largest root modulus of the polynomial ``a`` (``A(q)`` in powers of ``q^-1``), 0 for a constant.

    The one stability test of the discrete models: ``A(q)`` is stable when this is < 1.
    """
    a = np.asarray(a, float)
    return float(np.max(np.abs(np.roots(a)))) if a.size > 1 else 0.0


@dataclass(frozen=True)
class Plant:
    """Common part of every identified plant (not instantiated itself).

    Attributes
    ----------
    cov : ndarray of shape (n_params, n_params) or None
        Covariance of the parameters in the order of ``names``; None when not estimable (then
        ``se`` is all None and ``sample`` raises).
    """

    kind: ClassVar[str] = ""
    names: ClassVar[tuple[str, ...]] = ()

    @property
    def theta(self) -> np.ndarray:
        """Parameter vector in the order of ``names`` (the order of ``cov``)."""
        return np.array([getattr(self, n) for n in self.names], dtype=float)

    @property
    def values(self) -> dict:
        """``{name: value}`` of the fitted parameters."""
        return {n: float(v) for n, v in zip(self.names, self.theta, strict=True)}

    @property
    def se(self) -> dict:
        """``{name: standard error}`` from the diagonal of ``cov`` (None without ``cov``)."""
        cov = getattr(self, "cov", None)
        if cov is None:
            return dict.fromkeys(self.names)
        d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return {n: float(v) for n, v in zip(self.names, d, strict=True)}

    def _with_theta(self, theta: np.ndarray) -> Plant:
        return replace(self, **dict(zip(self.names, (float(v) for v in theta), strict=True)))

    def _valid(self, theta: np.ndarray) -> bool:  # noqa: ARG002  (subclasses read it)
        return True

    def sample(self, rng: np.random.Generator, n: int, *, max_rounds: int = 100) -> list:
        """``n`` plants drawn from ``N(values, cov)``, each inside the parameter domain.

        Parameters
        ----------
        rng : numpy.random.Generator
        n : int
            Number of plants.
        max_rounds : int, default 100
            Draws outside the domain are redrawn, at most this many rounds.

        Returns
        -------
        list of Plant
            Same class, each with this plant's ``cov``.
        """
        cov = getattr(self, "cov", None)
        if cov is None:
            raise ValueError(f"{type(self).__name__} has no covariance: cannot sample")
        out = []
        for _ in range(max_rounds):
            draws = rng.multivariate_normal(self.theta, cov, size=n, method="eigh")
            out.extend(self._with_theta(t) for t in draws if self._valid(t))
            if len(out) >= n:
                return out[:n]
        raise ValueError(f"fewer than {n} of {n * max_rounds} draws from the covariance of "
                         f"{type(self).__name__} are valid plants (the covariance is too wide)")

    def to_dict(self) -> dict:
        """Plain-JSON form: ``model``, each parameter and its ``<name>_se``, ``delay_s``."""
        out = {"model": self.kind}
        se = self.se
        for n, v in self.values.items():
            out[n] = v
            out[_se_name(n)] = se[n]
        out["delay_s"] = self.delay_s
        return out


def _se_name(name: str) -> str:
    """``kp_deg_per_v`` -> ``kp_se_deg_per_v``: the SE carries its parameter's unit."""
    for unit in ("_deg_per_v", "_rad_s", "_vpp", "_s"):
        if name.endswith(unit):
            return name[: -len(unit)] + "_se" + unit
    return name + "_se"


class _ContinuousPlant(Plant):
    """A continuous rational plant ``C (sI - A)^-1 B`` followed by a pure delay."""

    def _abc(self):
        raise NotImplementedError

    def _rational(self, s: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def filter(self, dt_s: float):
        """``(b, a)`` in ascending powers of q^-1: the exact ZOH discretisation at ``dt_s``."""
        return zoh_delay_filter(*self._abc(), self.delay_s, dt_s)

    def simulate(self, u_vpp, dt_s: float) -> np.ndarray:
        """Response to the zero-order-held input ``u_vpp`` from rest (u = 0 before), degrees.

        Parameters
        ----------
        u_vpp : array_like of shape (n_samples,)
            Input at each sample, held until the next, Vpp.
        dt_s : float
            Sample period, s.

        Returns
        -------
        ndarray of shape (n_samples,)
            Angle at the sample instants, degrees (exact for any delay).
        """
        b, a = self.filter(dt_s)
        return signal.lfilter(b, a, np.asarray(u_vpp, dtype=float))

    def frequency_response(self, w_rad_s) -> np.ndarray:
        """``G(j w) e^{-j w delay}`` at the angular frequencies ``w_rad_s`` (rad/s), complex."""
        w = np.asarray(w_rad_s, dtype=float)
        return self._rational(1j * w) * np.exp(-1j * w * self.delay_s)

    @property
    def dc_gain(self) -> float:
        """Static gain, deg/Vpp."""
        return float(np.real(self._rational(np.array(0.0))))

    def to_tf(self, dt_s: float) -> control.TransferFunction:
        """Return the exact discretisation as a python-control transfer function (``dt_s``)."""
        b, a = self.filter(dt_s)
        # q^-1 coefficients -> positive powers of z: pad both to the same length.
        n = max(b.size, a.size)
        return control.tf(np.pad(b, (0, n - b.size)), np.pad(a, (0, n - a.size)), dt_s)

    def stepper(self, dt_s: float, **drift) -> _Stepper:
        """One-period stepping object for :func:`pipeline.replay.replay` (drift: see _Stepper)."""
        b, a = self.filter(dt_s)
        return _Stepper(b, a, dt_s=dt_s, **drift)


class _Stepper:
    """``reset()`` / ``step(u_vpp) -> angle at the end of the period`` over an lfilter state.

    With ``gain_trend_per_min`` the input reaching the dynamics is scaled by ``1 + trend * tau``,
    ``tau`` the stimulation clock in minutes: ``clock_min`` at reset, advanced by one period at
    every step whose input exceeds ``u_on_vpp`` (the drift model of
    :func:`pipeline.identify.pooled.fit_pooled`).
    """

    def __init__(self, b, a, nonlinearity=None, *, dt_s: float = 0.0,
                 gain_trend_per_min: float = 0.0, clock_min: float = 0.0, u_on_vpp: float = 0.0):
        # b[0] == 0, so b[1:] gives y[k+1] from u[k]: the angle at the end of the period.
        self.b, self.a = np.asarray(b[1:], float), np.asarray(a, float)
        self.nonlinearity = nonlinearity
        self.dt_min = dt_s / 60.0
        self.trend, self.clock0, self.u_on = gain_trend_per_min, clock_min, u_on_vpp
        self.reset()

    def reset(self) -> None:
        """Back to rest (and the stimulation clock to its start)."""
        self.zi = np.zeros(max(self.a.size, self.b.size) - 1)
        self.clock = self.clock0

    def step(self, u_vpp: float, antagonist_vpp: float = 0.0) -> float:  # noqa: ARG002
        """Apply ``u_vpp`` for one period; the angle at its end, degrees (antagonist ignored)."""
        u = float(u_vpp) if self.nonlinearity is None else float(self.nonlinearity(u_vpp))
        if self.trend:
            if u_vpp > self.u_on:
                self.clock += self.dt_min
            u *= 1.0 + self.trend * self.clock
        y, self.zi = signal.lfilter(self.b, self.a, [u], zi=self.zi)
        return float(y[0])


@dataclass(frozen=True)
class FirstOrderPlant(_ContinuousPlant):
    """``kp e^{-delay s} / (tp s + 1)``.

    Attributes
    ----------
    kp_deg_per_v : float
        Static gain, deg/Vpp.
    tp_s : float
        Time constant, s (> 0).
    delay_s : float
        Dead time, s (>= 0).
    cov : ndarray of shape (3, 3) or None
        Covariance of (kp_deg_per_v, tp_s, delay_s).
    """

    kp_deg_per_v: float
    tp_s: float
    delay_s: float
    cov: np.ndarray | None = field(default=None, compare=False)

    kind: ClassVar[str] = "first_order"
    names: ClassVar[tuple[str, ...]] = ("kp_deg_per_v", "tp_s", "delay_s")

    def __post_init__(self):
        _check_cov(self)
        if not (math.isfinite(self.kp_deg_per_v) and self.tp_s > 0 and self.delay_s >= 0):
            raise ValueError(f"first-order plant needs finite kp, tp > 0 and delay >= 0, got "
                             f"{self.kp_deg_per_v}, {self.tp_s}, {self.delay_s}")

    def _valid(self, theta):
        return bool(theta[1] > 0 and theta[2] >= 0)

    def _abc(self):
        return [[-1.0 / self.tp_s]], [1.0], [self.kp_deg_per_v / self.tp_s]

    def _rational(self, s):
        return self.kp_deg_per_v / (self.tp_s * s + 1.0)


@dataclass(frozen=True)
class SecondOrderPlant(_ContinuousPlant):
    """``kp e^{-delay s} / (s^2/wn^2 + 2 zeta s/wn + 1)`` (Barbosa 2014's class, DC gain ``kp``).

    Attributes
    ----------
    kp_deg_per_v : float
        Static gain, deg/Vpp.
    wn_rad_s : float
        Natural frequency, rad/s (> 0).
    zeta : float
        Damping ratio (> 0; overdamped values > 1 allowed, as three of Barbosa's nine fits are).
    delay_s : float
        Dead time, s (>= 0).
    cov : ndarray of shape (4, 4) or None
        Covariance of (kp_deg_per_v, wn_rad_s, zeta, delay_s).
    """

    kp_deg_per_v: float
    wn_rad_s: float
    zeta: float
    delay_s: float
    cov: np.ndarray | None = field(default=None, compare=False)

    kind: ClassVar[str] = "second_order"
    names: ClassVar[tuple[str, ...]] = ("kp_deg_per_v", "wn_rad_s", "zeta", "delay_s")

    def __post_init__(self):
        _check_cov(self)
        if not (math.isfinite(self.kp_deg_per_v) and self.wn_rad_s > 0 and self.zeta > 0
                and self.delay_s >= 0):
            raise ValueError(f"second-order plant needs finite kp, wn > 0, zeta > 0 and delay "
                             f">= 0, got {self.kp_deg_per_v}, {self.wn_rad_s}, {self.zeta}, "
                             f"{self.delay_s}")

    def _valid(self, theta):
        return bool(theta[1] > 0 and theta[2] > 0 and theta[3] >= 0)

    def _abc(self):
        wn, z = self.wn_rad_s, self.zeta
        return ([[0.0, 1.0], [-wn * wn, -2.0 * z * wn]], [0.0, 1.0],
                [self.kp_deg_per_v * wn * wn, 0.0])

    def _rational(self, s):
        wn = self.wn_rad_s
        return self.kp_deg_per_v / (s * s / (wn * wn) + 2.0 * self.zeta * s / wn + 1.0)


@dataclass(frozen=True)
class ThirdOrderPlant(_ContinuousPlant):
    """``kp e^{-delay s} / ((tp s + 1)(s^2/wn^2 + 2 zeta s/wn + 1))``: activation, then the limb.

    The structure of the Ferrarin & Pedotti knee (three states: the muscle's activation torque
    with its time constant, then the shank's angle and rate; ``pipeline.design.lqr``) and of the
    simulator's leg linearised at an operating point (``pipeline.simulate.leg.linearise``): a
    slow first-order activation in series with a lightly damped pendulum, whose resonance a first-
    or second-order model cannot hold together with the slow rise.

    Attributes
    ----------
    kp_deg_per_v : float
        Static gain, deg/Vpp.
    tp_s : float
        Activation time constant, s (> 0).
    wn_rad_s : float
        Natural frequency of the limb, rad/s (> 0).
    zeta : float
        Damping ratio of the limb (> 0).
    delay_s : float
        Dead time, s (>= 0).
    cov : ndarray of shape (5, 5) or None
        Covariance of (kp_deg_per_v, tp_s, wn_rad_s, zeta, delay_s).
    """

    kp_deg_per_v: float
    tp_s: float
    wn_rad_s: float
    zeta: float
    delay_s: float
    cov: np.ndarray | None = field(default=None, compare=False)

    kind: ClassVar[str] = "third_order"
    names: ClassVar[tuple[str, ...]] = ("kp_deg_per_v", "tp_s", "wn_rad_s", "zeta", "delay_s")

    def __post_init__(self):
        _check_cov(self)
        if not (math.isfinite(self.kp_deg_per_v) and self.tp_s > 0 and self.wn_rad_s > 0
                and self.zeta > 0 and self.delay_s >= 0):
            raise ValueError(f"third-order plant needs finite kp, tp > 0, wn > 0, zeta > 0 and "
                             f"delay >= 0, got {self.values}")

    def _valid(self, theta):
        return bool(theta[1] > 0 and theta[2] > 0 and theta[3] > 0 and theta[4] >= 0)

    def _abc(self):
        # states: activation, angle / kp, its rate / kp
        tp, wn, z = self.tp_s, self.wn_rad_s, self.zeta
        return ([[-1.0 / tp, 0.0, 0.0], [0.0, 0.0, 1.0], [wn * wn, -wn * wn, -2.0 * z * wn]],
                [1.0 / tp, 0.0, 0.0], [0.0, self.kp_deg_per_v, 0.0])

    def _rational(self, s):
        wn = self.wn_rad_s
        return self.kp_deg_per_v / ((self.tp_s * s + 1.0)
                                    * (s * s / (wn * wn) + 2.0 * self.zeta * s / wn + 1.0))


@dataclass(frozen=True)
class ArxPlant(Plant):
    """``A(q) y = B(q) q^-nk u``: the deterministic part of an ARX model at its sample period.

    Attributes
    ----------
    a : ndarray of shape (na + 1,)
        Ascending powers of q^-1, ``a[0] == 1``; stable (roots of ``z^na A`` inside the unit
        circle) for a plant a session may use.
    b : ndarray of shape (nb,)
        ``b[j]`` multiplies ``u(t - nk - j)``, deg/Vpp.
    nk : int
        Total input delay in samples (MATLAB; SIPPY's is ``nk - 1``), >= 1.
    dt_s : float
        The sample period the model holds at, s.
    cov : ndarray of shape (na + nb, na + nb) or None
        Covariance of ``[a1..a_na, b0..b_(nb-1)]``.
    """

    a: np.ndarray
    b: np.ndarray
    nk: int
    dt_s: float
    cov: np.ndarray | None = field(default=None, compare=False)

    kind: ClassVar[str] = "arx"

    def __post_init__(self):
        a = np.asarray(self.a, dtype=float)
        b = np.asarray(self.b, dtype=float)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        if a.ndim != 1 or a.size < 1 or a[0] != 1.0 or b.ndim != 1 or b.size < 1:
            raise ValueError(f"ARX plant needs a (a[0] == 1) and non-empty b, got {a}, {b}")
        if isinstance(self.nk, bool) or int(self.nk) != self.nk or self.nk < 1:
            raise ValueError(f"ARX plant nk must be an int >= 1 (strictly proper), got {self.nk}")
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0 s, got {self.dt_s}")
        _check_cov(self)

    @property
    def names(self) -> tuple[str, ...]:
        """``a1..a_na, b0..b_(nb-1)``."""
        return (tuple(f"a{i}" for i in range(1, self.a.size))
                + tuple(f"b{j}" for j in range(self.b.size)))

    @property
    def theta(self) -> np.ndarray:
        """``[a1..a_na, b0..b_(nb-1)]``."""
        return np.concatenate([self.a[1:], self.b])

    @property
    def delay_s(self) -> float:
        """Dead time beyond the hold's one sample, ``(nk - 1) dt``, s."""
        return (int(self.nk) - 1) * self.dt_s

    @property
    def stable(self) -> bool:
        """All poles strictly inside the unit circle."""
        return root_radius(self.a) < 1.0

    @property
    def dc_gain(self) -> float:
        """``B(1)/A(1)``, deg/Vpp (inf for a pole at z = 1)."""
        s = float(np.sum(self.a))
        return float(np.sum(self.b)) / s if s != 0 else math.inf

    def _with_theta(self, theta):
        na = self.a.size - 1
        return replace(self, a=np.concatenate([[1.0], theta[:na]]), b=np.asarray(theta[na:]))

    def _valid(self, theta):
        na = self.a.size - 1
        return root_radius(np.concatenate([[1.0], theta[:na]])) < 1.0

    def _check_dt(self, dt_s):
        if not math.isclose(dt_s, self.dt_s, rel_tol=1e-6):
            raise ValueError(f"an ARX model holds only at its own sample period {self.dt_s} s, "
                             f"got dt_s={dt_s}")

    def filter(self, dt_s: float):
        """``(b, a)`` in ascending powers of q^-1 (``dt_s`` must be the model's period)."""
        self._check_dt(dt_s)
        return np.concatenate([np.zeros(int(self.nk)), self.b]), self.a

    def simulate(self, u_vpp, dt_s: float) -> np.ndarray:
        """Simulate (not 1-step predict) from rest, degrees; ``dt_s`` must be ``self.dt_s``."""
        b, a = self.filter(dt_s)
        return signal.lfilter(b, a, np.asarray(u_vpp, dtype=float))

    def frequency_response(self, w_rad_s) -> np.ndarray:
        """``B(e^{-jw dt}) e^{-jw nk dt} / A(e^{-jw dt})``: the delay is exact in samples."""
        z1 = np.exp(-1j * np.asarray(w_rad_s, dtype=float) * self.dt_s)
        num = np.polyval(self.b[::-1], z1) * z1 ** int(self.nk)
        return num / np.polyval(self.a[::-1], z1)

    def to_tf(self, dt_s: float) -> control.TransferFunction:
        """python-control discrete transfer function (``dt_s`` must be the model's period)."""
        b, a = self.filter(dt_s)
        n = max(b.size, a.size)
        return control.tf(np.pad(b, (0, n - b.size)), np.pad(a, (0, n - a.size)), dt_s)

    def stepper(self, dt_s: float, **drift) -> _Stepper:
        """One-period stepping object for :func:`pipeline.replay.replay` (drift: see _Stepper)."""
        return _Stepper(*self.filter(dt_s), dt_s=dt_s, **drift)

    def to_dict(self) -> dict:
        """Plain-JSON form: polynomials, ``nk``, ``delay_s``, coefficient SEs."""
        se = self.se
        return {"model": self.kind, "na": self.a.size - 1, "nb": self.b.size, "nk": int(self.nk),
                "a": self.a.tolist(), "b": self.b.tolist(), "dt_s": self.dt_s,
                "delay_s": self.delay_s, "dc_gain_deg_per_v": self.dc_gain,
                "se": [se[n] for n in self.names], "stable": self.stable}


class Linearisation(NamedTuple):
    """A nonlinear plant linearised at the input that holds an angle.

    The result of :meth:`HammersteinPlant.linearise_at`.

    Attributes
    ----------
    plant : FirstOrderPlant, SecondOrderPlant or ThirdOrderPlant
        The linear part with its gain times ``slope``: the small-signal plant at ``v_eq_vpp``.
    v_eq_vpp : float
        The steady input that holds the angle, Vpp.
    slope : float
        The static curve's slope there, Vpp of curve output per Vpp of input.
    """

    plant: _ContinuousPlant
    v_eq_vpp: float
    slope: float


@dataclass(frozen=True)
class HammersteinPlant(Plant):
    """A dead zone below ``threshold_vpp`` (and an optional saturation) before linear dynamics.

    ``y = G[ max(min(u, saturation_vpp) - threshold_vpp, 0) ]``: every stimulated muscle has a
    voltage below which it recruits nothing (DOMAIN.md section 3). ``linear.kp_deg_per_v`` is then
    the gain per Vpp *above* the threshold.

    Attributes
    ----------
    linear : FirstOrderPlant or SecondOrderPlant
        The dynamics after the static nonlinearity (its own ``cov`` is ignored; the joint
        covariance is ``cov``).
    threshold_vpp : float
        Recruitment threshold, Vpp (>= 0).
    saturation_vpp : float or None
        Input level above which nothing more is recruited, Vpp (fixed, not fitted), or None.
    cov : ndarray or None
        Covariance of ``linear.names + ("threshold_vpp",)``.
    """

    linear: _ContinuousPlant
    threshold_vpp: float
    saturation_vpp: float | None = None
    cov: np.ndarray | None = field(default=None, compare=False)

    kind: ClassVar[str] = "hammerstein"

    def __post_init__(self):
        if not isinstance(self.linear, FirstOrderPlant | SecondOrderPlant | ThirdOrderPlant):
            raise ValueError("Hammerstein linear part must be a FirstOrderPlant or "
                             f"SecondOrderPlant, got {type(self.linear).__name__}")
        if not self.threshold_vpp >= 0:
            raise ValueError(f"threshold_vpp must be >= 0 Vpp, got {self.threshold_vpp}")
        if self.saturation_vpp is not None and not self.saturation_vpp > self.threshold_vpp:
            raise ValueError(f"saturation_vpp must exceed threshold_vpp, got "
                             f"{self.saturation_vpp} <= {self.threshold_vpp}")
        _check_cov(self)

    @property
    def names(self) -> tuple[str, ...]:
        """The linear part's names, then ``threshold_vpp``."""
        return (*self.linear.names, "threshold_vpp")

    @property
    def theta(self) -> np.ndarray:
        """The linear part's parameters, then the threshold."""
        return np.append(self.linear.theta, self.threshold_vpp)

    @property
    def delay_s(self) -> float:
        """The linear part's dead time, s."""
        return self.linear.delay_s

    @property
    def linear_kind(self) -> str:
        """``"first_order"`` or ``"second_order"``."""
        return self.linear.kind

    def _with_theta(self, theta):
        return replace(self, linear=self.linear._with_theta(theta[:-1]),
                       threshold_vpp=float(theta[-1]))

    def _valid(self, theta):
        sat = self.saturation_vpp
        return bool(self.linear._valid(theta[:-1]) and theta[-1] >= 0
                    and (sat is None or theta[-1] < sat))

    def effective_input(self, u_vpp) -> np.ndarray:
        """Apply the static nonlinearity ``max(min(u, saturation) - threshold, 0)``, Vpp."""
        u = np.asarray(u_vpp, dtype=float)
        if self.saturation_vpp is not None:
            u = np.minimum(u, self.saturation_vpp)
        return np.maximum(u - self.threshold_vpp, 0.0)

    @property
    def curve_max_vpp(self) -> float:
        """The largest output of the static curve, Vpp (``saturation - threshold``, or inf)."""
        sat = self.saturation_vpp
        return math.inf if sat is None else sat - self.threshold_vpp

    def curve_inverse(self, level_vpp: float) -> float:
        """Return the input whose curve output is ``level_vpp`` (0 < level < curve_max_vpp), Vpp."""
        return self.threshold_vpp + level_vpp

    def curve_slope(self, u_vpp: float) -> float:
        """``d effective_input / du`` at ``u_vpp``: 1 between threshold and saturation, else 0."""
        sat = math.inf if self.saturation_vpp is None else self.saturation_vpp
        return 1.0 if self.threshold_vpp < u_vpp < sat else 0.0

    def linearise_at(self, target_deg: float) -> Linearisation:
        """Return the linear plant the loop sees while it holds ``target_deg`` in steady state.

        The steady input ``v_eq`` solves ``dc_gain * curve(v_eq) = target_deg`` (the static map of
        the whole model); the small-signal plant there is the linear part with its gain times the
        curve's slope ``d curve / du`` at ``v_eq``. For the dead zone that slope is 1 at every
        point above the threshold (the linear part itself); for the recruitment curve it is
        ``6 x (1 - x)``, ``x = (v_eq - threshold) / (saturation - threshold)``.

        Parameters
        ----------
        target_deg : float
            The angle held, degrees above rest (> 0).

        Returns
        -------
        Linearisation
            ``(plant, v_eq_vpp, slope)``: the linear part with gain ``kp * slope`` (deg/Vpp of
            the stimulator's input; its ``cov`` None: the joint covariance is this plant's),
            the steady input (Vpp) and the slope (Vpp of curve output per Vpp of input).

        Raises
        ------
        ValueError
            When no input below the curve's saturation holds ``target_deg`` (the steady angle
            tops out at ``dc_gain * curve_max_vpp``), or the linear part's gain is not positive.
        """
        if not (math.isfinite(target_deg) and target_deg > 0):
            raise ValueError(f"target_deg must be > 0 degrees, got {target_deg!r}")
        gain = self.linear.dc_gain
        if not gain > 0:
            raise ValueError(f"the linear part's gain {gain:.4g} deg/Vpp is not positive: no "
                             "input holds a positive angle")
        level = target_deg / gain
        top = self.curve_max_vpp
        if not level < top:
            raise ValueError(f"the target {target_deg:.4g} deg is not reachable below the "
                             f"static curve's saturation ({self.saturation_vpp:.4g} Vpp): "
                             f"the steady angle tops out at {gain * top:.4g} deg")
        v_eq = self.curve_inverse(level)
        slope = self.curve_slope(v_eq)
        return Linearisation(replace(self.linear, kp_deg_per_v=self.linear.kp_deg_per_v * slope,
                                     cov=None), v_eq, slope)

    def simulate(self, u_vpp, dt_s: float) -> np.ndarray:
        """Response from rest, degrees (the linear part's exact ZOH after the nonlinearity)."""
        return self.linear.simulate(self.effective_input(u_vpp), dt_s)

    def frequency_response(self, w_rad_s) -> np.ndarray:
        """Small-signal response between the threshold and the saturation: the linear part's.

        The dead zone's slope is 1 there, so this is the loop's plant at any operating point on
        the curve; :class:`RecruitmentPlant`, whose slope changes with the input, has none
        without one (:meth:`linearise_at`).
        """
        return self.linear.frequency_response(w_rad_s)

    def stepper(self, dt_s: float, **drift) -> _Stepper:
        """One-period stepping object (nonlinearity included) for :func:`pipeline.replay.replay`."""
        b, a = self.linear.filter(dt_s)
        return _Stepper(b, a, nonlinearity=lambda u: self.effective_input(u)[()], dt_s=dt_s,
                        **drift)

    def to_dict(self) -> dict:
        """Plain-JSON form: the linear part's fields, threshold and its SE, saturation."""
        out = Plant.to_dict(self)
        out["linear_model"] = self.linear.kind
        out["saturation_vpp"] = self.saturation_vpp
        return out


@dataclass(frozen=True)
class RecruitmentPlant(HammersteinPlant):
    """A smooth recruitment curve from ``threshold_vpp`` to ``saturation_vpp`` before the dynamics.

    ``y = G[ (sat - th) s((u - th)/(sat - th)) ]`` with the cubic smoothstep ``s(x) = x^2 (3 - 2x)``
    on ``[0, 1]`` (0 below the threshold, full recruitment above the saturation): the sigmoid
    recruitment curve of a stimulated muscle (DOMAIN.md section 3; the simulator's
    ``pipeline.simulate.leg.recruitment``). Unlike the dead zone its slope grows from 0 at the
    threshold to 1.5 at the curve's middle, so the loop gain depends on the operating point.
    ``linear.kp_deg_per_v`` is the gain per Vpp of the curve's output (a slope of 1 Vpp/Vpp
    at its middle would be 2/3 of its peak slope); the loop gain at an operating point is
    ``kp`` times the curve's slope there (:meth:`linearise_at`). Both ends are fitted
    (``saturation_vpp`` with an SE).
    """

    saturation_vpp: float = 200.0
    kind: ClassVar[str] = "recruitment"

    def __post_init__(self):
        super().__post_init__()
        if not self.saturation_vpp > self.threshold_vpp:
            raise ValueError(f"saturation_vpp must exceed threshold_vpp, got "
                             f"{self.saturation_vpp} <= {self.threshold_vpp}")

    @property
    def names(self) -> tuple[str, ...]:
        """The linear part's names, then ``threshold_vpp``, ``saturation_vpp``."""
        return (*self.linear.names, "threshold_vpp", "saturation_vpp")

    @property
    def theta(self) -> np.ndarray:
        """The linear part's parameters, then the threshold and the saturation."""
        return np.append(self.linear.theta, [self.threshold_vpp, self.saturation_vpp])

    def _with_theta(self, theta):
        return replace(self, linear=self.linear._with_theta(theta[:-2]),
                       threshold_vpp=float(theta[-2]), saturation_vpp=float(theta[-1]))

    def _valid(self, theta):
        return bool(self.linear._valid(theta[:-2]) and 0 <= theta[-2] < theta[-1])

    def curve_inverse(self, level_vpp: float) -> float:
        """Return the input whose curve output is ``level_vpp`` (``0 < level < sat - th``), Vpp.

        The smoothstep's inverse in closed form: ``s(x) = p`` at ``x = 1/2 - sin(asin(1 - 2p)/3)``
        (the root of the cubic ``2x^3 - 3x^2 + p`` inside ``[0, 1]``).
        """
        span = self.saturation_vpp - self.threshold_vpp
        p = level_vpp / span
        return self.threshold_vpp + span * (0.5 - math.sin(math.asin(1.0 - 2.0 * p) / 3.0))

    def curve_slope(self, u_vpp: float) -> float:
        """``d effective_input / du`` at ``u_vpp``: ``6 x (1 - x)`` on the curve, 0 outside."""
        x = (u_vpp - self.threshold_vpp) / (self.saturation_vpp - self.threshold_vpp)
        return 6.0 * x * (1.0 - x) if 0.0 < x < 1.0 else 0.0

    def effective_input(self, u_vpp) -> np.ndarray:
        """Apply the recruitment curve ``(sat - th) s((u - th)/(sat - th))``, Vpp."""
        return recruitment_curve(u_vpp, self.threshold_vpp, self.saturation_vpp)

    def frequency_response(self, w_rad_s) -> np.ndarray:  # noqa: ARG002 (the Plant signature)
        """Refuse: the small-signal response depends on the operating point (the curve's slope).

        The linear part's response alone would be the loop's plant only where the slope is 1,
        which is nowhere in particular; ``linearise_at(target_deg).plant.frequency_response(w)``
        is the response while the loop holds ``target_deg``.

        Raises
        ------
        ValueError
            Always.
        """
        raise ValueError("a recruitment plant's small-signal response depends on the angle it "
                         "holds: use plant.linearise_at(target_deg).plant.frequency_response(w)")

    def to_dict(self) -> dict:
        """Plain-JSON form: the linear part's fields, both ends of the curve with SEs."""
        out = Plant.to_dict(self)
        out["linear_model"] = self.linear.kind
        return out


def recruitment_curve(u_vpp, threshold_vpp, saturation_vpp) -> np.ndarray:
    """``(sat - th) s((u - th)/(sat - th))``, the cubic smoothstep ``s`` clipped to [0, 1], Vpp.

    :class:`RecruitmentPlant`'s static curve; broadcasts (arrays of thresholds and saturations
    evaluate many curves at once, as the fit's starting grid and the batch simulator do).

    Parameters
    ----------
    u_vpp : array_like
        Input amplitude, Vpp.
    threshold_vpp, saturation_vpp : float or array_like
        The curve's ends, Vpp (``saturation > threshold``).

    Returns
    -------
    ndarray
        The curve's output, Vpp (0 below the threshold, ``sat - th`` above the saturation).
    """
    th = np.asarray(threshold_vpp, dtype=float)
    span = np.asarray(saturation_vpp, dtype=float) - th
    x = np.clip((np.asarray(u_vpp, dtype=float) - th) / span, 0.0, 1.0)
    return span * x * x * (3.0 - 2.0 * x)


def _check_cov(plant: Plant) -> None:
    cov = plant.cov
    if cov is None:
        return
    cov = np.asarray(cov, dtype=float)
    d = len(plant.names)
    if cov.shape != (d, d) or not np.all(np.isfinite(cov)):
        raise ValueError(f"{type(plant).__name__} cov must be a finite ({d}, {d}) matrix, got "
                         f"shape {cov.shape}")
    object.__setattr__(plant, "cov", cov)

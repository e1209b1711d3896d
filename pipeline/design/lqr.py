"""LQR for the linearised Ferrarin & Pedotti shank model (de Oliveira et al. 2014; Barros 2016).

Model (``reference/notes/knee-ferrarin-pedotti-lqr.md`` section 1.1), shank angle from the vertical
``theta_v`` (rad, knee angle ``theta = theta_v + pi/2``), active torque ``Ma`` (N m), pulse width
``P``::

    J theta_v'' = -m g l sin(theta_v) - lambda e^{-E theta_v} e^{-E pi/2} (theta_v + pi/2 - varpi)
                  - B theta_v' + Ma
    tau Ma' = -Ma + G P

State ``x = [theta_v, theta_v', Ma]``; the sources' "linearisation" at 30 degrees is the secant slope
``a21 = bracket(theta_v0) / (J theta_v0)`` (about -24.3), not the Jacobian (about -28.8)::

    x' = [[0, 1, 0], [a21, -B/J, 1/J], [0, 0, -1/tau]] x + [0, 0, G/tau]^T P

LQR (python-control's ``lqr``/``dlqr``): minimise ``int x^T Q x + u^T R u`` with the law
``u = N r - K x``; ``N`` is ``1/(C (-(A - B K))^{-1} B)`` (unit static gain, "nbar") or ``K[0]``
(the law Barros 2016 uses, "k1").  The printed gains are reproduced in ``tests/design/test_lqr.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import control as ct
import numpy as np

__all__ = ["ShankParams", "OperatingPoint", "operating_point", "passive_rest_angle",
           "shank_state_space", "LqrDesign", "design_lqr"]


@dataclass(frozen=True)
class ShankParams:
    """Ferrarin & Pedotti (2000) parameters as tabulated by de Oliveira et al. 2014 (Table 1).

    ``g_m_s2 = 9.8`` is inferred: it is the only value that reproduces the printed Ma0 = 4.6068 N m.
    """

    j_kg_m2: float = 0.362
    m_kg: float = 4.37
    l_m: float = 0.238
    b_nm_s_per_rad: float = 0.27
    lambda_nm_per_rad: float = 41.208
    e_per_rad: float = 2.024
    varpi_rad: float = 2.918
    tau_s: float = 0.951
    g_nm_per_s: float = 42500.0
    g_m_s2: float = 9.8

    def passive_torque_nm(self, theta_v_rad):
        """Gravity plus stiffness torque at shank angle ``theta_v_rad`` (the model's bracket), N m."""
        th = np.asarray(theta_v_rad, dtype=float)
        return (-self.m_kg * self.g_m_s2 * self.l_m * np.sin(th)
                - self.lambda_nm_per_rad * np.exp(-self.e_per_rad * (th + np.pi / 2))
                * (th + np.pi / 2 - self.varpi_rad))


@dataclass(frozen=True)
class OperatingPoint:
    """Equilibrium of the shank model at ``theta_v0_rad``.

    Attributes
    ----------
    theta_v0_rad : float
    ma0_nm : float
        Active torque that holds the angle, N m.
    p0_s : float
        Pulse width that holds it, s (``ma0_nm / G``).
    a21_secant : float
        ``bracket(theta_v0) / (J theta_v0)``, 1/s^2 (the sources' value).
    a21_jacobian : float
        ``d bracket / d theta_v / J`` at ``theta_v0``, 1/s^2 (the true local slope).
    """

    theta_v0_rad: float
    ma0_nm: float
    p0_s: float
    a21_secant: float
    a21_jacobian: float


def operating_point(theta_v0_rad: float = np.pi / 6, *,
                    params: ShankParams = ShankParams()) -> OperatingPoint:
    """Return the holding torque and both linear slopes of the shank model at ``theta_v0_rad`` (rad, > 0)."""
    if not (np.isfinite(theta_v0_rad) and theta_v0_rad > 0):
        raise ValueError(f"theta_v0_rad must be > 0 rad (the secant is undefined at 0), "
                         f"got {theta_v0_rad!r}")
    bracket = float(params.passive_torque_nm(theta_v0_rad))
    h = 1e-6
    slope = float(params.passive_torque_nm(theta_v0_rad + h)
                  - params.passive_torque_nm(theta_v0_rad - h)) / (2 * h)
    return OperatingPoint(theta_v0_rad=float(theta_v0_rad), ma0_nm=-bracket,
                          p0_s=-bracket / params.g_nm_per_s,
                          a21_secant=bracket / (params.j_kg_m2 * theta_v0_rad),
                          a21_jacobian=slope / params.j_kg_m2)


def passive_rest_angle(*, params: ShankParams = ShankParams()) -> float:
    """Shank angle (rad) where the nonlinear model rests without stimulation (Ma = 0)."""
    from scipy.optimize import brentq

    return float(brentq(params.passive_torque_nm, -np.pi / 2 + 1e-6, np.pi / 2))


def shank_state_space(*, a21: float | None = None, theta_v0_rad: float = np.pi / 6,
                      params: ShankParams = ShankParams(), pulse_unit_s: float = 1.0,
                      output_unit: str = "rad") -> ct.StateSpace:
    """Continuous linear shank model, states ``[theta_v (rad), theta_v' (rad/s), Ma (N m)]``.

    Parameters
    ----------
    a21 : float, optional
        Stiffness entry, 1/s^2; default the secant slope at ``theta_v0_rad``.  The printed model
        of de Oliveira et al. uses -24.323.
    theta_v0_rad : float, default pi/6
        Operating point for the default ``a21``.
    params : ShankParams
    pulse_unit_s : float, default 1.0
        Unit of the input pulse width, s: 1.0 gives ``B3 = G/tau = 44 690`` (P in s, the unit of
        the published gain); 1e-4 gives the printed ``B3 = 4.469`` (P in 100 us).
    output_unit : {"rad", "deg"}, default "rad"
        Unit of the output ``theta_v`` ("deg" for :func:`pipeline.replay.replay`).
    """
    if output_unit not in ("rad", "deg"):
        raise ValueError(f"output_unit must be 'rad' or 'deg', got {output_unit!r}")
    if not (np.isfinite(pulse_unit_s) and pulse_unit_s > 0):
        raise ValueError(f"pulse_unit_s must be > 0 s, got {pulse_unit_s!r}")
    if a21 is None:
        a21 = operating_point(theta_v0_rad, params=params).a21_secant
    p = params
    a = np.array([[0.0, 1.0, 0.0],
                  [a21, -p.b_nm_s_per_rad / p.j_kg_m2, 1.0 / p.j_kg_m2],
                  [0.0, 0.0, -1.0 / p.tau_s]])
    b = np.array([[0.0], [0.0], [p.g_nm_per_s / p.tau_s * pulse_unit_s]])
    c = np.array([[1.0 if output_unit == "rad" else np.degrees(1.0), 0.0, 0.0]])
    return ct.ss(a, b, c, np.zeros((1, 1)))


@dataclass(frozen=True)
class LqrDesign:
    """Result of :func:`design_lqr`; law ``u = n r - k x``.

    Attributes
    ----------
    k : ndarray of shape (n_states,)
        State-feedback gain (``control.lqr`` / ``control.dlqr``).
    n : float
        Reference gain.
    poles : ndarray of complex
        Closed-loop poles of ``A - B k`` (s-plane, or z-plane when ``dt_s`` is set).
    sys : control.StateSpace
        The system the gain applies to (discretised with ZOH when ``dt_s`` is set).
    dt_s : float or None
    params : dict
        ``q``, ``r``, ``reference`` as used.
    """

    k: np.ndarray
    n: float
    poles: np.ndarray
    sys: ct.StateSpace
    dt_s: float | None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.k.ndim != 1 or self.k.shape[0] != self.sys.nstates:
            raise ValueError(f"LqrDesign.k must have shape ({self.sys.nstates},), "
                             f"got {self.k.shape}")
        if not (np.all(np.isfinite(self.k)) and np.isfinite(self.n)):
            raise ValueError("LqrDesign gains are not finite")

    def to_controller(self) -> dict:
        """Return the controller dict for :func:`pipeline.replay.replay` (:class:`pipeline.controllers.LqrController`)."""
        return {"type": "lqr", "k": self.k.tolist(), "n": float(self.n)}

    def to_dict(self) -> dict:
        """Return the gains, poles and parameters, JSON-ready."""
        return {**self.to_controller(), "poles_re": np.real(self.poles).tolist(),
                "poles_im": np.imag(self.poles).tolist(), "dt_s": self.dt_s,
                "params": {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)
                           for k, v in self.params.items()}}


def design_lqr(sys: ct.StateSpace, q, r, *, dt_s: float | None = None,
               reference: str = "nbar") -> LqrDesign:
    """Linear-quadratic state feedback for a SISO state-space plant.

    Parameters
    ----------
    sys : control.StateSpace
        Continuous SISO plant (e.g. :func:`shank_state_space`).
    q : array_like of shape (n_states, n_states) or (n_states,)
        State weight (a 1-D array is a diagonal).
    r : float
        Input weight.
    dt_s : float, optional
        If given, discretise ``sys`` with ZOH at ``dt_s`` and use ``control.dlqr`` (the gain a
        replay at that period needs); otherwise ``control.lqr`` on the continuous model.
    reference : {"nbar", "k1"}, default "nbar"
        Reference gain: unit static gain from r to the output, or ``k[0] / C[0, 0]``.

    Returns
    -------
    LqrDesign

    Raises
    ------
    ValueError
        A non-SISO or discrete ``sys``, weights of the wrong shape, or an uncontrollable pair.
    """
    if sys.ninputs != 1 or sys.noutputs != 1 or not sys.isctime():
        raise ValueError("sys must be a continuous-time SISO StateSpace")
    if reference not in ("nbar", "k1"):
        raise ValueError(f"reference must be 'nbar' or 'k1', got {reference!r}")
    q = np.asarray(q, dtype=float)
    q = np.diag(q) if q.ndim == 1 else q
    nx = sys.nstates
    if q.shape != (nx, nx):
        raise ValueError(f"q must have shape ({nx}, {nx}) or ({nx},), got {q.shape}")
    r = np.atleast_2d(np.asarray(r, dtype=float))
    if np.linalg.matrix_rank(ct.ctrb(sys.A, sys.B)) < nx:
        raise ValueError("(A, B) is not controllable; LQR is undefined")
    if dt_s is None:
        used = sys
        k, _, poles = ct.lqr(sys.A, sys.B, q, r)
    else:
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be > 0 s, got {dt_s!r}")
        used = ct.c2d(sys, dt_s, method="zoh")
        k, _, poles = ct.dlqr(used.A, used.B, q, r)
    k = np.asarray(k, dtype=float).ravel()
    a_cl = used.A - used.B @ k[None, :]
    if reference == "k1":
        n = k[0] / used.C[0, 0]
    elif dt_s is None:
        n = 1.0 / (used.C @ np.linalg.solve(-a_cl, used.B)).item()
    else:
        n = 1.0 / (used.C @ np.linalg.solve(np.eye(nx) - a_cl, used.B)).item()
    return LqrDesign(k=k, n=float(n), poles=np.asarray(poles), sys=used,
                     dt_s=None if dt_s is None else float(dt_s),
                     params={"q": q, "r": float(r[0, 0]), "reference": reference})

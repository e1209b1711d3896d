"""RST pole placement (Landau & Zito) through the Sylvester matrix.

Conventions (DESIGN.md section 7, STYLE.md): every polynomial is a 1-D ndarray of coefficients in
**ascending powers of q^-1**, ``x[0] + x[1] q^-1 + ...``.

* Plant ``A(q^-1) y = B(q^-1) u`` with ``A = 1 + a1 q^-1 + ... + a_nA q^-nA`` and
  ``B = q^-d B'``, ``B' = b1 q^-1 + ... + b_nB q^-nB``.  ``b`` is given in full, leading zeros
  included, so the one-sample delay of a sampled plant and the extra delay ``d`` are its leading
  zeros: ``len(b) - 1 = nB + d``.
* Controller ``S(q^-1) u(k) = T r(k) - R(q^-1) y(k)``.  With ``integrator=True``,
  ``S = (1 - q^-1) S'``.  T is the scalar ``P(1)/B(1)`` (Landau & Zito's choice when tracking and
  regulation share the dynamics P), so the closed loop ``T B / P`` has unit static gain.
* Minimal-degree solution of ``A S + B R = P``: ``nS = nB + d - 1`` and ``nR = nA - 1``; with the
  integrator, ``A`` is replaced by ``A (1 - q^-1)`` so ``nS' = nB + d - 1``, ``nR = nA``.  P must be
  monic with ``deg P <= nA + nB + d - 1`` (one more with the integrator); the solution is unique
  iff A (times 1 - q^-1) and B are coprime, i.e. iff the Sylvester matrix is non-singular.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RstDesign", "design_rst", "p_from_specs", "poly_from_poles"]


@dataclass(frozen=True)
class RstDesign:
    """Result of :func:`design_rst`.

    Attributes
    ----------
    r, s : ndarray
        Controller polynomials, ascending powers of q^-1; ``s`` includes ``1 - q^-1`` when
        ``integrator`` is True.
    t : ndarray of shape (1,)
        Scalar feed-forward gain ``P(1)/B(1)``, as an array so the three polynomials share a type.
    s_prime : ndarray
        ``S'`` (equal to ``s`` without the integrator).
    a, b, p : ndarray
        Plant and closed-loop polynomials as used (trailing zeros removed).
    residual : float
        ``max |A S + B R - P|`` over all coefficients.
    integrator : bool
    degrees : dict
        ``nA, nB, d, nS, nR, nP`` in Landau & Zito's notation.
    params : dict
        Keyword values used.
    """

    r: np.ndarray
    s: np.ndarray
    t: np.ndarray
    s_prime: np.ndarray
    a: np.ndarray
    b: np.ndarray
    p: np.ndarray
    residual: float
    integrator: bool
    degrees: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("r", "s", "t", "s_prime", "a", "b", "p"):
            arr = getattr(self, name)
            if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"RstDesign.{name} must be a non-empty finite 1-D array")
        if self.t.shape != (1,):
            raise ValueError(f"RstDesign.t must have shape (1,), got {self.t.shape}")
        if not np.isfinite(self.residual):
            raise ValueError("RstDesign.residual is not finite")

    def to_dict(self) -> dict:
        """JSON-ready ``{"r": [...], "s": [...], "t": [...], ...}`` (DESIGN.md section 6)."""
        return {"r": self.r.tolist(), "s": self.s.tolist(), "t": self.t.tolist(),
                "s_prime": self.s_prime.tolist(), "a": self.a.tolist(), "b": self.b.tolist(),
                "p": self.p.tolist(), "residual": float(self.residual),
                "integrator": self.integrator, "degrees": dict(self.degrees),
                "convention": "ascending powers of q^-1; S u = T r - R y; T = P(1)/B(1)"}

    def to_controller(self) -> dict:
        """Return ``{"type": "rst", "r", "s", "t"}`` for :func:`pipeline.replay.replay`."""
        return {"type": "rst", "r": self.r.tolist(), "s": self.s.tolist(), "t": self.t.tolist()}

    def to_text(self) -> str:
        """Plain text, one polynomial per line (what ``fes design rst`` prints)."""
        def fmt(x):
            return " ".join(f"{v:.6g}" for v in x)
        return "\n".join([f"R = {fmt(self.r)}", f"S = {fmt(self.s)}", f"T = {fmt(self.t)}",
                          f"P = {fmt(self.p)}", f"max |AS + BR - P| = {self.residual:.3g}",
                          "# ascending powers of q^-1; S u = T r - R y"])


def _poly(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence of coefficients in ascending "
                         f"powers of q^-1, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite coefficients: {arr.tolist()}")
    nz = np.flatnonzero(arr)
    if nz.size == 0:
        raise ValueError(f"{name} is the zero polynomial")
    return arr[: nz[-1] + 1]


def poly_from_poles(poles) -> np.ndarray:
    """Monic polynomial in q^-1 with the given z-plane roots: ``prod(1 - z_i q^-1)``.

    Parameters
    ----------
    poles : sequence of complex
        Discrete-time poles; complex ones must come in conjugate pairs.

    Returns
    -------
    ndarray
        Real coefficients, ascending powers of q^-1, first coefficient 1.
    """
    poles = np.asarray(poles, dtype=complex).ravel()
    coeffs = np.poly(poles) if poles.size else np.ones(1)
    if np.max(np.abs(np.imag(coeffs))) > 1e-9 * max(1.0, np.max(np.abs(coeffs))):
        raise ValueError(f"poles must be real or come in complex-conjugate pairs, got {poles}")
    return np.real(coeffs).astype(float)


def p_from_specs(settling_s: float, overshoot_pct: float, dt_s: float, *, aux_poles=(),
                 settling_band: float = 0.05) -> np.ndarray:
    """Closed-loop polynomial P from a continuous second-order specification.

    ``zeta = -ln(OS) / sqrt(pi^2 + ln(OS)^2)`` (``zeta = 1`` for no overshoot) and
    ``wn = -ln(settling_band) / (zeta * settling_s)`` (the envelope ``exp(-zeta wn t)`` reaches the
    band at ``settling_s``).  The poles ``s = -zeta wn +/- j wn sqrt(1 - zeta^2)`` are mapped
    exactly, ``z = exp(s dt)``, giving ``1 - 2 e^{-zeta wn dt} cos(wd dt) q^-1 + e^{-2 zeta wn dt}
    q^-2``, then multiplied by ``(1 - alpha q^-1)`` for each auxiliary pole.

    Parameters
    ----------
    settling_s : float
        Settling time, s, > 0.
    overshoot_pct : float
        Step overshoot, percent, in [0, 100).
    dt_s : float
        Sampling period, s, > 0.
    aux_poles : sequence of complex, default ()
        Auxiliary discrete-time poles (z-plane, ``|z| < 1``); complex ones in conjugate pairs.
    settling_band : float, default 0.05
        Settling band as a fraction of the step (0.05 = the project's 5 % settling time).

    Returns
    -------
    ndarray
        Monic P, ascending powers of q^-1.
    """
    for name, v in (("settling_s", settling_s), ("dt_s", dt_s)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0 s, got {v!r}")
    if not (np.isfinite(overshoot_pct) and 0 <= overshoot_pct < 100):
        raise ValueError(f"overshoot_pct must be within [0, 100) percent, got {overshoot_pct!r}")
    if not 0 < settling_band < 1:
        raise ValueError(f"settling_band must be within (0, 1), got {settling_band!r}")
    aux = np.asarray(aux_poles, dtype=complex).ravel()
    if np.any(np.abs(aux) >= 1):
        raise ValueError(f"aux_poles must lie inside the unit circle (|z| < 1), got {aux}")
    if overshoot_pct == 0:
        zeta = 1.0
    else:
        log_os = np.log(overshoot_pct / 100.0)
        zeta = -log_os / np.sqrt(np.pi**2 + log_os**2)
    wn = -np.log(settling_band) / (zeta * settling_s)
    wd = wn * np.sqrt(max(0.0, 1.0 - zeta**2))
    rho = np.exp(-zeta * wn * dt_s)
    dominant = np.array([1.0, -2.0 * rho * np.cos(wd * dt_s), rho**2])
    return np.convolve(dominant, poly_from_poles(aux))


def design_rst(a, b, p, *, integrator: bool = True, singular_rtol: float = 1e-12) -> RstDesign:
    """Solve ``A S + B R = P`` for the minimal-degree RST controller.

    Parameters
    ----------
    a : sequence of float
        Plant denominator, ascending powers of q^-1, ``a[0] == 1``.
    b : sequence of float
        Plant numerator in full (delay as leading zeros), ascending powers of q^-1, ``B(1) != 0``.
    p : sequence of float
        Desired closed-loop polynomial, monic, ascending powers of q^-1 (e.g. from
        :func:`p_from_specs` or :func:`poly_from_poles`).
    integrator : bool, default True
        Impose ``S = (1 - q^-1) S'`` (zero steady-state error to steps and constant disturbances).
    singular_rtol : float, default 1e-12
        The Sylvester matrix counts as singular when its smallest singular value is below
        ``singular_rtol`` times its largest.

    Returns
    -------
    RstDesign

    Raises
    ------
    ValueError
        ``a[0] != 1``; ``p[0] != 1``; ``B(1) == 0``; ``deg P`` above the admissible maximum; or a
        singular Sylvester matrix, i.e. A and B share a common factor.
    """
    a = _poly(a, "a")
    b = _poly(b, "b")
    p = _poly(p, "p")
    if a[0] != 1.0:
        raise ValueError(f"a[0] must be 1 (A monic in q^-1), got a = {a.tolist()}")
    if abs(p[0] - 1.0) > 1e-12:
        raise ValueError(f"p[0] must be 1 (P monic in q^-1), got p = {p.tolist()}")
    if len(b) < 2:
        raise ValueError(f"b must have degree >= 1 in q^-1 (a sampled plant has at least one "
                         f"sample of delay), got b = {b.tolist()}")
    b_at_1 = float(np.sum(b))
    if abs(b_at_1) <= 1e-12 * np.sum(np.abs(b)):
        raise ValueError(f"B(1) = 0 (the plant has a zero at q = 1): T = P(1)/B(1) is undefined "
                         f"and the integrator cannot be placed; b = {b.tolist()}")
    d = max(int(np.flatnonzero(b)[0]) - 1, 0)  # delay beyond the sampling one
    a_used = np.convolve(a, [1.0, -1.0]) if integrator else a
    n_a, n_b_full = len(a_used) - 1, len(b) - 1
    n_s, n_r = n_b_full - 1, n_a - 1
    n = n_a + n_b_full
    if len(p) - 1 > n - 1:
        raise ValueError(f"degree of p is {len(p) - 1} but the minimal-degree solution admits at "
                         f"most nA + nB + d - 1 = {n - 1}" + (" (nA counting the integrator)"
                                                               if integrator else ""))
    sylvester = np.zeros((n, n))
    for j in range(n_s + 1):
        sylvester[j : j + n_a + 1, j] = a_used
    for j in range(n_r + 1):
        sylvester[j : j + n_b_full + 1, n_s + 1 + j] = b
    sv = np.linalg.svd(sylvester, compute_uv=False)
    if sv[-1] <= singular_rtol * sv[0]:
        raise ValueError(
            "A and B share a common factor: the Sylvester matrix is singular (smallest/largest "
            f"singular value {sv[-1] / sv[0]:.2e}); cancel the common factor from a = "
            f"{a.tolist()} and b = {b.tolist()} before designing")
    rhs = np.zeros(n)
    rhs[: len(p)] = p
    x = np.linalg.solve(sylvester, rhs)
    s_prime, r = x[: n_s + 1], x[n_s + 1 :]
    s = np.convolve(s_prime, [1.0, -1.0]) if integrator else s_prime.copy()
    closed = np.zeros(max(len(a) + len(s), len(b) + len(r), len(p)))
    closed[: len(a) + len(s) - 1] += np.convolve(a, s)
    closed[: len(b) + len(r) - 1] += np.convolve(b, r)
    closed[: len(p)] -= p
    degrees = {"nA": len(a) - 1, "nB": n_b_full - d, "d": d,
               "nS": len(s) - 1, "nR": n_r, "nP": len(p) - 1}
    return RstDesign(r=r, s=s, t=np.array([np.sum(p) / b_at_1]), s_prime=s_prime, a=a, b=b,
                     p=p, residual=float(np.max(np.abs(closed))), integrator=bool(integrator),
                     degrees=degrees, params={"integrator": bool(integrator),
                                              "singular_rtol": singular_rtol})

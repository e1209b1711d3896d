"""Frequency-response tuning of the source's PI controller (Souza 2019, corrected eqs. 55 and 58).

Controller (DOMAIN.md section 5)::

    C(s) = Kc (Tc s + 1) / s          Kc = integral gain, Kc*Tc = proportional gain (not ISA)

For a phase margin MF and a gain crossover ``wc`` the loop ``L = C G`` must satisfy
``|L(j wc)| = 1`` and ``arg L(j wc) = MF - 180 deg``. With ``phi = arg G(j wc)`` (the plant's phase,
its dead time included exactly as ``-wc * delay``, no Pade) the PI's two parameters follow::

    Tc = tan(MF - 90 deg - phi) / wc
    Kc = wc / (|G(j wc)| sqrt((wc Tc)^2 + 1))

For ``G = Kp/(Tp s + 1)`` (``phi = -atan(x)``, ``x = wc Tp``) these are the corrected eqs. 55 and
58 of the thesis (the printed eq. 55 lacks the division by wc and the printed eq. 58 has Tc where
Tp belongs; see ``reference/notes/souza2019-methods.md`` section 3.4); with the delay, ``phi``
gains ``-wc * delay`` and the zero supplies the extra lead. Any plant with a frequency response
(first and second order plus delay, :mod:`pipeline.identify.plant`) is designed the same way.

Where the formula's Kc exceeds the cap, the row is solved again at the cap: Kc = kc_max and the
crossover that gives the requested margin (found numerically, the largest below the requested
one), so every row's margin is the one requested. Every row is verified on the frequency response
of the plant with its delay (:func:`loop_margins`: every gain crossover, the phase margin at each,
the gain margin in dB at the first phase crossover); rows whose loop has another crossover with a
lower margin, or a gain margin at or below 0 dB, are excluded with the reason.

``basis="delay_free"`` reproduces the source's method (formulas on the plant without its delay);
the verified margins are still those of the delayed plant, and the table says "delay-free".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import control as ct
import numpy as np
from scipy.optimize import brentq

__all__ = ["PiRow", "PiDesign", "LoopMargins", "design_pi", "design_pi_for", "loop_margins",
           "pi_loop", "time_constant_s", "BASES"]

PM_RANGE_DEG = (45.0, 90.0)
DEFAULT_PM_DEG = tuple(float(v) for v in range(45, 91, 5))
DEFAULT_WC_TP = (1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
BASES = ("delayed", "delay_free")
#: Frequency span searched for crossovers around the requested crossover (decades below, above).
_SPAN_DECADES = (3.0, 2.5)
_GRID_POINTS = 3000


@dataclass(frozen=True)
class LoopMargins:
    """Margins of ``L(s) = C(s) G(s)`` read on its frequency response (delay exact).

    Attributes
    ----------
    pm_deg : float
        Phase margin at the gain crossover where it is smallest, degrees.
    wc_rad_s : float
        That gain crossover, rad/s.
    gm_db : float
        Gain margin at the phase crossover (arg L = -180 deg) where it is smallest, dB
        (``inf`` when the phase never reaches -180 deg in the searched band).
    w180_rad_s : float or None
        That phase crossover, rad/s.
    crossovers_rad_s : tuple of float
        Every gain crossover found, ascending.
    """

    pm_deg: float
    wc_rad_s: float
    gm_db: float
    w180_rad_s: float | None
    crossovers_rad_s: tuple[float, ...]


@dataclass(frozen=True)
class PiRow:
    """One (MF, wc) grid point of the PI tuning table.

    Attributes
    ----------
    pm_deg : float
        Requested phase margin, degrees (on the plant with its delay, unless the design's basis
        is ``"delay_free"``).
    wc_tp : float
        Requested ``x = wc * Tp`` (dimensionless; Tp from :func:`time_constant_s`).
    wc : float
        Requested gain-crossover frequency, rad/s.
    kc : float
        Integral gain used, Vpp/(deg s); ``min(kc_formula, kc_max)``.
    tc : float
        Controller zero time constant, s (zero at ``s = -1/tc``).
    kc_formula : float
        Kc the formula gives at the requested crossover, Vpp/(deg s).
    kc_capped : bool
        True when ``kc_formula > kc_max``: the row is then solved at ``kc = kc_max`` for the
        requested margin at a lower crossover (``wc_check``), or, on the delay-free basis, keeps
        the formula's Tc.
    pm_check_deg : float
        Phase margin of the loop on the plant with its delay, degrees (:func:`loop_margins`).
    wc_check : float
        Gain crossover of that loop, rad/s.
    gm_db : float
        Gain margin of that loop, dB (``inf``: the phase never reaches -180 degrees).
    """

    pm_deg: float
    wc_tp: float
    wc: float
    kc: float
    tc: float
    kc_formula: float
    kc_capped: bool
    pm_check_deg: float
    wc_check: float
    gm_db: float = math.inf

    def to_dict(self) -> dict:
        """Return the row as a dict."""
        return asdict(self)


@dataclass(frozen=True)
class PiDesign:
    """Result of :func:`design_pi`: the tuning table and the values used.

    Attributes
    ----------
    rows : tuple of PiRow
        One row per realisable (pm_deg, wc_tp) pair, phase margin outer, wc_tp inner.
    excluded : tuple of dict
        Grid points without a row (``{"pm_deg", "wc_tp", "reason"}``): the zero would need 90
        degrees of lead or more (a long dead time) or a lag, the cap leaves no crossover with the
        margin, another crossover has a lower margin, or the loop has no gain margin.
    params : dict
        ``kp`` (deg/Vpp), ``tp`` (s), ``delay_s``, ``kc_max``, ``pm_deg``, ``wc_tp``, ``basis``
        and the plant as used.
    """

    rows: tuple[PiRow, ...]
    excluded: tuple[dict, ...] = ()
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        for row in self.rows:
            if not (np.isfinite(row.kc) and row.kc > 0 and np.isfinite(row.tc) and row.tc > 0):
                raise ValueError(f"PI row at MF={row.pm_deg} deg, wc*Tp={row.wc_tp} has a "
                                 f"non-positive or non-finite gain: kc={row.kc}, tc={row.tc}")

    @property
    def basis(self) -> str:
        """``"delayed"`` (designed on the plant with its delay) or ``"delay_free"``."""
        return self.params.get("basis", "delayed")

    @property
    def empty_reason(self) -> str | None:
        """Why the table has no row (every grid point excluded), None when it has rows."""
        if self.rows:
            return None
        if not self.excluded:
            return "the tuning table has no row: its grid is empty"
        first = self.excluded[0]  # the grid's first point (the defaults: its least demanding)
        return (f"the tuning table has no row: all {len(self.excluded)} grid points are "
                f"excluded (MF={first['pm_deg']:g}, wc*Tp={first['wc_tp']:g}: {first['reason']})")

    def to_dict(self) -> dict:
        """JSON-ready ``{"rows": [{"pm_deg", "wc", "kc", "tc", ...}], "excluded", "params"}``."""
        return {"rows": [row.to_dict() for row in self.rows],
                "excluded": [dict(e) for e in self.excluded],
                "params": {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in self.params.items()}}

    def to_text(self) -> str:
        """Plain aligned table, one line per row (what ``fes design pi`` prints)."""
        free = self.basis == "delay_free"
        header = ("pm_deg" + ("_delay_free" if free else ""), "wc_tp", "wc_rad_s", "kc", "tc_s",
                  "capped", "pm_check", "wc_check", "gm_db")
        lines = [[f"{r.pm_deg:g}", f"{r.wc_tp:g}", f"{r.wc:.4f}", f"{r.kc:.4f}", f"{r.tc:.4f}",
                  "yes" if r.kc_capped else "no", f"{r.pm_check_deg:.3f}", f"{r.wc_check:.4f}",
                  f"{r.gm_db:.2f}"]
                 for r in self.rows]
        widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h)
                  for i, h in enumerate(header)]
        out = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
        out += ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in lines]
        p = self.params
        out.append(f"# C(s) = Kc (Tc s + 1)/s on {p['plant_text']}; Kc cap {p['kc_max']}; "
                   + ("designed delay-free (the source's method); " if free else
                      "designed on the plant with its delay; ")
                   + "pm_check, wc_check, gm_db: margins on the plant with its delay")
        out += [f"# excluded MF={e['pm_deg']:g} wc*Tp={e['wc_tp']:g}: {e['reason']}"
                for e in self.excluded]
        return "\n".join(out)


def pi_loop(kp: float, tp: float, kc: float, tc: float) -> ct.TransferFunction:
    """Continuous loop ``L(s) = Kc (Tc s + 1)/s * Kp/(Tp s + 1)`` without dead time."""
    return ct.tf([kc * tc, kc], [1.0, 0.0]) * ct.tf([kp], [tp, 1.0])


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def time_constant_s(plant) -> float:
    """Return the time scale ``Tp`` of the ``wc * Tp`` grid, s.

    First order: its time constant. Second order ``1/(s^2/wn^2 + 2 zeta s/wn + 1)``: ``2 zeta/wn``,
    the time constant of its first-order (Taylor) equivalent ``1/((2 zeta/wn) s + 1)``.
    """
    if hasattr(plant, "tp_s"):
        return float(plant.tp_s)
    if hasattr(plant, "wn_rad_s"):
        return 2.0 * float(plant.zeta) / float(plant.wn_rad_s)
    raise ValueError(f"no time constant for a {type(plant).__name__}: pass time_constant_s")


class _Loop:
    """Frequency response of ``C G`` with the plant's phase unwrapped and the delay exact."""

    def __init__(self, plant, delay_s: float):
        self.plant, self.delay = plant, float(delay_s)

    def rational(self, w):
        """Return the plant's response without its delay, complex."""
        w = np.asarray(w, float)
        return self.plant.frequency_response(w) * np.exp(1j * w * self.plant.delay_s)

    def plant_at(self, w):
        """``|G(jw)|`` and the continuous phase of G (rad), with the dead time ``delay``."""
        w = np.atleast_1d(np.asarray(w, float))
        # the rational part's phase is smooth: unwrap it along a grid from near 0 up to each w
        grid = np.geomspace(1e-6, 1.0, 64)[:, None] * w[None, :]
        phase = np.unwrap(np.angle(self.rational(grid)), axis=0)[-1]
        return np.abs(self.rational(w)), phase - w * self.delay

    def loop(self, w, kc, tc):
        """``L(jw)``, complex."""
        w = np.asarray(w, float)
        return kc * (1.0 + 1j * w * tc) / (1j * w) * self.rational(w) * np.exp(-1j * w * self.delay)


def loop_margins(plant, kc: float, tc: float, *, w_hint: float,
                 delay_s: float | None = None) -> LoopMargins:
    """Phase margin, gain crossover and gain margin of ``Kc (Tc s + 1)/s * G(s)``.

    Read on the frequency response (``plant.frequency_response``, the delay exact): every gain
    crossover in ``[w_hint 10^-3, w_hint 10^2.5]`` (at most the Nyquist frequency ``pi/dt_s`` of
    a discrete plant, an ARX) is bracketed on a log grid and refined with
    Brent's method on ``log |L|``, the phase margin is the smallest over them; the gain margin is
    the smallest ``-20 log10 |L|`` over the phase crossovers (``Im L = 0`` with ``L < 0``).

    Parameters
    ----------
    plant
        Has ``frequency_response(w_rad_s)`` and ``delay_s`` (:mod:`pipeline.identify.plant`).
    kc : float
        Integral gain, Vpp/(deg s).
    tc : float
        Zero time constant, s.
    w_hint : float
        A frequency near the expected crossover, rad/s (sets the searched band).
    delay_s : float, optional
        Dead time to use instead of ``plant.delay_s`` (0: the delay-free loop).

    Returns
    -------
    LoopMargins
    """
    loop = _Loop(plant, plant.delay_s if delay_s is None else delay_s)
    w_hi = w_hint * 10 ** _SPAN_DECADES[1]
    dt_s = getattr(plant, "dt_s", None)
    if dt_s:  # a discrete model (ARX): its response repeats beyond the Nyquist frequency
        w_hi = min(w_hi, 0.999 * math.pi / dt_s)
    w = np.geomspace(min(w_hint * 10 ** -_SPAN_DECADES[0], 0.1 * w_hi), w_hi, _GRID_POINTS)
    lw = loop.loop(w, kc, tc)
    # continuous phase along the grid, anchored at the integrator's -90 deg at low frequency
    phase = np.unwrap(np.angle(lw))
    phase -= 2 * np.pi * np.round((phase[0] + np.pi / 2) / (2 * np.pi))
    log_mag = np.log(np.abs(lw))
    crossings = []
    for i in np.flatnonzero(np.sign(log_mag[:-1]) != np.sign(log_mag[1:])):
        wc = brentq(lambda v: math.log(abs(loop.loop(v, kc, tc))), w[i], w[i + 1],
                    xtol=1e-15, rtol=4 * np.finfo(float).eps)
        pm = math.degrees(_branch(np.angle(loop.loop(wc, kc, tc)), phase[i])) + 180.0
        crossings.append((pm, wc))
    if not crossings:
        raise ValueError("|L(jw)| never crosses 1 in the searched band: no gain crossover")
    pm, wc = min(crossings)
    gm, w180 = math.inf, None
    turns = np.floor((phase + np.pi) / (2 * np.pi))  # integer steps at arg L = -180 - k 360
    for i in np.flatnonzero(turns[:-1] != turns[1:]):
        wp = brentq(lambda v: loop.loop(v, kc, tc).imag, w[i], w[i + 1], xtol=1e-15,
                    rtol=4 * np.finfo(float).eps)
        g = -20.0 * math.log10(abs(loop.loop(wp, kc, tc)))
        if g < gm:
            gm, w180 = g, wp
    return LoopMargins(pm_deg=pm, wc_rad_s=wc, gm_db=gm, w180_rad_s=w180,
                       crossovers_rad_s=tuple(sorted(c[1] for c in crossings)))


def _branch(angle: float, near: float) -> float:
    """``angle`` plus the multiple of 2 pi that brings it nearest ``near`` (rad)."""
    return float(angle + 2 * np.pi * np.round((near - angle) / (2 * np.pi)))


def _formula(loop: _Loop, mf_deg: float, wc):
    """``(Tc, Kc, lead)`` giving margin ``mf_deg`` at crossover(s) ``wc``.

    ``lead = MF - 90 deg - arg G(j wc)`` is the phase the zero must supply; Tc and Kc are NaN
    where it is not within (0, 90) degrees. Scalars in, floats out; arrays in, arrays out.
    """
    mag, phase = loop.plant_at(wc)
    w = np.atleast_1d(np.asarray(wc, float))
    lead = math.radians(mf_deg - 90.0) - phase
    ok = (lead > 0.0) & (lead < math.pi / 2)
    tc = np.where(ok, np.tan(np.where(ok, lead, 0.5)) / w, np.nan)
    kc = np.where(ok, w / (mag * np.sqrt((w * tc) ** 2 + 1.0)), np.nan)
    if np.ndim(wc) == 0:
        return float(tc[0]), float(kc[0]), float(lead[0])
    return tc, kc, lead


def _at_cap(loop: _Loop, mf_deg: float, wc_max: float, kc_max: float):
    """Return the largest crossover below ``wc_max`` where Kc = kc_max gives ``mf_deg``."""
    w = np.geomspace(wc_max * 1e-3, wc_max, 600)
    excess = np.log(kc_max / _formula(loop, mf_deg, w)[1])  # > 0: the cap is above the formula
    ok = np.isfinite(excess[:-1]) & np.isfinite(excess[1:])
    hits = np.flatnonzero(ok & (excess[:-1] >= 0) & (excess[1:] < 0))
    if hits.size == 0:
        return None
    i = hits[-1]
    return brentq(lambda v: math.log(kc_max / _formula(loop, mf_deg, v)[1]), w[i], w[i + 1],
                  xtol=1e-15, rtol=4 * np.finfo(float).eps)


def design_pi_for(plant, *, pm_deg=DEFAULT_PM_DEG, wc_tp=DEFAULT_WC_TP,
                  kc_max: float | None = 4.0, basis: str = "delayed",
                  time_constant: float | None = None) -> PiDesign:
    """Tune ``C(s) = Kc (Tc s + 1)/s`` on any plant with a frequency response.

    Parameters
    ----------
    plant : FirstOrderPlant or SecondOrderPlant
        From :mod:`pipeline.identify.plant` (anything with ``frequency_response`` and
        ``delay_s``, gain in deg/Vpp > 0 at low frequency).
    pm_deg : sequence of float, default 45, 50, ..., 90
        Requested phase margins, degrees, each within [45, 90] (the source's range).
    wc_tp : sequence of float, default 1.5, 2.0, ..., 4.0
        Requested crossovers as ``x = wc * Tp``, each > 0.
    kc_max : float or None, default 4.0
        Safety cap on Kc (the source's limit); None for no cap.
    basis : {"delayed", "delay_free"}, default "delayed"
        Design on the plant with its delay, or without it (the source's method).
    time_constant : float, optional
        ``Tp`` of the grid, s (default :func:`time_constant_s`).

    Returns
    -------
    PiDesign
        Every row's margins verified with :func:`loop_margins` on the plant with its delay.
    """
    if basis not in BASES:
        raise ValueError(f"basis must be one of {BASES}, got {basis!r}")
    if kc_max is not None:
        kc_max = _check_positive("kc_max", kc_max)
    tp = _check_positive("tp (s)", time_constant_s(plant) if time_constant is None
                         else time_constant)
    pms = tuple(float(v) for v in np.atleast_1d(pm_deg))
    bad = [v for v in pms if not (PM_RANGE_DEG[0] <= v <= PM_RANGE_DEG[1])]
    if not pms or bad:
        raise ValueError(f"pm_deg must be phase margins within [45, 90] degrees, got {list(pms)}")
    xs = tuple(float(v) for v in np.atleast_1d(wc_tp))
    if not xs or any(not (np.isfinite(v) and v > 0) for v in xs):
        raise ValueError(f"wc_tp (wc*Tp) values must be finite and > 0, got {list(xs)}")
    design_loop = _Loop(plant, plant.delay_s if basis == "delayed" else 0.0)
    rows, excluded = [], []
    for mf in pms:
        for x in xs:
            row, reason = _row(plant, design_loop, mf, x, x / tp, kc_max, basis)
            same = next((r for r in rows if row is not None and row.kc_capped and r.kc_capped
                         and math.isclose(r.tc, row.tc, rel_tol=1e-9)), None)
            if same is not None:
                row, reason = None, (f"Kc = {row.kc_formula:.3g} exceeds the cap; at the cap "
                                     f"this margin is the row MF={same.pm_deg:g}, "
                                     f"wc*Tp={same.wc_tp:g}")
            if row is None:
                excluded.append({"pm_deg": mf, "wc_tp": x, "reason": reason})
            else:
                rows.append(row)
    params = {"kc_max": kc_max, "pm_deg": pms, "wc_tp": xs, "basis": basis, "tp_grid_s": tp,
              "delay_s": float(plant.delay_s), "plant": _plant_dict(plant),
              "plant_text": _plant_text(plant), "controller": "C(s) = Kc (Tc s + 1)/s",
              "margins": "on the plant with its delay (exact e^{-j w delay}, no Pade)"}
    return PiDesign(rows=tuple(rows), excluded=tuple(excluded), params=params)


def _row(plant, design_loop: _Loop, mf: float, x: float, wc: float, kc_max, basis: str):
    """One table row, or ``(None, reason)``."""
    tc, kc_formula, lead = _formula(design_loop, mf, wc)
    if not math.isfinite(tc):
        return None, (f"the zero would need {math.degrees(lead):.1f} deg of phase lead "
                      "(realisable range 0-90)")
    capped = bool(kc_max is not None and kc_formula > kc_max)
    kc, w_design = kc_formula, wc
    if capped:
        kc = kc_max
        if basis == "delayed":
            w_design = _at_cap(design_loop, mf, wc, kc_max)
            if w_design is None:
                return None, (f"Kc = {kc_formula:.3g} exceeds the cap {kc_max:g} and no lower "
                              f"crossover gives {mf:g} deg at the cap")
            tc = _formula(design_loop, mf, w_design)[0]
    m = loop_margins(plant, kc, tc, w_hint=w_design)
    if basis == "delayed" and abs(m.wc_rad_s - w_design) > 1e-6 * max(w_design, 1.0):
        return None, (f"another gain crossover ({m.wc_rad_s:.4g} rad/s) has a lower phase "
                      f"margin ({m.pm_deg:.1f} deg) than the design's")
    if not m.gm_db > 0:
        return None, f"gain margin {m.gm_db:.2f} dB: the loop is unstable"
    return PiRow(pm_deg=mf, wc_tp=x, wc=float(wc), kc=float(kc), tc=float(tc),
                 kc_formula=float(kc_formula), kc_capped=capped, pm_check_deg=float(m.pm_deg),
                 wc_check=float(m.wc_rad_s), gm_db=float(m.gm_db)), None


def _plant_dict(plant) -> dict:
    return {"model": getattr(plant, "kind", type(plant).__name__),
            **{k: float(v) for k, v in getattr(plant, "values", {}).items()}}


def _plant_text(plant) -> str:
    d = _plant_dict(plant)
    if d["model"] == "first_order":
        return (f"G(s) = {d['kp_deg_per_v']:g} e^(-{d['delay_s']:g} s)/({d['tp_s']:g} s + 1)")
    if d["model"] == "second_order":
        return (f"G(s) = {d['kp_deg_per_v']:g} e^(-{d['delay_s']:g} s)/(s^2/{d['wn_rad_s']:g}^2"
                f" + 2 {d['zeta']:g} s/{d['wn_rad_s']:g} + 1)")
    return d["model"]


def design_pi(kp: float, tp: float, *, pm_deg=DEFAULT_PM_DEG, wc_tp=DEFAULT_WC_TP,
              kc_max: float | None = 4.0, delay_s: float = 0.0,
              basis: str = "delayed") -> PiDesign:
    """Tune ``C(s) = Kc (Tc s + 1)/s`` for a first-order plant over a (phase margin, wc*Tp) grid.

    Parameters
    ----------
    kp : float
        Plant static gain, deg/Vpp, > 0 (the stimulator can only extend the knee).
    tp : float
        Plant time constant, s, > 0.
    pm_deg : sequence of float, default 45, 50, ..., 90
        Requested phase margins, degrees, each within [45, 90] (the source's range).
    wc_tp : sequence of float, default 1.5, 2.0, ..., 4.0
        Requested ``x = wc * Tp``, each > 0; the source sweeps 1.5 to 4.
    kc_max : float or None, default 4.0
        Safety cap on Kc (the source's limit); None for no cap. A row whose formula gives more is
        solved at ``kc = kc_max`` for the requested margin (lower crossover).
    delay_s : float, default 0.0
        Plant dead time, s. 0 reproduces the source's method.
    basis : {"delayed", "delay_free"}, default "delayed"
        ``"delay_free"`` applies the source's formulas to ``Kp/(Tp s + 1)`` and reports the
        margins that loop has on the delayed plant.

    Returns
    -------
    PiDesign
        See :func:`design_pi_for`.

    Raises
    ------
    ValueError
        A phase margin outside [45, 90] degrees, a non-positive ``kp``, ``tp``, ``wc_tp`` or
        ``kc_max``, or a negative ``delay_s``; the message names the parameter.
    """
    from pipeline.identify.plant import FirstOrderPlant

    kp = _check_positive("kp (deg/Vpp)", kp)
    tp = _check_positive("tp (s)", tp)
    delay_s = float(delay_s)
    if not (np.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay_s must be a finite number >= 0 s, got {delay_s!r}")
    design = design_pi_for(FirstOrderPlant(kp, tp, delay_s), pm_deg=pm_deg, wc_tp=wc_tp,
                           kc_max=kc_max, basis=basis, time_constant=tp)
    return PiDesign(rows=design.rows, excluded=design.excluded,
                    params={"kp": kp, "tp": tp, **design.params})

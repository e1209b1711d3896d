"""Frequency-response tuning of the source's PI controller (Souza 2019, corrected eqs. 55 and 58).

Controller (DOMAIN.md section 5)::

    C(s) = Kc (Tc s + 1) / s          Kc = integral gain, Kc*Tc = proportional gain (not ISA)

Plant: first order plus optional dead time ``G(s) = Kp e^{-theta s} / (Tp s + 1)``.  For a phase
margin MF and a gain crossover ``wc = x / Tp`` the loop ``L = C G`` satisfies ``|L(j wc)| = 1`` and
``arg L(j wc) = MF - 180 deg`` when::

    Tc = tan(MF - 90 deg + atan(x) + wc*theta) / wc
    Kc = wc sqrt(x^2 + 1) / (|Kp| sqrt((wc Tc)^2 + 1))

With ``theta = 0`` these are the corrected eqs. 55 and 58 of the thesis (the printed eq. 55 lacks the
division by wc and the printed eq. 58 has Tc where Tp belongs; see
``reference/notes/souza2019-methods.md`` section 3.4).  The dead-time term is this project's
extension: the controller zero supplies the extra phase lead the delay takes away.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import control as ct
import numpy as np

__all__ = ["PiRow", "PiDesign", "design_pi", "pi_loop"]

PM_RANGE_DEG = (45.0, 90.0)
DEFAULT_PM_DEG = tuple(float(v) for v in range(45, 91, 5))
DEFAULT_WC_TP = (1.5, 2.0, 2.5, 3.0, 3.5, 4.0)


@dataclass(frozen=True)
class PiRow:
    """One (MF, wc) grid point of the PI tuning table.

    Attributes
    ----------
    pm_deg : float
        Requested phase margin, degrees.
    wc_tp : float
        Requested ``x = wc * Tp`` (dimensionless).
    wc : float
        Requested gain-crossover frequency, rad/s.
    kc : float
        Integral gain used, Vpp/(deg s); equals ``min(kc_formula, kc_max)``.
    tc : float
        Controller zero time constant, s (zero at ``s = -1/tc``).
    kc_formula : float
        Kc given by the tuning formula before the cap, Vpp/(deg s).
    kc_capped : bool
        True when ``kc_formula > kc_max`` so that ``kc = kc_max``; the row then keeps Tc and its
        verified margin and crossover are those of the capped loop (lower crossover, other margin).
    pm_check_deg : float
        Phase margin of the continuous loop with ``kc``, from ``control.stability_margins``
        (dead time subtracted as ``wc_check * delay`` exactly), degrees.
    wc_check : float
        Gain-crossover frequency of that loop from ``control.stability_margins``, rad/s.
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

    def to_dict(self) -> dict:
        """Return the row as a dict."""
        return asdict(self)


@dataclass(frozen=True)
class PiDesign:
    """Result of :func:`design_pi`: the tuning table and the values used.

    Attributes
    ----------
    rows : tuple of PiRow
        One row per feasible (pm_deg, wc_tp) pair, phase margin outer, wc_tp inner.
    excluded : tuple of dict
        Grid points with no realisable controller (``{"pm_deg", "wc_tp", "reason"}``): the zero
        would need 90 degrees of lead or more (a long dead time) or a lag (``wc_tp`` below
        ``tan(90 deg - MF)``, never on the source's grid).
    params : dict
        ``kp`` (deg/Vpp), ``tp`` (s), ``delay_s``, ``kc_max``, ``pm_deg``, ``wc_tp`` as used.
    """

    rows: tuple[PiRow, ...]
    excluded: tuple[dict, ...] = ()
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        for row in self.rows:
            if not (np.isfinite(row.kc) and row.kc > 0 and np.isfinite(row.tc) and row.tc > 0):
                raise ValueError(f"PI row at MF={row.pm_deg} deg, wc*Tp={row.wc_tp} has a "
                                 f"non-positive or non-finite gain: kc={row.kc}, tc={row.tc}")

    def to_dict(self) -> dict:
        """JSON-ready ``{"rows": [{"pm_deg", "wc", "kc", "tc", ...}], "excluded", "params"}``."""
        return {"rows": [row.to_dict() for row in self.rows],
                "excluded": [dict(e) for e in self.excluded],
                "params": {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in self.params.items()}}

    def to_text(self) -> str:
        """Plain aligned table, one line per row (what ``fes design pi`` prints)."""
        header = ("pm_deg", "wc_tp", "wc_rad_s", "kc", "tc_s", "capped", "pm_check", "wc_check")
        lines = [[f"{r.pm_deg:g}", f"{r.wc_tp:g}", f"{r.wc:.4f}", f"{r.kc:.4f}", f"{r.tc:.4f}",
                  "yes" if r.kc_capped else "no", f"{r.pm_check_deg:.3f}", f"{r.wc_check:.4f}"]
                 for r in self.rows]
        widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h)
                  for i, h in enumerate(header)]
        out = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
        out += ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in lines]
        p = self.params
        out.append(f"# C(s) = Kc (Tc s + 1)/s on G(s) = {p['kp']:g} e^(-{p['delay_s']:g} s)"
                   f"/({p['tp']:g} s + 1); Kc cap {p['kc_max']}")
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


def design_pi(kp: float, tp: float, *, pm_deg=DEFAULT_PM_DEG, wc_tp=DEFAULT_WC_TP,
              kc_max: float | None = 4.0, delay_s: float = 0.0) -> PiDesign:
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
        Safety cap on Kc (the source's limit); None for no cap.  A row whose formula gives more keeps
        ``kc = kc_max`` and the formula's Tc, and reports the margin that capped loop actually has.
    delay_s : float, default 0.0
        Plant dead time, s.  0 reproduces the source's method; > 0 adds ``wc * delay`` of lead to
        the zero so the requested margin holds on the delayed plant.

    Returns
    -------
    PiDesign
        Every row verified with ``control.stability_margins`` on the continuous loop (the dead time
        does not change ``|L|``, so its phase ``wc_check * delay`` is subtracted exactly).

    Raises
    ------
    ValueError
        A phase margin outside [45, 90] degrees, a non-positive ``kp``, ``tp``, ``wc_tp`` or
        ``kc_max``, or a negative ``delay_s``; the message names the parameter.
    """
    kp = _check_positive("kp (deg/Vpp)", kp)
    tp = _check_positive("tp (s)", tp)
    if kc_max is not None:
        kc_max = _check_positive("kc_max", kc_max)
    delay_s = float(delay_s)
    if not (np.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay_s must be a finite number >= 0 s, got {delay_s!r}")
    pms = tuple(float(v) for v in np.atleast_1d(pm_deg))
    bad = [v for v in pms if not (PM_RANGE_DEG[0] <= v <= PM_RANGE_DEG[1])]
    if not pms or bad:
        raise ValueError(f"pm_deg must be phase margins within [45, 90] degrees, got {list(pms)}")
    xs = tuple(float(v) for v in np.atleast_1d(wc_tp))
    if not xs or any(not (np.isfinite(v) and v > 0) for v in xs):
        raise ValueError(f"wc_tp (wc*Tp) values must be finite and > 0, got {list(xs)}")

    rows, excluded = [], []
    for mf in pms:
        for x in xs:
            wc = x / tp
            zero_phase = np.radians(mf - 90.0) + np.arctan(x) + wc * delay_s
            if not 0.0 < zero_phase < np.pi / 2:
                excluded.append({"pm_deg": mf, "wc_tp": x, "reason": (
                    f"the zero would need {np.degrees(zero_phase):.1f} deg of phase lead "
                    "(realisable range 0-90)")})
                continue
            wtc = np.tan(zero_phase)
            tc = wtc / wc
            kc_formula = wc * np.sqrt(x**2 + 1.0) / (kp * np.sqrt(wtc**2 + 1.0))
            capped = bool(kc_max is not None and kc_formula > kc_max)
            kc = kc_max if capped else kc_formula
            _, pm0, _, _, wgc, _ = ct.stability_margins(pi_loop(kp, tp, kc, tc))
            rows.append(PiRow(pm_deg=mf, wc_tp=x, wc=float(wc), kc=float(kc), tc=float(tc),
                              kc_formula=float(kc_formula), kc_capped=bool(capped),
                              pm_check_deg=float(pm0 - np.degrees(wgc * delay_s)),
                              wc_check=float(wgc)))
    params = {"kp": kp, "tp": tp, "delay_s": delay_s, "kc_max": kc_max, "pm_deg": pms,
              "wc_tp": xs, "controller": "C(s) = Kc (Tc s + 1)/s"}
    return PiDesign(rows=tuple(rows), excluded=tuple(excluded), params=params)

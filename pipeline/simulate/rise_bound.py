"""The voltage rise a control law allows a trial that stays settled, and the source rows it rules out.

Summed from the row of the first passage (PPM) to the last stimulated row, the incremental law
of :func:`pipeline.simulate.stimulator.law_increment` telescopes, whatever the leg. With the
set-point constant after the step, ``e = r - y`` and ``y(PPM) = r``:

    u(end) - u(PPM) = ki * integral_{PPM}^{end} e dt + kp * e(end)        (trapezoidal integral)

(the set-point weight b drops out: it only acts on the step). A trial that stays settled from the
source's TA on stays within the band, ``|e| <= band = SETTLING_BAND * target``, from
``max(TA, PPM)`` to the end (the source's TA is the start of a stay in the band, which a late
oscillation may end, docs/simulation.md "Which overshoot and settling"; the rows the bound rules
out, tests 20-22, have no late oscillation in the source's notes); between PPM and TA (where
TA > PPM: an overshoot that leaves the band first) its error is at most ``undershoot_deg``, the
depth below the target it may reach.
So its command can rise by at most

    rise_max = ki * (undershoot_deg * (max(TA, PPM) - PPM) + band * (end - max(TA, PPM)))
               + kp * band                                               (Vpp)

and a source row whose voltage rise ΔV (read as ``skin`` times the command) exceeds it cannot
have been settled under that law. ``undershoot_deg`` = the target (the angle stays above rest)
makes the bound hold for any trajectory; the ``"overshoot"`` reading (the undershoot no deeper
than the first-peak overshoot UM, or the band) is the likelier, tighter one. The stimulator's
clip only lowers the output's rise below the command's (the clip has slope at most 1), so the
bound holds for the output too once the start ramp is over (the rows it rules out reach the
target 11-14 s after onset). Kc and Tc are read in the twin's units (Vpp/deg, s), as
:func:`pipeline.simulate.stimulator.law_gains` reads them: the source does not pin the units of
its command down (``souza2019-methods.md`` section 3.2), and a command scale g > 1 between its
law and the electrode would multiply every bound by g.

What it finds (docs/simulation.md, "What the voltage rise says about the law"): under the ISA
form tests 20, 21 and 22 rose by more than a settled trial can (10-19 Vpp against bounds of
5.0-12.1), whichever undershoot and whichever skin reading; under the printed I-P law and the
error-based PI, whose integral gain is Kc and not Kc / Tc, every row is consistent.

``python -m pipeline.simulate.rise_bound [--laws ...] [--skin S] [--undershoot target|overshoot]``
prints the table.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

from pipeline.simulate.calibrate import SETTLING_BAND, SKIN_MEAN, SourceTrial, source_trials
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains

__all__ = ["UNDERSHOOT_READINGS", "settled_rise_bound_vpp", "band_needed", "RiseCheck",
           "rise_consistency", "main"]

#: Readings of how deep below the target a trial may fall between its first passage and its
#: settling time: "target" (to rest: the bound holds for any trajectory) or "overshoot" (no
#: deeper than its first-peak overshoot UM, or the band where UM is smaller).
UNDERSHOOT_READINGS = ("target", "overshoot")


def _refuse(bad, message) -> None:
    """Raise ValueError(``message(i)``) if any of ``bad``, ``i`` the first such index (None: a scalar).

    The message names that one element, so that an array's refusal stays one line.
    """
    bad = np.asarray(bad)
    if bad.any():
        at = np.unravel_index(np.argmax(bad), bad.shape) if bad.ndim else None
        raise ValueError(message(None if at is None else tuple(int(j) for j in at)))


def _bound_terms(kc, tc, law: str, target_deg, ppm_s, settling_s, stim_s, undershoot_deg):
    """Return the bound's inputs checked and broadcast: ``ki, kp, target, under, ppm, t_in, end``."""
    if law not in CONTROL_LAWS:
        raise ValueError(f"law must be one of {CONTROL_LAWS}, got {law!r}")
    under = target_deg if undershoot_deg is None else undershoot_deg
    kc, tc, target, ppm, ta, end, under = np.broadcast_arrays(*(
        np.asarray(v, float) for v in (kc, tc, target_deg, ppm_s, settling_s, stim_s, under)))

    def at(i):
        return "" if i is None else f" at index {i[0] if len(i) == 1 else i}"

    def value(a, i):
        return f"{(a if i is None else a[i]):g}"

    # a NaN passes (a trial with no first passage or settling time has no bound: NaN)
    _refuse(kc <= 0, lambda i: f"kc must be > 0, got {value(kc, i)}{at(i)}")
    _refuse(tc <= 0, lambda i: f"tc must be > 0, got {value(tc, i)}{at(i)}")
    _refuse(target <= 0, lambda i: f"target_deg must be > 0, got {value(target, i)}{at(i)}")
    _refuse(end < ppm, lambda i: f"stim_s {value(end, i)} ends before the first passage "
                                 f"{value(ppm, i)}{at(i)}")
    # settled after the end, the trial is not in the band at the end: the kp term's bound fails
    _refuse(ta > end, lambda i: f"settling_s {value(ta, i)} settles after the end of "
                                f"stimulation {value(end, i)}{at(i)}")
    _refuse(under < 0, lambda i: f"undershoot_deg must be >= 0, got {value(under, i)}{at(i)}")
    ki, kp, _b = law_gains(kc, tc, law)
    return ki, kp, target, under, ppm, np.maximum(ta, ppm), end


def _scalar_or_array(out):
    return float(out) if np.ndim(out) == 0 else out


def settled_rise_bound_vpp(kc, tc, law: str, target_deg, ppm_s, settling_s, stim_s, *,
                           undershoot_deg=None, band: float = SETTLING_BAND):
    """Largest command rise from the first passage to the end of a trial that stays settled, Vpp.

    Parameters
    ----------
    kc, tc : float or ndarray
        The source's controller settings (Kc Vpp/deg, Tc s, both > 0), read by ``law``
        (:func:`pipeline.simulate.stimulator.law_gains`).
    law : {"ip", "pi", "isa"}
        Control law.
    target_deg : float or ndarray
        Target above rest, degrees (> 0).
    ppm_s, settling_s, stim_s : float or ndarray
        First passage, settling time (the start of a stay in the band that lasts to ``stim_s``,
        the source's TA read as such) and stimulated duration, s from onset; ``settling_s`` may
        be before ``ppm_s`` (the band entered from below).
    undershoot_deg : float or ndarray, optional
        How far below the target the angle may fall between PPM and the settling time, degrees
        (>= 0); default the target (down to rest).
    band : float
        Half-width of the settling band as a fraction of the target (source: 5 %).

    Returns
    -------
    float or ndarray
        ``ki * (undershoot * (t_in - PPM) + band * target * (end - t_in)) + kp * band * target``
        with ``t_in = max(TA, PPM)`` (module docstring); NaN where ``ppm_s`` or ``settling_s``
        is (a trial that never settled has no such bound). Inputs broadcast; a refusal names
        the first element at fault.
    """
    if not band > 0:
        raise ValueError(f"band must be > 0, got {band}")
    ki, kp, target, under, ppm, t_in, end = _bound_terms(
        kc, tc, law, target_deg, ppm_s, settling_s, stim_s, undershoot_deg)
    half = band * target
    return _scalar_or_array(ki * (under * (t_in - ppm) + half * (end - t_in)) + kp * half)


def band_needed(rise_vpp, kc, tc, law: str, target_deg, ppm_s, settling_s, stim_s, *,
                undershoot_deg=None):
    """Smallest band (fraction of the target) at which ``rise_vpp`` is consistent with settling.

    Solves :func:`settled_rise_bound_vpp` = ``rise_vpp`` for the band, the undershoot held
    fixed (default the target); 0 when the undershoot alone allows the rise. Takes, refuses
    and broadcasts the inputs as :func:`settled_rise_bound_vpp` does.
    """
    ki, kp, target, under, ppm, t_in, end = _bound_terms(
        kc, tc, law, target_deg, ppm_s, settling_s, stim_s, undershoot_deg)
    rest = np.asarray(rise_vpp, float) - ki * under * (t_in - ppm)
    return _scalar_or_array(np.maximum(rest / (target * (ki * (end - t_in) + kp)), 0.0))


@dataclass(frozen=True)
class RiseCheck:
    """One source row under one law: its command rise against the settled bound.

    Attributes
    ----------
    test : int
        Source test number.
    law : str
        Control law.
    rise_vpp : float
        The command rise the source's ΔV implies, ``delta_v / skin``, Vpp.
    bound_vpp : float
        :func:`settled_rise_bound_vpp` under the reading's undershoot.
    band_needed : float
        :func:`band_needed`: the band (fraction of the target) that would make the row consistent.
    """

    test: int
    law: str
    rise_vpp: float
    bound_vpp: float
    band_needed: float

    @property
    def consistent(self) -> bool:
        """Whether the row's rise is within the bound."""
        return self.rise_vpp <= self.bound_vpp


def _undershoot(trial: SourceTrial, reading: str, band: float) -> float:
    if reading == "target":
        return trial.target_deg
    um = trial.source["overshoot_first_peak_deg"]
    return max(um if math.isfinite(um) else 0.0, band * trial.target_deg)


def rise_consistency(trials: list[SourceTrial] | None = None, laws=CONTROL_LAWS, *,
                     skin: float = SKIN_MEAN, undershoot: str = "target",
                     band: float = SETTLING_BAND) -> list[RiseCheck]:
    """Check every source row with a settling time and a voltage rise under each law.

    Parameters
    ----------
    trials : list of SourceTrial, optional
        Default :func:`pipeline.simulate.calibrate.source_trials`.
    laws : sequence of str
        Control laws.
    skin : float
        Electrode volts per command Vpp (the twin's mean skin scale; 1.0 reads ΔV as the command).
    undershoot : {"target", "overshoot"}
        :data:`UNDERSHOOT_READINGS`.
    band : float
        Settling band, fraction of the target.

    Returns
    -------
    list of RiseCheck
        One per (law, row), in law then test order.
    """
    if undershoot not in UNDERSHOOT_READINGS:
        raise ValueError(f"undershoot must be one of {UNDERSHOOT_READINGS}, got {undershoot!r}")
    if not skin > 0:
        raise ValueError(f"skin must be > 0, got {skin}")
    rows = trials if trials is not None else source_trials()
    out = []
    for law in laws:
        for t in rows:
            s = t.source
            if not (math.isfinite(s["settling_held_s"]) and math.isfinite(s["delta_v_vpp"])):
                continue
            under = _undershoot(t, undershoot, band)
            args = (t.kc, t.tc, law, t.target_deg, s["ppm_s"], s["settling_held_s"], t.stim_s)
            rise = s["delta_v_vpp"] / skin
            out.append(RiseCheck(t.test, law, rise,
                                 settled_rise_bound_vpp(*args, undershoot_deg=under, band=band),
                                 band_needed(rise, *args, undershoot_deg=under)))
    return out


def main(argv=None) -> int:
    """Print the rows each law rules out (``python -m pipeline.simulate.rise_bound``)."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate.rise_bound",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--laws", nargs="+", choices=CONTROL_LAWS, default=list(CONTROL_LAWS))
    ap.add_argument("--skin", type=float, default=SKIN_MEAN,
                    help=f"electrode volts per command Vpp (default the twin's {SKIN_MEAN}; "
                         "1 reads the source's ΔV as the command)")
    ap.add_argument("--undershoot", choices=UNDERSHOOT_READINGS, default="target",
                    help="how deep below the target a trial may fall before it settles: to rest "
                         "(any trajectory, the default) or no deeper than its overshoot UM")
    args = ap.parse_args(argv)
    try:
        checks = rise_consistency(laws=args.laws, skin=args.skin, undershoot=args.undershoot)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"Rows whose voltage rise exceeds what a settled trial allows (skin {args.skin:g}, "
          f"undershoot to {args.undershoot}, band {SETTLING_BAND:.0%}):\n")
    print("| law | rows checked | inconsistent | test: rise / bound Vpp (band needed) |\n"
          "|---|---|---|---|")
    for law in args.laws:
        mine = [c for c in checks if c.law == law]
        bad = [c for c in mine if not c.consistent]
        cells = "; ".join(f"{c.test}: {c.rise_vpp:.1f} / {c.bound_vpp:.1f} "
                          f"({c.band_needed:.1%})" for c in bad) or "-"
        print(f"| {law} | {len(mine)} | {len(bad)} | {cells} |")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The identification section of a volunteer report: tables built from one ``analysis.json``.

Pure and read-only: :func:`identification_tables` takes a session's document (dict) and returns
the tables the report renders (``{"headers", "rows", "notes", "caption"}``, cells
``{"text", "note", "cls"}``: the report's table shape), computing nothing but formatting:

1. **Session plant**: the class chosen by held-back trials and why (every class's mean held-back
   simulation fit and its fit on each held-back trial), and the chosen plant's parameters with
   their standard errors;
2. **Drift**: the gain trend per minute of stimulation with its 95 % interval, and each trial's
   own gain and delay with SEs;
3. **Delay-true ARX** per trial: nk beside ``arx_delay_s = (nk - 1) dt``, the orders, the
   simulation fit on the validation trial, and the **one-step** prediction fit labelled as such.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["build_identification", "identification_tables"]

_DASH = "—"
_CLASS_NAMES = {"first_order": "first order + delay", "second_order": "second order + delay",
                "third_order": "activation + second order + delay",
                "arx": "ARX", "hammerstein": "Hammerstein (threshold + linear)",
                "recruitment": "recruitment curve (threshold to saturation) + linear"}
# (parameter, label, digits) of the plant table; a parameter a class lacks is skipped.
_PARAMS = (("kp_deg_per_v", "gain K (deg/Vpp)", 4), ("tp_s", "time constant T (s)", 3),
           ("wn_rad_s", "natural frequency ωn (rad/s)", 3), ("zeta", "damping ζ", 3),
           ("delay_s", "delay θ (s)", 3), ("threshold_vpp", "threshold (Vpp)", 1),
           ("dc_gain_deg_per_v", "DC gain (deg/Vpp)", 4))


def _se_key(name: str) -> str:
    for unit in ("_deg_per_v", "_rad_s", "_vpp", "_s"):
        if name.endswith(unit):
            return name[: -len(unit)] + "_se" + unit
    return name + "_se"


class _Notes:
    def __init__(self):
        self.items: list[str] = []

    def cell(self, value, reason: str | None = None, digits: int = 2) -> dict:
        missing = value is None or (isinstance(value, float) and not math.isfinite(value))
        if missing:
            note = None
            if reason:
                if reason not in self.items:
                    self.items.append(reason)
                note = self.items.index(reason) + 1
            return {"text": _DASH, "note": note, "cls": "num na"}
        text = f"{value:.{digits}f}" if isinstance(value, (int, float)) else str(value)
        return {"text": text, "note": None, "cls": "num"}


def _text(value) -> dict:
    return {"text": _DASH if value is None else str(value), "note": None, "cls": "text"}


def _pm(value, se, digits: int) -> dict:
    if value is None:
        return _text(None)
    return _text(f"{value:.{digits}f}" if se is None else f"{value:.{digits}f} ± {se:.{digits}f}")


def _table(headers, rows, notes: _Notes, caption: str) -> dict:
    return {"headers": list(headers), "rows": rows, "notes": notes.items, "caption": caption,
            "row_classes": [""] * len(rows)}


def _class_table(sp: Mapping) -> dict:
    notes = _Notes()
    rows_in = sp.get("table") or []
    trials = sorted({t for r in rows_in for t in (r.get("by_trial") or {})})
    rows = []
    for r in rows_in:
        chosen = "chosen" if r.get("model") == sp.get("model") else ""
        rows.append([_text(_CLASS_NAMES.get(r.get("model"), r.get("model"))), _text(chosen),
                     notes.cell(r.get("cv_fit_pct"), r.get("reason"), 1),
                     *(notes.cell((r.get("by_trial") or {}).get(t), r.get("reason"), 1)
                       for t in trials)])
    caption = (f"Session plant: {sp.get('selection') or 'class chosen by held-back trials'}. "
               "Each class is fitted on the other trials together (each from its own rest) and "
               "simulated on the held-back one; fit % = 100 (1 − ‖y − ŷ‖/‖y − mean y‖).")
    return _table(["class", "", "mean held-back fit (%)", *(f"held back {t} (%)" for t in trials)],
                  rows, notes, caption)


def _plant_table(sp: Mapping) -> dict | None:
    plant = sp.get("plant")
    if not isinstance(plant, Mapping):
        return None
    rows = [[_text(label), _pm(plant[name], plant.get(_se_key(name)), digits)]
            for name, label, digits in _PARAMS if plant.get(name) is not None]
    if plant.get("model") == "arx":
        rows.append([_text("orders na, nb, nk"),
                     _text(f"{plant.get('na')}, {plant.get('nb')}, {plant.get('nk')}")])
    return _table(["parameter", "estimate ± SE"], rows, _Notes(),
                  f"The session plant ({_CLASS_NAMES.get(plant.get('model'), plant.get('model'))})"
                  ", fitted on every trial; the replays of the recorded controller run on it.")


def _drift_table(drift: Mapping) -> dict:
    notes = _Notes()
    rows = [[_text(r.get("trial")), notes.cell(r.get("stim_mid_min"), None, 2),
             _pm(r.get("kp_deg_per_v"), r.get("kp_se_deg_per_v"), 4),
             _pm(r.get("delay_s"), r.get("delay_se_s"), 3)]
            for r in drift.get("per_trial") or []]
    trend, ci = drift.get("gain_trend_pct_per_min"), drift.get("gain_trend_ci95_pct_per_min")
    if trend is None:
        head = "Gain trend: " + ((drift.get("reasons") or {}).get("gain_trend_pct_per_min")
                                 or "not estimated")
    else:
        interval = "" if ci is None else f" (95 % CI {ci[0]:+.1f} to {ci[1]:+.1f})"
        significant = ci is not None and (ci[0] > 0 or ci[1] < 0)
        head = (f"Gain trend {trend:+.1f} % per minute of stimulation{interval}"
                f"{'' if ci is None else ', ' if significant else ', not '}"
                f"{'' if ci is None else 'significant'}")
    caption = (f"{head}. Each trial's own gain and delay, the session plant's other "
               "parameters held; the stimulation clock is the session's accumulated "
               "stimulation time at the trial's middle.")
    return _table(["Test", "stimulation clock (min)", "gain K ± SE (deg/Vpp)",
                   "delay ± SE (s)"], rows, notes, caption)


def _arx_table(doc: Mapping) -> dict:
    notes = _Notes()
    rows = []
    for t in doc.get("trials") or []:
        arx = t.get("arx") if isinstance(t.get("arx"), Mapping) else {}
        reasons = arx.get("reasons") or {}
        val = arx.get("validation") or {}
        rows.append([_text(t.get("trial")), notes.cell(arx.get("nk"), reasons.get("nk"), 0),
                     notes.cell(arx.get("arx_delay_s"), reasons.get("arx_delay_s"), 2),
                     notes.cell(arx.get("nk_first_order"), None, 0),
                     notes.cell(arx.get("na"), reasons.get("plant"), 0),
                     notes.cell(arx.get("nb"), reasons.get("plant"), 0),
                     _text(val.get("trial")),
                     notes.cell(arx.get("val_fit_pct"), reasons.get("plant"), 1),
                     notes.cell(arx.get("fit_pred_pct_one_step"), reasons.get("plant"), 1)])
    caption = ("Delay-true ARX on the recorded angle (not the smoothed one: the smoother is "
               "non-causal and shortens the delay). Delay first (a low-order ARX's simulation "
               "loss over nk), then the smallest stable (na, nb) within "
               f"{(doc.get('params') or {}).get('identify', {}).get('arx_parsimony_pct', 1.0)} "
               "fit points of the best simulation fit on the validation trial. nk is the total "
               "delay in samples (MATLAB; SIPPY's is nk − 1). The one-step prediction fit is "
               "about 100 % for any model on a smooth angle and says nothing about simulation.")
    return _table(["Test", "nk", "ARX delay (nk − 1)·dt (s)", "nk from first-order delay", "na",
                   "nb", "validated on", "simulation fit on it (%)",
                   "one-step prediction fit (%)"], rows, notes, caption)


def identification_tables(doc: Mapping) -> dict:
    """Return the identification section's tables of one session's ``analysis.json``.

    Parameters
    ----------
    doc : mapping
        The session's analysis document.

    Returns
    -------
    dict
        ``{"available", "reason", "classes", "plant", "drift", "arx"}``: tables (or None) and,
        when the session has no session plant, the reason.
    """
    sp = doc.get("session_plant") if isinstance(doc.get("session_plant"), Mapping) else None
    if not sp or sp.get("model") is None:
        why = ((sp or {}).get("reasons") or {}).get("model") or "analysis.json has no session plant"
        return {"available": False, "reason": why, "classes": None, "plant": None,
                "drift": None, "arx": _arx_table(doc)}
    drift = doc.get("drift") if isinstance(doc.get("drift"), Mapping) else None
    return {"available": True, "reason": None, "classes": _class_table(sp),
            "plant": _plant_table(sp), "drift": None if drift is None else _drift_table(drift),
            "arx": _arx_table(doc)}


def build_identification(view) -> dict:
    """Return the identification section's values for a report page's session view.

    The builder of the ``identification`` entry of
    :data:`pipeline.report.sections.SESSION_SECTIONS`: :func:`identification_tables` of the
    view's analysis document.
    """
    return identification_tables(view.doc)

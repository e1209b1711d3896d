"""Builders of the sections of one session on a volunteer page (see :mod:`pipeline.report.sections`).

Each builder takes a :class:`SessionView` and returns the values its template block
(``reports/section_<id>.html.j2``) reads, as plain mappings, tables (:func:`~pipeline.report.cells.table`)
and pre-rendered figures. Builders only arrange what the analysis document, the cohort tables and
the figures stage hold: they compute no statistic and render no figure.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import pandas as pd

from pipeline.analysis.correlation import CORRELATION_RULE
from pipeline.columns import column
from pipeline.report import cells
from pipeline.report.cells import NO_REASON, Notes, kind_cell, section, table, text
from pipeline.report.figures import correlation_scale
from pipeline.report.tables import pair_details, pair_lookup

_OPEN_LOOP_REASON = "not defined for open-loop trials (DESIGN.md section 5)"
#: The limb a session's joint moves, for labels ("within-leg correlation"); other joints: "limb".
_LIMB = {"knee": "leg", "elbow": "arm"}
#: Unit of the PI gain Kc of C(s) = Kc (Tc s + 1) / s: amplitude per integrated degree of error.
KC_UNIT = column("kc").unit


@dataclass
class SessionView:
    """What the builders of one session's sections read.

    Parameters
    ----------
    doc : dict
        The session's analysis document.
    index : int
        Position of the session on its page (anchors: ``session-<index>``).
    correlations : DataFrame
        The rows of ``OUT/tables/correlations.csv`` with both trials in this session.
    figures : dict
        This session's figures from the ``figures`` stage
        (:func:`pipeline.report.figures.session_figures`).
    context : dict
        Page context (``reference_trials``, see :mod:`pipeline.report.html`).
    """

    doc: Mapping
    index: int
    correlations: pd.DataFrame
    figures: Mapping
    context: Mapping = field(default_factory=dict)

    @cached_property
    def typed(self):
        """The document as a :class:`pipeline.document.SessionAnalysis`."""
        from pipeline.document import SessionAnalysis

        return SessionAnalysis.from_json(self.doc, check=False)

    @cached_property
    def trials(self) -> list[Mapping]:
        """Every trial entry of the document."""
        return [t for t in self.doc.get("trials") or () if isinstance(t, Mapping)]

    @cached_property
    def typed_closed(self) -> list:
        """The closed-loop trials of :attr:`typed`."""
        return [t for t in self.typed.trials if t.kind == "closed_loop"]

    @cached_property
    def closed(self) -> list[Mapping]:
        """The closed-loop trials."""
        return [t for t in self.trials if t.get("kind") == "closed_loop"]

    @property
    def limb(self) -> str:
        """``leg`` for a knee, ``arm`` for an elbow, else ``limb``."""
        return _LIMB.get(self.doc.get("joint"), "limb")

    @property
    def anchor(self) -> str:
        """HTML id of the session's part of the page."""
        return f"session-{self.index}"

    @property
    def label(self) -> str:
        """``V01 / 2019-05-03_right (right knee)``."""
        return session_label(self.doc)

    @property
    def inclusion(self) -> str:
        """N and ids of every trial of the session."""
        return inclusion([self.doc], [self.trials])

    @property
    def closed_inclusion(self) -> str:
        """N and ids of the closed-loop trials."""
        return inclusion([self.doc], [self.closed])


def session_label(doc: Mapping) -> str:
    """Return ``V01 / 2019-05-03_right (right knee)``: a session's heading and figure titles."""
    return f"{doc.get('volunteer')} / {doc.get('session')} ({doc.get('side')} {doc.get('joint')})"


def inclusion(docs: Sequence[Mapping], trials_by_doc: Sequence[Sequence[Mapping]]) -> str:
    """Return ``N = 5 trials from 2 volunteers: V01/s1: t01, t02; V02/s1: t01, ...``."""
    parts, n, volunteers = [], 0, set()
    for doc, trials in zip(docs, trials_by_doc, strict=True):
        ids = [str(t.get("trial")) for t in trials]
        if ids:
            parts.append(f"{doc.get('volunteer')}/{doc.get('session')}: {', '.join(ids)}")
            n += len(ids)
            volunteers.add(doc.get("volunteer"))
    head = f"N = {n} trial{'s' if n != 1 else ''} from {len(volunteers)} volunteer" \
           f"{'s' if len(volunteers) != 1 else ''}"
    return head + (": " + "; ".join(parts) if parts else "")


def missing_reason(doc: Mapping, key: str) -> str:
    """Return why a whole section (``plant``, ``pi_design``, ``recommended``) is absent."""
    reasons = section(doc, "reasons")
    if reasons.get(key):
        return str(reasons[key])
    if key in doc and doc[key] is None:
        return f"analysis.json has {key} = null (no reason recorded)"
    return f"analysis.json has no {key} section"


def metric_reason(trial: Mapping, part: str, key: str) -> str:
    """Return why ``trial[part][key]`` is missing (its recorded reason, or what is known)."""
    reasons = section(section(trial, part), "reasons")
    if reasons.get(key):
        return str(reasons[key])
    if part == "metrics" and trial.get("kind") == "open_loop" and key != "emd_s":
        return _OPEN_LOOP_REASON
    if not section(trial, part):
        return f"not available: analysis.json has no {part} for this trial" + (
            f" ({trial['reasons'][part]})" if section(trial, "reasons").get(part) else "")
    return NO_REASON


def typed_reason(trial, part: str, key: str) -> str:
    """Return why ``key`` of a typed trial's ``part`` is missing (as :func:`metric_reason`).

    Parameters
    ----------
    trial : pipeline.document.TrialAnalysis
        The trial.
    part : str
        Its section (``metrics``, ``first_order``, ``arx``, ``replay``, ``replay_own``).
    key : str
        The member.
    """
    values = getattr(trial, part)
    why = values.reason(key) if values is not None else None
    if why:
        return str(why)
    if part == "metrics" and trial.kind == "open_loop" and key != "emd_s":
        return _OPEN_LOOP_REASON
    if values is None:
        reasons = trial.extra.get("reasons")
        extra = reasons.get(part) if isinstance(reasons, Mapping) else None
        return (f"not available: analysis.json has no {part} for this trial"
                + (f" ({extra})" if extra else ""))
    return NO_REASON


def _cells(notes: Notes, part: Mapping, keys, reason) -> list[dict]:
    """One cell per ``(key, digits)`` of ``part``; ``reason(key)`` explains a missing value."""
    return [notes.cell(part.get(key), reason(key), digits) for key, digits in keys]


def params_rows(params) -> list[tuple[str, str]]:
    """Flatten a parameter mapping to ``(dotted key, JSON value)`` rows."""
    out: list[tuple[str, str]] = []

    def walk(prefix: str, value) -> None:
        if isinstance(value, Mapping) and value:
            for key in value:
                walk(f"{prefix}.{key}" if prefix else str(key), value[key])
        else:
            out.append((prefix, json.dumps(value, default=str, ensure_ascii=False)))

    if isinstance(params, Mapping):
        walk("", params)
    return out


# ---------------------------------------------------------------------------------------------
# trials

def build_trials(view: SessionView) -> dict:
    """Tabulate the trials in the source's per-leg (per-arm) layout (Tabelas 4, 6, 7, ...).

    Headers, units, digits, values and the reasons of missing values come from
    :data:`pipeline.columns.COLUMNS` (every column with ``shown`` set, in
    :data:`~pipeline.columns.REPORT_ORDER`).
    """
    from pipeline.columns import report_columns

    doc, typed, notes, rows = view.doc, view.typed, Notes(), []
    cols = report_columns()
    for trial, typed_trial in zip(view.trials, typed.trials, strict=True):
        rows.append([
            text(trial.get("trial")),
            text(f"{doc.get('volunteer')}/{doc.get('side')}/{trial.get('muscles')}"),
            kind_cell(trial.get("kind")),
            *(notes.cell(col.value(typed, typed_trial),
                         (col.reason(typed, typed_trial) if col.reason else None)
                         or metric_reason(trial, "metrics", col.key), col.shown)
              for col in cols),
        ])
    headers = ["Test", f"v/{view.limb}/muscles", "kind", *(col.header for col in cols)]
    return {"table": table(headers, rows, notes), "failed": _failed_trials(doc)}


def _failed_trials(doc: Mapping) -> list[str]:
    failed = doc.get("failed_trials") if isinstance(doc.get("failed_trials"), Mapping) else {}
    out = [f"{tid}: {why}" for tid, why in failed.items()]
    out += [f"{t.get('trial')}: {t['error']}" for t in doc.get("trials") or ()
            if isinstance(t, Mapping) and t.get("error") and t.get("trial") not in failed]
    return out


# ---------------------------------------------------------------------------------------------
# data quality


def build_data_quality(view: SessionView) -> dict:
    """List every suspected goniometer slip (flagged, not corrected) and every trial warning."""
    rows, warnings = [], []
    cell = Notes().cell  # the detector always gives all three numbers: no footnotes needed
    for trial in view.typed.trials:
        onset = trial.stim_on_s
        for slip in trial.slips or ():
            t_s = slip.get("t_s")
            rel = None if cells.is_missing(t_s) or cells.is_missing(onset) else t_s - onset
            step = slip.get("step_deg")
            rows.append([text(trial.trial), cell(t_s, 3), cell(rel, 3),
                         {**cell(step), "text": cells.DASH if cells.is_missing(step)
                          else f"{step:+.2f}"},
                         cell(slip.get("score"), 1)])
        warnings += [f"{trial.trial}: {w}" for w in trial.warnings]
    return {"slips": table(["Test", "time (s, trial clock)", "time from onset (s)",
                            "step (deg)", "score"], rows) if rows else None,
            "warnings": warnings}


# ---------------------------------------------------------------------------------------------
# figures made by the figures stage


def build_overlay(view: SessionView) -> dict:
    """Angle and voltage of every trial aligned at stimulation onset (figures stage)."""
    return {"figure": view.figures.get("overlay"), "inclusion": view.inclusion}


def build_fatigue(view: SessionView) -> dict:
    """ΔV per closed-loop trial (figures stage), with why a bar can be negative."""
    negative = [t.trial for t in view.typed_closed
                if any(isinstance(v, int | float) and v < 0
                       for v in (t.metrics.get("delta_v_vpp"),
                                 t.metrics.get("delta_v_measured_vpp")))]
    return {"figure": view.figures.get("fatigue"), "negative": negative,
            "inclusion": view.closed_inclusion}


# ---------------------------------------------------------------------------------------------
# within-session correlation


def _reference_trial(view: SessionView) -> str | None:
    key = f"{view.doc.get('volunteer')}/{view.doc.get('session')}"
    wanted = view.context.get("reference_trials", {}).get(key)
    ids = [t.get("trial") for t in view.closed]
    if wanted in ids:
        return wanted
    return ids[0] if ids else None


def heat_style(value: float, lo: float, hi: float) -> str:
    """Return the inline style of a heat-table cell: a blue scale over ``[lo, hi]``, readable text."""
    if cells.is_missing(value):
        return ""
    shade = 0.5 if hi <= lo else min(max((value - lo) / (hi - lo), 0.0), 1.0)
    # light (#eef4fb) to dark (#08306b) blue; white text on the darker half
    rgb = [round(a + (b - a) * shade) for a, b in zip((238, 244, 251), (8, 48, 107), strict=True)]
    fg = "#ffffff" if shade > 0.55 else "#1b1b1b"
    return f"background-color: rgb({rgb[0]}, {rgb[1]}, {rgb[2]}); color: {fg}"


def build_correlation(view: SessionView) -> dict:
    """Within-leg (-arm) correlation against a reference trial (source Tables 5, 8, 10, 17, 19).

    The all-pairs matrix is a table coloured on a scale from the data (its off-diagonal range),
    so that 0.89 and 1.00 look different and every value stays readable.
    """
    reference = _reference_trial(view)
    vol, ses = view.doc.get("volunteer"), view.doc.get("session")
    lookup = pair_lookup(view.correlations) if len(view.correlations) else {}
    base = {"reference": reference, "inclusion": view.closed_inclusion, "limb": view.limb,
            "rule": CORRELATION_RULE}
    if reference is None or len(view.closed) < 2:
        return {**base, "available": False, "reason": "needs at least two closed-loop trials, "
                f"this session has {len(view.closed)}"}
    if not lookup:
        return {**base, "available": False,
                "reason": "no trajectory correlations for this session in correlations.csv"}
    notes = Notes()
    details = pair_details(view.correlations) if len(view.correlations) else {}
    rows = []
    for trial in view.closed:
        if trial.get("trial") == reference:
            continue
        pair = ((vol, ses, reference), (vol, ses, trial.get("trial")))
        r, n, why = lookup.get(pair, (math.nan, 0, "no trajectory"))
        more = details.get(pair, {})
        rows.append([text(f"{reference} & {trial.get('trial')}"),
                     notes.cell(r, why or NO_REASON, 4), text(n),
                     notes.cell(more.get("window_s"), why or NO_REASON, 1),
                     notes.cell(more.get("n_eff"), why or NO_REASON, 1),
                     notes.cell(more.get("r_shape"), why or "a target is missing", 3)])
    ids = [t.get("trial") for t in view.closed]
    values = {(a, b): (1.0, 0, None) if a == b else lookup.get(
        ((vol, ses, a), (vol, ses, b)), (math.nan, 0, "no trajectory")) for a in ids for b in ids}
    lo, hi = correlation_scale(
        [[values[(a, b)][0] for b in ids] for a in ids] if ids else [[]])
    matrix_rows = []
    for a in ids:
        row = [text(a)]
        for b in ids:
            value, _, why = values[(a, b)]
            row.append({**notes.cell(value, why or NO_REASON, 3),
                        "style": heat_style(value, lo, hi)})
        matrix_rows.append(row)
    return {**base, "available": True, "reason": None,
            "table": table(["pair", "correlation factor r", "n (grid points)",
                            "common window (s)", "effective N", "r shape"], rows, notes),
            "matrix": table(["", *ids], matrix_rows),
            "scale": f"colour scale r = {lo:.3f} (light) to {hi:.3f} (dark), the range of the "
                     "off-diagonal values; the diagonal is 1 by definition"}


# ---------------------------------------------------------------------------------------------
# plants and fits

# Kp, Tp, delay and fit of a first-order model (a trial's fit or the session plant), with digits.
FIT_CELLS = (("kp_deg_per_v", 3), ("tp_s", 2), ("delay_s", 2), ("fit_pct", 1))


def _plant_table(view: SessionView) -> dict | None:
    plant = view.typed.plant
    if plant is None or not plant.keys():
        return None
    notes = Notes()
    rows = [[text(plant.get("source_trial")),
             *_cells(notes, plant, FIT_CELLS + (("kp_rule_deg_per_v", 3), ("tp_rule_s", 2),
                                                ("rule_fit_pct", 1)),
                     lambda key: plant.reason(key) or NO_REASON)]]
    headers = ["identified on", "Kp (deg/Vpp)", "Tp (s)", "delay (s)", "fit (%)",
               "Kp rule (deg/Vpp)", "Tp rule (s)", "rule fit (%)"]
    return table(headers, rows, notes)


def _fits_tables(view: SessionView) -> tuple[dict, dict]:
    """Tabulate every trial's fits, and the ARX one-step-ahead predictions apart (not a fit)."""
    notes, one_notes = Notes(), Notes()
    rows, one_step = [], []
    one = column("arx_fit_one_step_pct")
    for typed_trial in view.typed.trials:
        fo = typed_trial.first_order if typed_trial.first_order is not None else {}
        arx = typed_trial.arx
        val = (arx.get("validation") if arx is not None else None) or {}

        def fr(key, t=typed_trial):
            return typed_reason(t, "first_order", key)

        def ar(key, t=typed_trial):
            return typed_reason(t, "arx", key)

        def arx_member(key, a=arx):
            return None if a is None else a.get(key)

        rows.append([
            text(typed_trial.trial), kind_cell(typed_trial.kind),
            *_cells(notes, fo, FIT_CELLS + (("kp_rule_deg_per_v", 3), ("tp_rule_s", 2)), fr),
            notes.cell(arx_member("na"), ar("na")),
            notes.cell(arx_member("nb"), ar("nb")),
            notes.cell(arx_member("nk"), ar("nk")),
            notes.cell(arx_member("fit_pct"), ar("fit_pct"), 1),
            text(val.get("trial")),
            notes.cell(val.get("fit_pct"), "no validation trial" if arx is not None
                       else ar("fit_pct"), 1),
            # e.g. a delay at its bound: the estimate is the bound, not the plant's
            text("; ".join(fo.get("warnings") or ()) or "none"),
        ])
        one_step.append([text(typed_trial.trial),
                         one_notes.cell(one.value(view.typed, typed_trial),
                                        one.reason(view.typed, typed_trial) or ar(one.key), 1)])
    headers = ["Test", "kind", "Kp (deg/Vpp)", "Tp (s)", "delay (s)", "fit (%)",
               "Kp 10-90 % rule (deg/Vpp)", "Tp rule (s)", "ARX na", "ARX nb", "ARX nk (samples)",
               "ARX fit, simulation (%)", "validated on", "validation fit (%)",
               "first-order fit warnings"]
    return (table(headers, rows, notes), table(["Test", one.header], one_step, one_notes))


def build_plants(view: SessionView) -> dict:
    """Session plant, every trial's fits, the one-step predictions apart, measured vs model."""
    fits, one_step = _fits_tables(view)
    model = view.figures.get("model")
    return {"plant_table": _plant_table(view),
            "plant_reason": missing_reason(view.doc, "plant"), "fits_table": fits,
            "one_step_table": one_step, "figure": model,
            "model_trial": view.figures.get("model_trial"), "session": view.doc.get("session")}


# ---------------------------------------------------------------------------------------------
# PI design and the recommended controller

_PI_ORDER = ("pm_deg", "wc_tp", "wc", "wc_rad_s", "kc", "kc_formula", "tc", "tc_s", "kc_capped",
             "pm_check_deg", "wc_check", "gm_db")
_PI_HEADERS = {"pm_deg": "phase margin (deg)", "wc_tp": "ωc·Tp", "wc": "ωc (rad/s)",
               "wc_rad_s": "ωc (rad/s)", "kc": f"Kc ({KC_UNIT})",
               "kc_formula": f"Kc formula ({KC_UNIT})", "tc": "Tc (s)", "tc_s": "Tc (s)",
               "kc_capped": "Kc capped", "pm_check_deg": "phase margin, delayed plant (deg)",
               "wc_check": "ωc, delayed plant (rad/s)", "gm_db": "gain margin, delayed plant (dB)"}
#: Headers of the requested coordinates when the table was designed without the delay.
_PI_DELAY_FREE = {"pm_deg": "phase margin requested, delay-free (deg)",
                  "wc": "ωc requested, delay-free (rad/s)"}
_PI_DIGITS = {"pm_deg": 0, "wc_tp": 2, "pm_check_deg": 1, "gm_db": 1}


def _is_recommended(row: Mapping, rec: Mapping) -> bool:
    """Whether grid ``row`` is the recommended controller (same Kc and Tc)."""
    return bool(rec) and all(
        isinstance(row.get(k), int | float) and isinstance(rec.get(k), int | float)
        and math.isclose(row[k], rec[k], rel_tol=1e-9, abs_tol=1e-12) for k in ("kc", "tc"))


def _span(rows: Sequence[Mapping], key: str, digits: int) -> str:
    values = sorted({r[key] for r in rows if isinstance(r.get(key), int | float)})
    if not values:
        return cells.DASH
    lo, hi = cells.fmt(values[0], digits), cells.fmt(values[-1], digits)
    return lo if lo == hi else f"{lo}-{hi}"


def build_pi_design(view: SessionView) -> dict:
    """Show the PI grid with the rows at the Kc cap collapsed and the recommended row marked.

    The rows whose Kc reached the cap all give the same gain: they are summarised in one row and
    listed in full below the table. The recommended row stays in the table even when capped.
    """
    doc = view.doc
    pi = section(doc, "pi_design")
    grid = [r for r in pi.get("rows") or () if isinstance(r, Mapping)]
    base = {"reason": missing_reason(doc, "pi_design"), "excluded": _excluded_rows(doc)}
    if not grid:
        return {**base, "table": None, "capped": None}
    rec = section(doc, "recommended")
    keys = [k for k in _PI_ORDER if any(k in r for r in grid)]
    keys += [k for k in dict.fromkeys(k for r in grid for k in r) if k not in keys]
    notes = Notes()

    def row_cells(row: Mapping, mark: str) -> list[dict]:
        out = [text(mark)]
        for k in keys:
            v = row.get(k)
            out.append(text(v) if isinstance(v, str) else notes.cell(v, NO_REASON,
                                                                     _PI_DIGITS.get(k, 3)))
        return out

    shown, classes, capped = [], [], []
    for row in grid:
        recommended = _is_recommended(row, rec)
        if row.get("kc_capped") and not recommended:
            capped.append(row)
            continue
        shown.append(row_cells(row, "recommended" if recommended else ""))
        classes.append("recommended" if recommended else "")
    names = {**_PI_HEADERS, **(_PI_DELAY_FREE if section(pi, "params").get("basis")
                               == "delay_free" else {})}
    headers = ["", *[names.get(k, k) for k in keys]]
    summary = None
    if capped:
        summary = (f"{len(capped)} of {len(grid)} grid points have Kc at the cap, Kc = "
                   f"{_span(capped, 'kc', 3)} {KC_UNIT} (phase margin {_span(capped, 'pm_deg', 0)} "
                   f"deg, ωc·Tp {_span(capped, 'wc_tp', 2)}, Tc {_span(capped, 'tc', 3)} s)")
        shown.append([{"text": summary + ": listed below the table", "note": None,
                       "cls": "text collapsed", "colspan": len(headers)}])
        classes.append("collapsed")
    capped_notes = Notes()
    capped_rows = [[text("")] + [text(r.get(k)) if isinstance(r.get(k), str) else
                                 capped_notes.cell(r.get(k), NO_REASON, _PI_DIGITS.get(k, 3))
                                 for k in keys] for r in capped]
    return {**base, "table": table(headers, shown, notes, row_classes=classes),
            "n_rows": len(grid), "n_capped": len(capped), "summary": summary,
            "capped": table(headers, capped_rows, capped_notes) if capped else None,
            "recommended_in_grid": any(c == "recommended" for c in classes)}


def _excluded_rows(doc: Mapping) -> list[str]:
    """PI grid points without a realisable controller, as sentences."""
    out = []
    for e in section(doc, "pi_design").get("excluded") or ():
        if isinstance(e, Mapping):
            out.append(f"phase margin {cells.fmt(e.get('pm_deg'), 0)} deg, ωc·Tp "
                       f"{cells.fmt(e.get('wc_tp'))}: {e.get('reason', NO_REASON)}")
    return out


def build_recommended(view: SessionView) -> dict:
    """Show the recommended controller and what its replay on the session plant predicts."""
    rec = section(view.doc, "recommended")
    if not rec:
        return {"table": None, "reason": missing_reason(view.doc, "recommended")}
    pred = section(rec, "predicted")
    notes = Notes()
    reasons = section(pred, "reasons")
    why = str(rec.get("reason") or NO_REASON)
    rows = [[
        notes.cell(rec.get("kc"), why, 3), notes.cell(rec.get("tc"), why, 3),
        notes.cell(rec.get("pm_deg"), why, 1), notes.cell(rec.get("gm_db"), why, 1),
        notes.cell(rec.get("wc_rad_s"), why, 3), notes.cell(rec.get("wc_tp"), why, 2),
        text(rec.get("criterion")),
        *_cells(notes, pred, (("ppm_s", 2), ("overshoot_deg", 1), ("settling_s", 2)),
                lambda key: reasons.get(key, why)),
        text(len(rec.get("candidates") or ())),
    ]]
    headers = [f"Kc ({KC_UNIT})", "Tc (s)", "phase margin, delayed plant (deg)",
               "gain margin, delayed plant (dB)", "ωc, delayed plant (rad/s)", "ωc·Tp", "criterion",
               "predicted first passage (s)", "predicted overshoot (deg)",
               "predicted settling, final entry (s)", "candidates replayed"]
    return {"table": table(headers, rows, notes, row_classes=["recommended"]), "reason": None}


def build_robust(view: SessionView) -> dict:
    """Show the predicted 5-95 % bands of first passage and overshoot over the plant draws.

    For the robust recommendation and every recorded setting (:mod:`pipeline.design.robust`).
    """
    robust = section(section(view.doc, "recommended"), "robust")
    if not robust.get("candidates") and not robust.get("recorded"):
        return {"table": None, "reason": robust.get("reason") or missing_reason(view.doc,
                                                                                "recommended")}
    notes = Notes()
    why = str(robust.get("reason") or NO_REASON)
    never = "never reached in the draws"
    entries = [("recommended (robust)", robust.get("chosen"))]
    entries += [(f"recorded, {tid}", c) for tid, c in (robust.get("recorded") or {}).items()]
    rows = []
    for label, c in entries:
        c = c if isinstance(c, Mapping) else {}
        p, o = section(c, "passage_s"), section(c, "overshoot_deg")
        rows.append([text(label), notes.cell(c.get("kc"), why, 3), notes.cell(c.get("tc"), why, 3),
                     notes.cell(p.get("p5"), never, 2), notes.cell(p.get("p50"), never, 2),
                     notes.cell(p.get("p95"), never, 2), notes.cell(o.get("p5"), why, 2),
                     notes.cell(o.get("p95"), why, 2), notes.cell(c.get("reached"), why, 2)])
    headers = ["setting", f"Kc ({KC_UNIT})", "Tc (s)", "first passage 5 % (s)", "median (s)",
               "95 % (s)", "overshoot 5 % (deg)", "overshoot 95 % (deg)",
               "share of draws reaching"]
    classes = ["recommended"] + [""] * (len(rows) - 1)
    return {"table": table(headers, rows, notes, row_classes=classes),
            "reason": None, "n_draws": robust.get("n_draws"), "criterion": robust.get("criterion")}


# ---------------------------------------------------------------------------------------------
# replay


def _fmt_pct(value) -> str:
    return "no value" if cells.is_missing(value) else f"{value:.1f} %"


def representation_line(doc: Mapping) -> dict | None:
    """One line on the trials the session plant does not represent, or None without a verdict.

    Parameters
    ----------
    doc : mapping
        The session's analysis document: its ``session_plant.representation`` (per trial
        the chosen class's held-back fit and verdict, and ``min_fit_pct``, the value of
        ``identify.represent_min_fit_pct`` the verdict used).

    Returns
    -------
    dict or None
        ``{"text": str, "warning": bool}``: a warning naming the trials below the threshold
        with their held-back fits and what that means for the replays of the closed-loop ones
        and for the design; a plain line when every trial judged is represented or when no
        trial has a verdict (a single trial). Either names the trials without a verdict and
        why (``fes run`` judges only closed-loop trials). None when the document holds no
        verdict at all (no session plant, or written before the verdict existed).
    """
    sp = section(doc, "session_plant")
    rep = sp.get("representation")
    if not isinstance(rep, Mapping):
        return None
    thr = rep.get("min_fit_pct")  # the value the verdict used (schema: always a number)
    param = f"identify.represent_min_fit_pct = {thr:g}"  # as the conventions print parameters
    rows = [r for r in rep.get("by_trial") or () if isinstance(r, Mapping)]
    missing = [r for r in rows if r.get("represents") is None]
    why = "; ".join(sorted({str((r.get("reasons") or {}).get("represents") or NO_REASON)
                            for r in missing}))
    if rows and len(missing) == len(rows):
        return {"text": f"Whether the session plant represents each trial: no verdict ({why}).",
                "warning": False}
    odd = [r for r in rows if r.get("represents") is False]
    unjudged = (f" No verdict for {', '.join(str(r.get('trial')) for r in missing)} ({why})."
                if missing else "")
    if not odd:
        return {"text": f"The session plant represents each of the {len(rows) - len(missing)} "
                        "trials judged: "
                        "fitted on the session's other trials, its class simulates each at a "
                        f"fit of at least {thr:g} % ({param}).{unjudged}",
                "warning": False}
    named = ", ".join(f"{r.get('trial')} ({_fmt_pct(r.get('heldout_fit_pct'))})" for r in odd)
    kinds = {t.get("trial"): t.get("kind") for t in doc.get("trials") or ()
             if isinstance(t, Mapping)}
    # only closed-loop trials are replayed; an open-loop test still bears on the design
    replayed = [r.get("trial") for r in odd if kinds.get(r.get("trial")) == "closed_loop"]
    what = ("their replays on it and the PI design on it" if replayed else
            "the PI design on it")
    # measured on the souza2019 twins (docs/identification.md): a flag is not a failed replay
    return {"text": f"The session plant is not shown to represent {named}: fitted on the "
                    f"session's other trials, its class simulates these below {thr:g} % "
                    f"({param}), so {what} may not hold for them. On the simulated cohorts "
                    "about half of such trials still replayed at r >= 0.95: a reason to look, "
                    f"not a finding that the replay is wrong.{unjudged}",
            "warning": True}


def build_replay(view: SessionView) -> dict:
    """Show the recorded controller replayed on the session plant and on the trial's own fit."""
    notes = Notes()
    rows = []
    fit_col = column("session_plant_heldout_fit_pct")
    for trial in view.typed_closed:
        rep, own = trial.replay, trial.replay_own

        def member(replay, name):
            return None if replay is None else getattr(replay, name)

        saturated = member(rep, "saturated_fraction")
        rows.append([text(trial.trial), text(member(rep, "plant")),
                     text(member(rep, "plant_trial")),
                     notes.cell(member(rep, "r"), typed_reason(trial, "replay", "r"), 3),
                     notes.cell(member(rep, "rmse_deg"),
                                typed_reason(trial, "replay", "rmse_deg")),
                     notes.cell(member(own, "r"), typed_reason(trial, "replay_own", "r"), 3),
                     notes.cell(member(own, "rmse_deg"),
                                typed_reason(trial, "replay_own", "rmse_deg")),
                     notes.cell(None if saturated is None else 100.0 * saturated,
                                "not reported", 1),
                     notes.cell(fit_col.value(view.typed, trial),
                                fit_col.reason(view.typed, trial) or NO_REASON, 1),
                     text(member(rep, "message"))])
    headers = ["Test", "plant", "plant identified on", "r, session plant",
               "RMSE, session plant (deg)", "r, own fit", "RMSE, own fit (deg)",
               "saturated on session plant (% of samples)",
               "held-back fit of the session plant's class (%)", "replay message"]
    return {"table": table(headers, rows, notes), "figure": view.figures.get("replay"),
            "inclusion": view.closed_inclusion, "representation": representation_line(view.doc)}


# ---------------------------------------------------------------------------------------------
# thresholds and conventions


def _smoothing_table(view: SessionView) -> dict:
    notes = Notes()
    rows = []
    for trial in view.typed.trials:
        sm = trial.smoothing
        rows.append([text(trial.trial), text(None if sm is None else sm.model),
                     notes.cell(None if sm is None else sm.q, NO_REASON, 4),
                     notes.cell(None if sm is None else sm.r, NO_REASON, 4),
                     text(0 if sm is None else len(sm.gaps)),
                     notes.cell(trial.log_period_s, NO_REASON, 3),
                     notes.cell(trial.stim_on_s, NO_REASON),
                     notes.cell(trial.stim_off_s, NO_REASON),
                     text(trial.antagonist_ratio)])
    return table(["Test", "smoother model", "q (process noise)", "r (measurement noise, deg²)",
                  "gaps", "log period (s)", "stim on (s)", "stim off (s)", "antagonist ratio"],
                 rows, notes)


def _metrics_param(params, key: str) -> float | None:
    """``params.metrics.<key>`` of analysis.json as a number, None when it is not recorded."""
    value = section(params, "metrics").get(key)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return float(value) if ok else None


def _settling_convention(params) -> str:
    """Define the two settling times with the band and the hold the analysis used (``params``).

    Parameters
    ----------
    params : mapping
        analysis.json's ``params`` (``metrics.settling_band``, fraction of the target, and
        ``metrics.settled_hold_s``, s); a value it does not record is named as not recorded.

    Returns
    -------
    str
        One sentence each for the held entry (``settling_held_s``, the source's TA) and the
        final entry (``settling_s``).
    """
    band = _metrics_param(params, "settling_band")
    hold = _metrics_param(params, "settled_hold_s")
    band_text = ("the settling band (metrics.settling_band: not recorded in analysis.json)"
                 if band is None else
                 f"the settling band, ±{100 * band:g} % of the target (metrics.settling_band "
                 f"= {band:g})")
    hold_text = ("metrics.settled_hold_s (not recorded in analysis.json)" if hold is None else
                 f"{hold:g} s (metrics.settled_hold_s)")
    return ("Settling, held entry (TA, as the source reads it; settling_held_s): onset to the "
            f"start of the first stay of at least {hold_text} within {band_text}. Settling, "
            "final entry (settling_s): onset to the start of the stay in that band that lasts "
            "to the end of stimulation. The two differ when the angle leaves the band again "
            "after it settled (a late oscillation, dated by late_oscillation_s).")


def build_conventions(view: SessionView) -> dict:
    """Conventions, every parameter of the analysis and the smoothing of each trial."""
    out = [
        "Time is measured from the stimulation onset of each trial (trajectory.t_s = 0).",
        "Angles are relative to the pre-stimulus baseline, in degrees.",
        "EMD: onset to start of movement; first passage (PPM): onset to the first crossing of "
        "the target; ΔV: stimulation amplitude at the end of stimulation minus the amplitude "
        "when the target was first reached (Vpp; negative when the controller lowered it).",
        _settling_convention(view.typed.params),
        f"Kc, Tc: PI controller C(s) = Kc (Tc s + 1) / s as entered in the controller "
        f"(Kc in {KC_UNIT}, Tc in s).",
        "Measured-vs-model curves are simulated from the trial's commanded amplitude with the "
        "stored parameters (zero-order hold, zero initial state).",
        "ARX fit: simulation from the input alone (NRMSE, %); the one-step-ahead prediction, "
        "which uses the measured previous angles and is near 100 % for any smooth record, is "
        "listed apart and is not a measure of fit.",
    ]
    conventions = {str(t.arx.get("delay_convention")) for t in view.typed.trials
                   if t.arx is not None and t.arx.get("delay_convention")}
    out += [f"ARX delay convention: {c}." for c in sorted(conventions)]
    return {"conventions": out, "params": params_rows(view.typed.params),
            "smoothing_table": _smoothing_table(view)}

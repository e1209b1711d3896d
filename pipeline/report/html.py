"""Self-contained HTML reports: one per volunteer, one for the cohort, and an index.

Pages come from the Jinja2 templates in ``reports/`` (autoescape on: every user-provided string,
from volunteer names to error messages, is rendered as text). Figures are embedded as PNG
``data:`` URIs and the stylesheet is inlined, so a page opens from disk with no network; a
Content-Security-Policy meta tag forbids any script and any non-``data:`` resource.

Each function returns the HTML text; the runner writes it (``OUT/reports/``).

The ``context`` mapping (all keys optional):

``tool_version`` : str
    Version printed at the end (default: ``pipeline.__version__``).
``generated`` : str
    Timestamp printed at the end (left out by default so that re-rendering is reproducible).
``input_hashes`` : dict
    ``"<volunteer>/<session>"`` -> input hash (from run.json).
``reference_trials`` : dict
    ``"<volunteer>/<session>"`` -> trial id used as the reference of the within-leg (-arm) correlation
    table (default: the first closed-loop trial of the session, as the source's Tables 8, 10,
    17 and 19 do).
"""

from __future__ import annotations

import json
import math
import re
import zlib
from collections.abc import Mapping, Sequence
from functools import lru_cache
from urllib.parse import quote

import jinja2
import numpy as np
import pandas as pd
from markupsafe import Markup

from pipeline._resources import resource_dir
from pipeline.constants import MUSCLE_CODES
from pipeline.report import figures
from pipeline.analysis.cohort import spearman
from pipeline.report.tables import pair_lookup

_DASH = "—"
_OPEN_LOOP_REASON = "not defined for open-loop trials (DESIGN.md section 5)"
_NO_REASON = "not measured; analysis.json gives no reason"
_TABLE_FILES = ("trials.csv", "trials.parquet", "correlations.csv")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def volunteer_filename(volunteer: str) -> str:
    """File name of a volunteer's report inside ``OUT/reports/``.

    ``<volunteer>.html`` when the id is a plain file name (letters, digits, ``.``, ``_``,
    ``-``); otherwise a slug plus a CRC32 of the id, so that any id maps to one safe name.
    """
    if _SAFE_NAME.match(volunteer) and volunteer.lower() not in {"index", "cohort"}:
        return f"{volunteer}.html"
    slug = re.sub(r"[^A-Za-z0-9]+", "-", volunteer).strip("-")[:40] or "volunteer"
    return f"volunteer-{slug}-{zlib.crc32(volunteer.encode('utf-8')):08x}.html"


@lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    folder = resource_dir("reports")
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(folder)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    # The stylesheet is ours (not user input) and must not be HTML-escaped inside <style>.
    env.globals["stylesheet"] = Markup((folder / "style.css").read_text(encoding="utf-8"))
    return env


def _render(template: str, **values) -> str:
    return _environment().get_template(template).render(**values)


# ---------------------------------------------------------------------------------------------
# Small formatting helpers


def _is_missing(value) -> bool:
    if value is None or value is pd.NA:
        return True
    return isinstance(value, float) and math.isnan(value)


def _num(value, digits: int = 2) -> str:
    if _is_missing(value):
        return _DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    try:
        return f"{float(value):.{digits}f}"
    except (TypeError, ValueError):
        return str(value)


class _Notes:
    """Footnotes of one table: each distinct reason gets one number."""

    def __init__(self):
        self.items: list[str] = []

    def cell(self, value, reason: str | None = None, digits: int = 2, cls: str = "num") -> dict:
        text = _num(value, digits) if cls == "num" else (_DASH if _is_missing(value) else str(value))
        note = None
        if _is_missing(value) and reason:
            if reason not in self.items:
                self.items.append(reason)
            note = self.items.index(reason) + 1
        return {"text": text, "note": note, "cls": cls + (" na" if _is_missing(value) else "")}


# Kp, Tp, delay and fit of a first-order model (a trial's fit or the session plant), with digits.
_FIT_CELLS = (("kp_deg_per_v", 3), ("tp_s", 2), ("delay_s", 2), ("fit_pct", 1))


def _cells(notes: _Notes, section: Mapping, keys, reason) -> list[dict]:
    """One cell per ``(key, digits)`` of ``section``; ``reason(key)`` explains a missing value."""
    return [notes.cell(section.get(key), reason(key), digits) for key, digits in keys]


def _text(value) -> dict:
    return {"text": _DASH if _is_missing(value) else str(value), "note": None, "cls": "text"}


def _table(headers: Sequence[str], rows: list[list[dict]], notes: _Notes | None = None,
           *, caption: str = "") -> dict:
    return {"headers": list(headers), "rows": rows, "notes": notes.items if notes else [],
            "caption": caption}


def _section(mapping, key: str) -> Mapping:
    value = (mapping or {}).get(key) if isinstance(mapping, Mapping) else None
    return value if isinstance(value, Mapping) else {}


def _missing_reason(doc: Mapping, key: str) -> str:
    """Why a whole section (``plant``, ``pi_design``, ``recommended``) is absent."""
    reasons = _section(doc, "reasons")
    if reasons.get(key):
        return str(reasons[key])
    if key in doc and doc[key] is None:
        return f"analysis.json has {key} = null (no reason recorded)"
    return f"analysis.json has no {key} section"


def _kind(trial: Mapping) -> str | None:
    kind = trial.get("kind")
    return kind.replace("_", " ") if isinstance(kind, str) else kind


#: The limb a session's joint moves, for labels ("within-leg correlation"); other joints: "limb".
_LIMB = {"knee": "leg", "elbow": "arm"}


def _limb(doc: Mapping) -> str:
    return _LIMB.get(doc.get("joint"), "limb")


def _leg_label(doc: Mapping, trial: Mapping) -> str:
    side = {"right": "right", "left": "left"}.get(doc.get("side"), str(doc.get("side")))
    return f"{doc.get('volunteer')}/{side}/{trial.get('muscles')}"


def _trial_label(doc: Mapping, trial: Mapping) -> str:
    return f"{doc.get('volunteer')}/{doc.get('session')}/{trial.get('trial')}"


def _inclusion(docs: Sequence[Mapping], trials_by_doc: Sequence[Sequence[Mapping]]) -> str:
    """``N = 5 trials from 2 volunteers: V01/s1: t01, t02; V02/s1: t01, ...`` (plain text)."""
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


def _flatten(prefix: str, value, out: list[tuple[str, str]]) -> None:
    if isinstance(value, Mapping) and value:
        for key in value:
            _flatten(f"{prefix}.{key}" if prefix else str(key), value[key], out)
    else:
        out.append((prefix, json.dumps(value, default=str, ensure_ascii=False)))


def _params_rows(params) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if isinstance(params, Mapping):
        _flatten("", params, out)
    return out


def _context(context: Mapping | None) -> dict:
    from pipeline import __version__

    ctx = dict(context or {})
    ctx.setdefault("tool_version", __version__)
    ctx.setdefault("generated", None)
    ctx.setdefault("input_hashes", {})
    ctx.setdefault("reference_trials", {})
    return ctx


def _metric_reason(trial: Mapping, section: str, key: str) -> str:
    reasons = _section(_section(trial, section), "reasons")
    if reasons.get(key):
        return str(reasons[key])
    if section == "metrics" and trial.get("kind") == "open_loop" and key != "emd_s":
        return _OPEN_LOOP_REASON
    if not _section(trial, section):
        return f"not available: analysis.json has no {section} for this trial" + (
            f" ({trial['reasons'][section]})" if _section(trial, "reasons").get(section) else "")
    return _NO_REASON


# ---------------------------------------------------------------------------------------------
# Volunteer report


def _trials_source_table(doc: Mapping) -> dict:
    """The source's per-leg (per-arm) results layout (Tabelas 4, 6, 7, ...), with units."""
    from pipeline.columns import report_columns
    from pipeline.document import SessionAnalysis

    typed = SessionAnalysis.from_json(doc, check=False)
    cols = report_columns()  # headers and digits from pipeline.columns.COLUMNS
    notes = _Notes()
    rows = []
    for trial, typed_trial in zip(doc.get("trials") or (), typed.trials, strict=True):
        rows.append([
            _text(trial.get("trial")),
            _text(_leg_label(doc, trial)),
            _text(_kind(trial)),
            *(notes.cell(col.value(typed, typed_trial),
                         (col.reason(typed, typed_trial) if col.reason else None)
                         or _metric_reason(trial, "metrics", col.key), col.shown)
              for col in cols),
        ])
    headers = ["Test", f"v/{_limb(doc)}/muscles", "kind", *(col.header for col in cols)]
    return _table(headers, rows, notes)


def _fits_table(doc: Mapping) -> dict:
    notes = _Notes()
    rows = []
    for trial in doc.get("trials") or ():
        fo, arx = _section(trial, "first_order"), _section(trial, "arx")
        val = _section(arx, "validation")
        fr = lambda key, t=trial: _metric_reason(t, "first_order", key)  # noqa: E731
        ar = lambda key, t=trial: _metric_reason(t, "arx", key)  # noqa: E731
        rows.append([
            _text(trial.get("trial")), _text(_kind(trial)),
            *_cells(notes, fo, _FIT_CELLS + (("kp_rule_deg_per_v", 3), ("tp_rule_s", 2)), fr),
            notes.cell(arx.get("na") if arx else None, ar("na")),
            notes.cell(arx.get("nb") if arx else None, ar("nb")),
            notes.cell(arx.get("nk") if arx else None, ar("nk")),
            notes.cell(arx.get("fit_pct"), ar("fit_pct"), 1),
            notes.cell(arx.get("fit_pred_pct"), ar("fit_pred_pct"), 1),
            _text(val.get("trial")),
            notes.cell(val.get("fit_pct"), "no validation trial" if arx else ar("fit_pct"), 1),
            # e.g. a delay at its bound: the estimate is the bound, not the plant's
            _text("; ".join(fo.get("warnings") or ()) or "none"),
        ])
    headers = ["Test", "kind", "Kp (deg/Vpp)", "Tp (s)", "delay (s)", "fit (%)",
               "Kp 10-90 % rule (deg/Vpp)", "Tp rule (s)", "ARX na", "ARX nb", "ARX nk (samples)",
               "ARX fit, simulation (%)", "ARX fit, 1-step (%)", "validated on", "validation fit (%)",
               "first-order fit warnings"]
    return _table(headers, rows, notes)


def _plant_table(doc: Mapping) -> dict | None:
    plant = _section(doc, "plant")
    if not plant:
        return None
    notes = _Notes()
    reasons = _section(plant, "reasons")
    r = lambda key: reasons.get(key, _NO_REASON)  # noqa: E731
    rows = [[
        _text(plant.get("source_trial")),
        *_cells(notes, plant, _FIT_CELLS + (("kp_rule_deg_per_v", 3), ("tp_rule_s", 2),
                                            ("rule_fit_pct", 1)), r),
    ]]
    headers = ["identified on", "Kp (deg/Vpp)", "Tp (s)", "delay (s)", "fit (%)",
               "Kp rule (deg/Vpp)", "Tp rule (s)", "rule fit (%)"]
    return _table(headers, rows, notes)


_PI_ORDER = ("pm_deg", "wc_tp", "wc", "wc_rad_s", "kc", "kc_formula", "tc", "tc_s", "kc_capped",
             "pm_check_deg", "wc_check", "gm_db")
_PI_HEADERS = {"pm_deg": "phase margin (deg)", "wc_tp": "ωc·Tp", "wc": "ωc (rad/s)",
               "wc_rad_s": "ωc (rad/s)", "kc": "Kc (Vpp/(deg·s))", "kc_formula": "Kc formula",
               "tc": "Tc (s)", "tc_s": "Tc (s)", "kc_capped": "Kc capped",
               "pm_check_deg": "phase margin, delayed plant (deg)",
               "wc_check": "ωc, delayed plant (rad/s)", "gm_db": "gain margin, delayed plant (dB)"}
#: Headers of the requested coordinates when the table was designed without the delay.
_PI_DELAY_FREE = {"pm_deg": "phase margin requested, delay-free (deg)",
                  "wc": "ωc requested, delay-free (rad/s)"}

_PI_DIGITS = {"pm_deg": 0, "wc_tp": 2, "pm_check_deg": 1, "gm_db": 1}


def _pi_table(doc: Mapping) -> dict | None:
    pi = _section(doc, "pi_design")
    rows = [r for r in pi.get("rows") or () if isinstance(r, Mapping)]
    if not rows:
        return None
    keys = [k for k in _PI_ORDER if any(k in r for r in rows)]
    keys += [k for k in dict.fromkeys(k for r in rows for k in r) if k not in keys]
    notes = _Notes()
    out = []
    for row in rows:
        out.append([notes.cell(row.get(k), _NO_REASON, _PI_DIGITS.get(k, 3))
                    if not isinstance(row.get(k), str) else _text(row.get(k)) for k in keys])
    names = {**_PI_HEADERS, **(_PI_DELAY_FREE if _section(pi, "params").get("basis")
                               == "delay_free" else {})}
    return _table([names.get(k, k) for k in keys], out, notes)


def _recommended_table(doc: Mapping) -> dict | None:
    rec = _section(doc, "recommended")
    if not rec:
        return None
    pred = _section(rec, "predicted")
    notes = _Notes()
    reasons = _section(pred, "reasons")
    why = str(rec.get("reason") or _NO_REASON)
    r = lambda key: reasons.get(key, why)  # noqa: E731
    rows = [[
        notes.cell(rec.get("kc"), why, 3), notes.cell(rec.get("tc"), why, 3),
        notes.cell(rec.get("pm_deg"), why, 1), notes.cell(rec.get("gm_db"), why, 1),
        notes.cell(rec.get("wc_rad_s"), why, 3), notes.cell(rec.get("wc_tp"), why, 2),
        _text(rec.get("criterion")),
        *_cells(notes, pred, (("ppm_s", 2), ("overshoot_deg", 1), ("settling_s", 2)), r),
        _text(len(rec.get("candidates") or ())),
    ]]
    headers = ["Kc", "Tc (s)", "phase margin, delayed plant (deg)",
               "gain margin, delayed plant (dB)", "ωc, delayed plant (rad/s)", "ωc·Tp", "criterion",
               "predicted first passage (s)", "predicted overshoot (deg)", "predicted settling (s)",
               "candidates replayed"]
    return _table(headers, rows, notes)


def _excluded_rows(doc: Mapping) -> list[str]:
    """PI grid points without a realisable controller, as sentences."""
    out = []
    for e in _section(doc, "pi_design").get("excluded") or ():
        if isinstance(e, Mapping):
            out.append(f"phase margin {_num(e.get('pm_deg'), 0)} deg, ωc·Tp {_num(e.get('wc_tp'))}: "
                       f"{e.get('reason', _NO_REASON)}")
    return out


def _failed_trials(doc: Mapping) -> list[str]:
    failed = doc.get("failed_trials") if isinstance(doc.get("failed_trials"), Mapping) else {}
    out = [f"{tid}: {why}" for tid, why in failed.items()]
    out += [f"{t.get('trial')}: {t['error']}" for t in doc.get("trials") or ()
            if isinstance(t, Mapping) and t.get("error") and t.get("trial") not in failed]
    return out


def _replay_table(doc: Mapping) -> dict:
    """Recorded controller replayed on the session plant and on the trial's own first-order fit."""
    notes = _Notes()
    rows = []
    for trial in doc.get("trials") or ():
        if trial.get("kind") != "closed_loop":
            continue
        rep, own = _section(trial, "replay"), _section(trial, "replay_own")
        rr = lambda key, t=trial: _metric_reason(t, "replay", key)  # noqa: E731
        ro = lambda key, t=trial: _metric_reason(t, "replay_own", key)  # noqa: E731
        saturated = rep.get("saturated_fraction")
        rows.append([_text(trial.get("trial")), _text(rep.get("plant")),
                     _text(rep.get("plant_trial")),
                     notes.cell(rep.get("r"), rr("r"), 3),
                     notes.cell(rep.get("rmse_deg"), rr("rmse_deg")),
                     notes.cell(own.get("r"), ro("r"), 3),
                     notes.cell(own.get("rmse_deg"), ro("rmse_deg")),
                     notes.cell(None if saturated is None else 100.0 * saturated,
                                "not reported", 1),
                     _text(rep.get("message"))])
    return _table(["Test", "plant", "plant identified on", "r, session plant",
                   "RMSE, session plant (deg)", "r, own fit", "RMSE, own fit (deg)",
                   "saturated on session plant (% of samples)", "replay message"], rows, notes)


def _data_quality(doc: Mapping) -> dict:
    """Every suspected goniometer slip (flagged, not corrected) and every trial warning."""
    rows, warnings = [], []
    cell = _Notes().cell  # the detector always gives all three numbers: no footnotes needed
    for trial in doc.get("trials") or ():
        if not isinstance(trial, Mapping):
            continue
        onset = trial.get("stim_on_s")
        for slip in trial.get("slips") or ():
            t_s = slip.get("t_s")
            rel = None if _is_missing(t_s) or _is_missing(onset) else t_s - onset
            step = slip.get("step_deg")
            rows.append([_text(trial.get("trial")), cell(t_s, 3), cell(rel, 3),
                         {**cell(step), "text": _DASH if _is_missing(step) else f"{step:+.2f}"},
                         cell(slip.get("score"), 1)])
        warnings += [f"{trial.get('trial')}: {w}" for w in trial.get("warnings") or ()]
    return {"slips": _table(["Test", "time (s, trial clock)", "time from onset (s)",
                             "step (deg)", "score"], rows) if rows else None,
            "warnings": warnings}


def _reference_trial(doc: Mapping, closed: Sequence[Mapping], ctx: Mapping) -> str | None:
    wanted = ctx["reference_trials"].get(f"{doc.get('volunteer')}/{doc.get('session')}")
    ids = [t.get("trial") for t in closed]
    if wanted in ids:
        return wanted
    return ids[0] if ids else None


def _correlation_section(doc: Mapping, corr_df: pd.DataFrame, ctx: Mapping) -> dict:
    """Within-leg (-arm) correlation against a reference trial (source Tables 5, 8, 10, 17, 19)."""
    closed = [t for t in doc.get("trials") or () if t.get("kind") == "closed_loop"]
    reference = _reference_trial(doc, closed, ctx)
    vol, ses = doc.get("volunteer"), doc.get("session")
    if corr_df is None or corr_df.empty:
        lookup = {}
    else:
        same = corr_df[(corr_df["volunteer_a"] == vol) & (corr_df["volunteer_b"] == vol)
                       & (corr_df["session_a"] == ses) & (corr_df["session_b"] == ses)]
        lookup = pair_lookup(same)
    if reference is None or len(closed) < 2:
        return {"available": False, "reason": f"needs at least two closed-loop trials, "
                f"this session has {len(closed)}", "reference": reference}
    if not lookup:
        return {"available": False, "reference": reference,
                "reason": "no trajectory correlations for this session in correlations.csv"}
    notes = _Notes()
    ref_key = (vol, ses, reference)
    rows = []
    for trial in closed:
        if trial.get("trial") == reference:
            continue
        r, n, why = lookup.get((ref_key, (vol, ses, trial.get("trial"))),
                               (math.nan, 0, "no trajectory"))
        rows.append([_text(f"{reference} & {trial.get('trial')}"),
                     notes.cell(r, why or _NO_REASON, 4), _text(n)])
    ids = [t.get("trial") for t in closed]
    matrix_rows = []
    matrix = np.full((len(ids), len(ids)), math.nan)
    for i, a in enumerate(ids):
        row = [_text(a)]
        for j, b in enumerate(ids):
            value, _, why = (1.0, 0, None) if a == b else lookup.get(
                ((vol, ses, a), (vol, ses, b)), (math.nan, 0, "no trajectory"))
            matrix[i, j] = value
            row.append(notes.cell(value, why or _NO_REASON, 3))
        matrix_rows.append(row)
    return {
        "available": True, "reason": None, "reference": reference,
        "table": _table(["pair", "correlation factor r", "n (samples)"], rows, notes),
        "matrix": _table(["", *ids], matrix_rows),
        "ids": ids, "values": matrix,
    }


def _session_view(doc: Mapping, corr_df: pd.DataFrame, ctx: Mapping, index: int) -> dict:
    trials = [t for t in doc.get("trials") or () if isinstance(t, Mapping)]
    closed = [t for t in trials if t.get("kind") == "closed_loop"]
    label = f"{doc.get('volunteer')} / {doc.get('session')} ({doc.get('side')} {doc.get('joint')})"
    inclusion = _inclusion([doc], [trials])
    view = {
        "anchor": f"session-{index}",
        "name": doc.get("session"), "side": doc.get("side"), "joint": doc.get("joint"),
        "limb": _limb(doc),
        "condition": doc.get("condition"), "label": label, "inclusion": inclusion,
        "closed_inclusion": _inclusion([doc], [closed]),
        "trials_table": _trials_source_table(doc),
        "fits_table": _fits_table(doc),
        "plant_table": _plant_table(doc), "plant_reason": _missing_reason(doc, "plant"),
        "pi_table": _pi_table(doc), "pi_reason": _missing_reason(doc, "pi_design"),
        "recommended_table": _recommended_table(doc),
        "recommended_reason": _missing_reason(doc, "recommended"),
        "replay_table": _replay_table(doc),
        "data_quality": _data_quality(doc),
        "excluded": _excluded_rows(doc),
        "failed_trials": _failed_trials(doc),
        "params": _params_rows(doc.get("params")),
        "smoothing_table": _smoothing_table(doc),
        "conventions": _conventions(doc),
    }
    view["overlay_img"] = figures.fig_to_data_uri(
        figures.overlay_figure(trials, title=f"{label}: angle and voltage from onset"))
    corr = _correlation_section(doc, corr_df, ctx)
    corr["img"] = None
    if corr["available"] and len(corr["ids"]) >= 3:  # two trials: the table says it all
        corr["img"] = figures.fig_to_data_uri(figures.heatmap_figure(
            corr["ids"], corr["values"], title=f"{label}: within-{_limb(doc)} correlation"))
    view["correlation"] = corr
    plant = _section(doc, "plant")
    source = next((t for t in trials if t.get("trial") == plant.get("source_trial")), None)
    source = source or next((t for t in trials if t.get("kind") == "open_loop"), None)
    view["model_trial"] = source.get("trial") if source else None
    view["model_img"] = figures.fig_to_data_uri(figures.model_figure(
        source, plant, title=f"{label}: measured vs model on {source.get('trial')}")) if source else None
    has_replay = any(_section(t, "trajectory").get(k) for t in closed
                     for k in ("replay_deg", "recommended_deg"))
    view["replay_img"] = figures.fig_to_data_uri(figures.replay_figure(
        closed, title=f"{label}: recorded vs recommended controller")) if has_replay else None
    view["fatigue_img"] = figures.fig_to_data_uri(figures.fatigue_figure(
        [str(t.get("trial")) for t in closed],
        [_section(t, "metrics").get("delta_v_vpp") for t in closed],
        [_section(t, "metrics").get("delta_v_measured_vpp") for t in closed],
        title=f"{label}: voltage rise per trial")) if closed else None
    return view


def _smoothing_table(doc: Mapping) -> dict:
    notes = _Notes()
    rows = []
    for trial in doc.get("trials") or ():
        sm = _section(trial, "smoothing")
        rows.append([_text(trial.get("trial")), _text(sm.get("model")),
                     notes.cell(sm.get("q"), _NO_REASON, 4), notes.cell(sm.get("r"), _NO_REASON, 4),
                     _text(len(sm.get("gaps") or ())), notes.cell(trial.get("log_period_s"), _NO_REASON, 3),
                     notes.cell(trial.get("stim_on_s"), _NO_REASON), notes.cell(trial.get("stim_off_s"), _NO_REASON),
                     _text(trial.get("antagonist_ratio"))])
    return _table(["Test", "smoother model", "q (process noise)", "r (measurement noise, deg²)",
                   "gaps", "log period (s)", "stim on (s)", "stim off (s)", "antagonist ratio"],
                  rows, notes)


def _conventions(doc: Mapping) -> list[str]:
    out = [
        "Time is measured from the stimulation onset of each trial (trajectory.t_s = 0).",
        "Angles are relative to the pre-stimulus baseline, in degrees.",
        "EMD: onset to start of movement; first passage (PPM): onset to the first crossing of "
        "the target; settling (TA): onset until the angle stays in the settling band around the "
        "target; ΔV: rise of the stimulation amplitude from reaching the target to the end of "
        "stimulation (Vpp).",
        "Kc, Tc: PI controller C(s) = Kc (Tc s + 1) / s as entered in the controller.",
        "Measured-vs-model curves are simulated by the report from the trial's commanded "
        "amplitude with the stored parameters (zero-order hold, zero initial state).",
    ]
    conventions = {
        str(_section(t, "arx").get("delay_convention"))
        for t in doc.get("trials") or () if _section(t, "arx").get("delay_convention")
    }
    out += [f"ARX delay convention: {c}." for c in sorted(conventions)]
    return out


def render_volunteer_report(volunteer: str, docs: Sequence[Mapping], *, trials_df: pd.DataFrame,
                            corr_df: pd.DataFrame, context: Mapping | None = None) -> str:
    """HTML report of one volunteer: every session (leg or arm) with its trials, fits, designs, replays.

    Parameters
    ----------
    volunteer : str
        Volunteer id (rendered as text).
    docs : sequence of dict
        This volunteer's analysis.json documents, one per session (others are ignored).
    trials_df : DataFrame
        :func:`pipeline.report.tables.trials_table` (for the N printed in the header).
    corr_df : DataFrame
        :func:`pipeline.report.tables.correlation_table`.
    context : dict, optional
        See the module docstring.
    """
    ctx = _context(context)
    docs = [d for d in docs if d.get("volunteer") == volunteer]
    sessions = [_session_view(doc, corr_df, ctx, i) for i, doc in enumerate(docs)]
    n_rows = int((trials_df["volunteer"] == volunteer).sum()) if len(trials_df) else 0
    provenance = _provenance(docs, ctx)
    return _render(
        "volunteer.html.j2", title=f"fes-pipeline report: {volunteer}", volunteer=volunteer,
        sessions=sessions, n_sessions=len(docs), n_trials=n_rows,
        inclusion=_inclusion(docs, [d.get("trials") or () for d in docs]),
        provenance=provenance, ctx=ctx,
    )


def _provenance(docs: Sequence[Mapping], ctx: Mapping) -> dict:
    rows = []
    for doc in docs:
        key = f"{doc.get('volunteer')}/{doc.get('session')}"
        rows.append([_text(doc.get("volunteer")), _text(doc.get("session")),
                     _text(doc.get("schema")), _text(doc.get("version")),
                     _text(ctx["input_hashes"].get(key))])
    return {"tool_version": ctx["tool_version"], "generated": ctx["generated"],
            "table": _table(["volunteer", "session", "schema", "analysed with", "input hash"], rows)}


# ---------------------------------------------------------------------------------------------
# Cohort report

_TRENDS = (("kc", "ppm_s", "Kc", "first passage PPM (s)"),
           ("kc", "overshoot_deg", "Kc", "overshoot (deg)"),
           ("tc", "settling_s", "Tc (s)", "settling TA (s)"),
           ("tc", "emd_s", "Tc (s)", "EMD (s)"))
_GROUP_METRICS = (("emd_s", "EMD (s)"), ("ppm_s", "first passage (s)"),
                  ("overshoot_deg", "overshoot (deg)"), ("settling_s", "settling (s)"),
                  ("delta_v_vpp", "ΔV (Vpp)"))


def _muscle_group(muscles) -> str:
    text = "" if _is_missing(muscles) else str(muscles).replace(" ", "").lower()
    if text in {"q", "quadriceps"}:
        return "q"
    if text.startswith("q+") or "hamstring" in text:
        return "q+i"
    return text or "unknown"


def _rows_inclusion(frame: pd.DataFrame) -> str:
    parts = []
    for (vol, ses), group in frame.groupby(["volunteer", "session"], sort=False):
        parts.append(f"{vol}/{ses}: {', '.join(map(str, group['trial']))}")
    n, nv = len(frame), frame["volunteer"].nunique()
    return (f"N = {n} trial{'s' if n != 1 else ''} from {nv} volunteer{'s' if nv != 1 else ''}"
            + (": " + "; ".join(parts) if parts else ""))


def _trends(closed: pd.DataFrame) -> tuple[list[dict], dict]:
    panels, rows = [], []
    notes = _Notes()
    for xkey, ykey, xlabel, ylabel in _TRENDS:
        complete = closed[closed[xkey].notna() & closed[ykey].notna()]
        stat = spearman(closed[xkey], closed[ykey])
        panels.append({"x": closed[xkey].to_numpy(dtype=float, na_value=np.nan),
                       "y": closed[ykey].to_numpy(dtype=float, na_value=np.nan),
                       "groups": list(closed["volunteer"]), "xlabel": xlabel,
                       "ylabel": ylabel, "stat": stat})
        rows.append([_text(f"{ylabel} vs {xlabel}"), notes.cell(stat.rho, stat.reason, 3),
                     notes.cell(stat.p, stat.reason, 4), _text(stat.n),
                     _text(_rows_inclusion(complete))])
    return panels, _table(["relation", "Spearman rho", "p (two-sided)", "N", "trials included"],
                          rows, notes)


def _groups(closed: pd.DataFrame) -> tuple[dict, dict]:
    groups: dict[str, dict[str, np.ndarray]] = {}
    labels = closed["muscles"].map(_muscle_group)
    order = [g for g in ("q", "q+i") if (labels == g).any()]
    order += [g for g in dict.fromkeys(labels) if g not in order]
    notes = _Notes()
    rows = []
    for g in order:
        sub = closed[labels == g]
        groups[g] = {k: sub[k].to_numpy(dtype=float, na_value=np.nan) for k, _ in _GROUP_METRICS}
        row = [_text(g), _text(len(sub))]
        for key, _ in _GROUP_METRICS:
            values = sub[key].dropna()
            row.append(notes.cell(float(values.median()) if len(values) else None,
                                  "no trial of this group has the metric", 2))
            row.append(_text(len(values)))
        row.append(_text(_rows_inclusion(sub)))
        rows.append(row)
    headers = ["muscles", "trials"]
    for _, label in _GROUP_METRICS:
        headers += [f"median {label}", "N"]
    headers.append("trials included")
    return groups, _table(headers, rows, notes)


def _plants(docs: Sequence[Mapping]) -> tuple[list[tuple[str, list]], dict]:
    notes = _Notes()
    rows, kp, tp, delay = [], [], [], []
    for doc in docs:
        plant = _section(doc, "plant")
        reason = None if plant else _missing_reason(doc, "plant")
        reasons = _section(plant, "reasons")
        kp.append(plant.get("kp_deg_per_v"))
        tp.append(plant.get("tp_s"))
        delay.append(plant.get("delay_s"))
        rows.append([_text(doc.get("volunteer")), _text(doc.get("session")),
                     _text(plant.get("source_trial")),
                     *_cells(notes, plant, _FIT_CELLS,
                             lambda key, why=reason, rs=reasons: why or rs.get(key, _NO_REASON))])
    panels = [("Kp (deg/Vpp)", kp), ("Tp (s)", tp), ("delay (s)", delay)]
    return panels, _table(["volunteer", "session", "identified on", "Kp (deg/Vpp)", "Tp (s)",
                           "delay (s)", "fit (%)"], rows, notes)


def _cohort_heatmap(docs: Sequence[Mapping], corr_df: pd.DataFrame) -> tuple[list[str], np.ndarray, list]:
    keys, labels = [], []
    for doc in docs:
        for trial in doc.get("trials") or ():
            if trial.get("kind") == "closed_loop":
                keys.append((doc.get("volunteer"), doc.get("session"), trial.get("trial")))
                labels.append(_trial_label(doc, trial))
    lookup = pair_lookup(corr_df) if corr_df is not None and len(corr_df) else {}
    present = {k for pair in lookup for k in pair}
    kept = [i for i, k in enumerate(keys) if k in present]
    keys = [keys[i] for i in kept]
    labels = [labels[i] for i in kept]
    matrix = np.full((len(keys), len(keys)), math.nan)
    for i, a in enumerate(keys):
        for j, b in enumerate(keys):
            matrix[i, j] = 1.0 if i == j else lookup.get((a, b), (math.nan, 0, None))[0]
    return labels, matrix, keys


def render_cohort_report(docs: Sequence[Mapping], *, trials_df: pd.DataFrame,
                         corr_df: pd.DataFrame, run_doc: Mapping | None = None,
                         context: Mapping | None = None) -> str:
    """HTML report of the whole cohort: correlations, trends, muscle groups, plant distributions.

    Every figure and table states N and the volunteers and trials it includes.

    Parameters
    ----------
    docs : sequence of dict
        All analysis.json documents.
    trials_df : DataFrame
        :func:`pipeline.report.tables.trials_table` of ``docs``.
    corr_df : DataFrame
        :func:`pipeline.report.tables.correlation_table` of ``docs``.
    run_doc : dict, optional
        run.json (for the version, timings and input hashes printed at the end).
    context : dict, optional
        See the module docstring.
    """
    ctx = _context(context)
    run_doc = run_doc or {}
    volunteers = list(dict.fromkeys(d.get("volunteer") for d in docs))
    closed = trials_df[trials_df["kind"] == "closed_loop"].reset_index(drop=True)
    labels, matrix, keys = _cohort_heatmap(docs, corr_df)
    heat_frame = pd.DataFrame(keys, columns=["volunteer", "session", "trial"])
    heatmap = {
        "img": figures.fig_to_data_uri(figures.heatmap_figure(
            labels, matrix, title=f"Onset-aligned trajectory correlation, N = {len(labels)} trials")),
        "inclusion": _rows_inclusion(heat_frame),
    }
    panels, trends_table = _trends(closed)
    trends = {"img": figures.fig_to_data_uri(figures.trends_figure(
        panels, title=f"Metrics vs controller settings, closed-loop trials, N = {len(closed)}")),
        "table": trends_table, "inclusion": _rows_inclusion(closed)}
    groups, groups_table = _groups(closed)
    names = [MUSCLE_CODES[g].label if g in MUSCLE_CODES else g for g in groups]
    coded = " vs ".join(f"{n} ({g})" for n, g in zip(names, groups, strict=True)) or "muscle groups"
    muscles = {"img": figures.fig_to_data_uri(figures.groups_figure(
        _GROUP_METRICS, groups, title=f"{coded[:1].upper()}{coded[1:]}, "
        f"N = {len(closed)} closed-loop trials")), "table": groups_table,
        "inclusion": _rows_inclusion(closed),
        "heading": (" vs ".join(names) or "muscle groups").capitalize()}
    plant_panels, plant_table = _plants(docs)
    n_plants = sum(1 for d in docs if _section(d, "plant"))
    plants = {"img": figures.fig_to_data_uri(figures.distributions_figure(
        plant_panels, title=f"Identified plants, N = {n_plants} sessions")), "table": plant_table,
        "inclusion": "; ".join(f"{d.get('volunteer')}/{d.get('session')}" for d in docs
                               if _section(d, "plant")), "n": n_plants}
    roster_rows = []
    for vol in volunteers:
        vdocs = [d for d in docs if d.get("volunteer") == vol]
        roster_rows.append([
            {"text": vol, "note": None, "cls": "text", "href": volunteer_filename(vol)},
            _text(len(vdocs)),
            _text("; ".join(f"{d.get('session')} ({d.get('side')}): "
                            + ", ".join(str(t.get("trial")) for t in d.get("trials") or ())
                            for d in vdocs)),
        ])
    roster = _table(["volunteer", "sessions", "trials"], roster_rows)
    hashes = {f"{s.get('volunteer')}/{s.get('session')}": s.get("input_hash")
              for s in run_doc.get("sessions") or () if isinstance(s, Mapping)}
    ctx["input_hashes"] = {**hashes, **ctx["input_hashes"]}
    return _render(
        "cohort.html.j2", title="fes-pipeline cohort report", n_volunteers=len(volunteers),
        n_sessions=len(docs), n_trials=len(trials_df), n_closed=len(closed),
        inclusion=_rows_inclusion(trials_df), roster=roster, heatmap=heatmap, trends=trends,
        muscles=muscles, plants=plants, params=_cohort_params(docs),
        provenance=_provenance(docs, ctx), run=_run_summary(run_doc), ctx=ctx,
    )


def _cohort_params(docs: Sequence[Mapping]) -> list[dict]:
    """The thresholds of every distinct parameter set, with the sessions that used it."""
    sets: dict[str, dict] = {}
    for doc in docs:
        rows = _params_rows(doc.get("params"))
        key = json.dumps(rows)
        entry = sets.setdefault(key, {"rows": rows, "sessions": []})
        entry["sessions"].append(f"{doc.get('volunteer')}/{doc.get('session')}")
    return list(sets.values())


def _run_summary(run_doc: Mapping) -> dict:
    sessions = [s for s in run_doc.get("sessions") or () if isinstance(s, Mapping)]
    rows = []
    for s in sessions:
        stages = s.get("stages") if isinstance(s.get("stages"), Mapping) else {}
        rows.append([_text(s.get("volunteer")), _text(s.get("session")), _text(s.get("status")),
                     _text(s.get("error")), _text(", ".join(f"{k} {_num(v, 2)} s" for k, v in stages.items())),
                     _text(s.get("input_hash"))])
    return {"version": run_doc.get("version"), "started": run_doc.get("started"),
            "finished": run_doc.get("finished"), "available": bool(run_doc),
            "table": _table(["volunteer", "session", "status", "error", "stages", "input hash"], rows)}


# ---------------------------------------------------------------------------------------------
# Index


def render_index(volunteers: Sequence[str], *, run_doc: Mapping | None = None,
                 context: Mapping | None = None) -> str:
    """``index.html``: links to the cohort and volunteer reports, and every failed session.

    Parameters
    ----------
    volunteers : sequence of str
        Volunteers with a report (linked via :func:`volunteer_filename`).
    run_doc : dict, optional
        run.json: ``{"sessions": [{"volunteer", "session", "status", "error", ...}]}``.
    context : dict, optional
        See the module docstring.
    """
    ctx = _context(context)
    run_doc = run_doc or {}
    sessions = [s for s in run_doc.get("sessions") or () if isinstance(s, Mapping)]
    failed = [[_text(s.get("volunteer")), _text(s.get("session")), _text(s.get("path")),
               _text(s.get("status")), _text(s.get("error"))]
              for s in sessions if s.get("status") == "failed"]
    links = [{"name": v, "href": volunteer_filename(v),
              "sessions": [s.get("session") for s in sessions if s.get("volunteer") == v]}
             for v in volunteers]
    counts = {k: sum(1 for s in sessions if s.get("status") == k) for k in ("ok", "failed", "skipped")}
    outputs = []
    for s in sessions:
        if s.get("status") == "failed":
            continue
        vol, ses = str(s.get("volunteer")), str(s.get("session"))
        outputs.append({"label": f"{vol} / {ses}", "links": [
            (kind, f"../{kind}/{quote(vol, safe='')}/{quote(ses, safe='')}{suffix}")
            for kind, suffix in (("analysis", ".json"), ("mcap", ".mcap"), ("rerun", ".rrd"))]})
    return _render(
        "index.html.j2", title="fes-pipeline reports", links=links,
        failed=_table(["volunteer", "session", "path", "status", "error"], failed),
        counts=counts, n_sessions=len(sessions), run=_run_summary(run_doc), ctx=ctx,
        outputs=outputs, tables=[(name, f"../tables/{name}") for name in _TABLE_FILES],
    )

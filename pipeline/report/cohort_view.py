"""Builders of the sections of the cohort page and the index (see :mod:`pipeline.report.sections`).

Each builder takes a :class:`CohortView` and returns what its template block reads. The cohort
statistics (trends, group medians, correlations) are read from the tables stage's outputs; the
builders arrange them and render the four cohort figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from urllib.parse import quote

import numpy as np
import pandas as pd

from pipeline.analysis.correlation import CORRELATION_RULE
from pipeline.columns import column
from pipeline.constants import MUSCLE_CODES
from pipeline.report import figures
from pipeline.report.cells import NO_REASON, Notes, link, section, table, text
from pipeline.report.session_view import FIT_CELLS, missing_reason, params_rows
from pipeline.report.tables import pair_lookup

#: Files of ``OUT/tables/`` linked from the index.
TABLE_FILES = ("trials.csv", "trials.parquet", "correlations.csv", "trends.csv", "groups.csv")
def label(key: str) -> str:
    """Return the header (label and unit) of a trials.csv column from COLUMNS, else the key."""
    try:
        return column(key).header
    except KeyError:
        return key


@dataclass
class CohortView:
    """What the builders of the cohort page and the index read.

    Parameters
    ----------
    docs : sequence of dict
        Every analysis document of the run.
    trials : DataFrame
        ``OUT/tables/trials.csv``.
    correlations : DataFrame
        ``OUT/tables/correlations.csv``.
    trends, groups : DataFrame
        ``OUT/tables/trends.csv`` and ``groups.csv`` (the cohort statistics of the tables stage,
        :func:`pipeline.analysis.cohort.cohort_trends` and ``group_medians``).
    run : dict
        The run summary (sessions, statuses, input hashes, stages, start time).
    context : dict
        Page context (see :mod:`pipeline.report.html`).
    names : sequence of str, optional
        The volunteers (default: those of ``docs``; the index has names but no documents).
    """

    docs: Sequence[Mapping]
    trials: pd.DataFrame
    correlations: pd.DataFrame
    trends: pd.DataFrame
    groups: pd.DataFrame
    run: Mapping = field(default_factory=dict)
    context: Mapping = field(default_factory=dict)
    names: Sequence[str] | None = None

    @property
    def closed(self) -> pd.DataFrame:
        """The closed-loop rows of trials.csv."""
        if not len(self.trials):
            return self.trials
        return self.trials[self.trials["kind"] == "closed_loop"].reset_index(drop=True)

    @property
    def volunteers(self) -> list[str]:
        """Volunteer ids in document order."""
        if self.names is not None:
            return list(self.names)
        return list(dict.fromkeys(str(d.get("volunteer")) for d in self.docs))

    @property
    def sessions(self) -> list[Mapping]:
        """The run summary's session entries."""
        return [s for s in self.run.get("sessions") or () if isinstance(s, Mapping)]


def rows_inclusion(frame: pd.DataFrame) -> str:
    """Return ``N = 5 trials from 2 volunteers: V01/s1: t01, t02; ...`` of trials.csv rows."""
    parts = []
    if len(frame):
        for (vol, ses), group in frame.groupby(["volunteer", "session"], sort=False):
            parts.append(f"{vol}/{ses}: {', '.join(map(str, group['trial']))}")
    n = len(frame)
    nv = frame["volunteer"].nunique() if len(frame) else 0
    return (f"N = {n} trial{'s' if n != 1 else ''} from {nv} volunteer{'s' if nv != 1 else ''}"
            + (": " + "; ".join(parts) if parts else ""))


def _volunteer_filename(volunteer: str) -> str:
    from pipeline.report.html import volunteer_filename

    return volunteer_filename(volunteer)


# ---------------------------------------------------------------------------------------------
# cohort page


def build_summary(view: CohortView) -> dict:
    """N of volunteers, sessions and trials, and the roster linking every volunteer page."""
    rows = []
    for vol in view.volunteers:
        vdocs = [d for d in view.docs if str(d.get("volunteer")) == vol]
        rows.append([
            link(vol, _volunteer_filename(vol)), text(len(vdocs)),
            text("; ".join(f"{d.get('session')} ({d.get('side')}): "
                           + ", ".join(str(t.get("trial")) for t in d.get("trials") or ())
                           for d in vdocs)),
        ])
    return {"n_volunteers": len(view.volunteers), "n_sessions": len(view.docs),
            "n_trials": len(view.trials), "n_closed": len(view.closed),
            "inclusion": rows_inclusion(view.trials),
            "roster": table(["volunteer", "sessions", "trials"], rows)}


def build_heatmap(view: CohortView) -> dict:
    """Cross-volunteer correlation of every pair of closed-loop trials (from correlations.csv)."""
    keys, labels = [], []
    for doc in view.docs:
        for trial in doc.get("trials") or ():
            if trial.get("kind") == "closed_loop":
                keys.append((doc.get("volunteer"), doc.get("session"), trial.get("trial")))
                labels.append(f"{doc.get('volunteer')}/{doc.get('session')}/{trial.get('trial')}")
    lookup = pair_lookup(view.correlations) if len(view.correlations) else {}
    present = {k for pair in lookup for k in pair}
    kept = [i for i, k in enumerate(keys) if k in present]
    keys, labels = [keys[i] for i in kept], [labels[i] for i in kept]
    matrix = np.array([[1.0 if i == j else lookup.get((a, b), (math.nan, 0, None))[0]
                        for j, b in enumerate(keys)] for i, a in enumerate(keys)]).reshape(
        len(keys), len(keys))
    lo, hi = figures.correlation_scale(matrix) if len(keys) else (-1.0, 1.0)
    inclusion = rows_inclusion(pd.DataFrame(keys, columns=["volunteer", "session", "trial"]))
    fig = figures.heatmap_figure(
        labels, matrix, title=f"Onset-aligned trajectory correlation, N = {len(labels)} trials")
    numbers = ("values written in the cells" if len(keys) <= figures.MAX_ANNOTATED
               else f"more than {figures.MAX_ANNOTATED} trials: values in correlations.csv")
    return {"figure": figures.figure_entry(fig, f"correlation heatmap of {len(keys)} trials"),
            "inclusion": inclusion, "rule": CORRELATION_RULE,
            "scale": f"Colour scale r = {lo:.3f} to {hi:.3f}, the range of the off-diagonal "
                     f"values ({numbers})." if len(keys) else ""}


def _float(value) -> float | None:
    return None if value is None or pd.isna(value) else float(value)


def _reason(value) -> str | None:
    return None if value is None or pd.isna(value) else str(value)


def _column(frame: pd.DataFrame, key: str) -> np.ndarray:
    if key not in frame.columns:
        return np.full(len(frame), np.nan)
    return pd.to_numeric(frame[key], errors="coerce").to_numpy(dtype=float, na_value=np.nan)


#: The trends method whose rho titles a scatter panel (the clustered one, DESIGN.md section 6).
PANEL_METHOD = "spearman_within"


def _trend_panels(view: CohortView) -> list[dict]:
    """One scatter panel per (metric, predictor) of trends.csv, titled by :data:`PANEL_METHOD`."""
    closed, trends = view.closed, view.trends
    panels = []
    pairs = list(dict.fromkeys(zip(trends["metric"], trends["predictor"], strict=True)))
    for metric, predictor in pairs:
        rows = trends[(trends["metric"] == metric) & (trends["predictor"] == predictor)]
        chosen = rows[rows["method"] == PANEL_METHOD]
        row = (chosen if len(chosen) else rows).iloc[0]
        panels.append({"x": _column(closed, predictor), "y": _column(closed, metric),
                       "groups": list(closed["volunteer"]) if len(closed) else [],
                       "xlabel": label(predictor),
                       "ylabel": label(metric), "method": str(row["method"]),
                       "rho": _float(row["estimate"]), "p": _float(row["p_holm"]),
                       "n": int(row["n_trials"]), "reason": _reason(row["reason"])})
    return panels


def build_trends(view: CohortView) -> dict:
    """Show trends.csv: one row per metric and setting, a column pair per method, the scatter.

    The scatter has one panel per metric and setting, titled with its :data:`PANEL_METHOD` row.
    """
    trends = view.trends
    methods = list(dict.fromkeys(trends["method"])) if len(trends) else []
    pairs = list(dict.fromkeys(zip(trends["metric"], trends["predictor"], strict=True))) \
        if len(trends) else []
    notes = Notes()
    rows = []
    for metric, predictor in pairs:
        sub = trends[(trends["metric"] == metric) & (trends["predictor"] == predictor)]
        row = [text(label(metric)), text(label(predictor))]
        for method in methods:
            hit = sub[sub["method"] == method]
            r = hit.iloc[0] if len(hit) else None
            reason = "not computed by this method" if r is None else _reason(r["reason"])
            est = None if r is None else _float(r["estimate"])
            cell = notes.cell(est, reason, 3)
            lo, hi = (None, None) if r is None else (_float(r["ci_low"]), _float(r["ci_high"]))
            if est is not None and lo is not None and hi is not None:
                cell["text"] = f"{est:.3f} [{lo:.3f}, {hi:.3f}]"
            row += [cell, notes.cell(None if r is None else _float(r["p_holm"]), reason, 4)]
        first = sub.iloc[0]
        row.append(text(f"{int(first['n_trials'])} / {int(first['n_volunteers'])}"))
        rows.append(row)
    headers = ["metric", "setting"]
    for method in methods:
        headers += [f"{method}: estimate [95 % CI]", f"{method}: p (Holm)"]
    headers.append("trials / volunteers")
    statistics = [f"{m}: {trends.loc[trends['method'] == m, 'statistic'].iloc[0]}"
                  for m in methods]
    panels = _trend_panels(view)
    fig = figures.trends_figure(
        panels, title=f"Metrics vs controller settings, closed-loop trials, N = {len(view.closed)}")
    return {"figure": figures.figure_entry(fig, f"{len(panels)} metric-vs-setting scatter panels"),
            "table": table(headers, rows, notes), "statistics": statistics,
            "inclusion": rows_inclusion(view.closed), "panel_method": PANEL_METHOD}


def _groups_of_trials(closed: pd.DataFrame) -> pd.Series:
    """Return the muscle group of every closed-loop row, as the tables stage groups them."""
    from pipeline.analysis.cohort import muscle_group

    if not len(closed):
        return pd.Series([], dtype="string")
    return closed["muscles"].map(muscle_group)


def build_groups(view: CohortView) -> dict:
    """Muscle groups compared: the medians and quartiles of groups.csv, every trial as a dot."""
    closed, groups = view.closed, view.groups
    names = list(dict.fromkeys(groups["group"])) if len(groups) else []
    metrics = list(dict.fromkeys(groups["metric"])) if len(groups) else []
    labels = _groups_of_trials(closed)
    values = {g: {m: _column(closed[(labels == g).to_numpy()], m) for m in metrics} for g in names}
    notes = Notes()
    rows = []
    for g in names:
        sub = groups[groups["group"] == g].set_index("metric")
        row = [text(g)]
        for m in metrics:
            med, q25, q75 = (_float(sub.loc[m, k]) for k in ("median", "q25", "q75"))
            cell = notes.cell(med, _reason(sub.loc[m, "reason"]) or NO_REASON, 2)
            if med is not None and q25 is not None and q75 is not None:
                cell["text"] = f"{med:.2f} [{q25:.2f}, {q75:.2f}]"
            row += [cell, text(f"{int(sub.loc[m, 'n_trials'])} / "
                               f"{int(sub.loc[m, 'n_volunteers'])}")]
        rows.append(row)
    headers = ["muscles"]
    for m in metrics:
        headers += [f"median [q25, q75] {label(m)}", "trials / volunteers"]
    spelled = [MUSCLE_CODES[g].label if g in MUSCLE_CODES else g for g in names]
    coded = " vs ".join(f"{n} ({g})" for n, g in zip(spelled, names, strict=True)) or "muscle groups"
    fig = figures.groups_figure([(m, label(m)) for m in metrics], values,
                                title=f"{coded[:1].upper()}{coded[1:]}, "
                                      f"N = {len(closed)} closed-loop trials")
    small = [g for g in names if int((labels == g).sum()) < figures.MIN_N_SUMMARY]
    alt = f"muscle groups compared: {coded}" + (
        f"; dots only for {', '.join(small)} (N < {figures.MIN_N_SUMMARY})" if small else "")
    return {"figure": figures.figure_entry(fig, alt), "table": table(headers, rows, notes),
            "inclusion": rows_inclusion(closed),
            "title": (" vs ".join(spelled) or "muscle groups").capitalize(), "dots_only": small}


def build_plants(view: CohortView) -> dict:
    """Show the identified plant of every session and their distributions."""
    notes = Notes()
    rows, kp, tp, delay = [], [], [], []
    for doc in view.docs:
        plant = section(doc, "plant")
        why = None if plant else missing_reason(doc, "plant")
        reasons = section(plant, "reasons")
        kp.append(plant.get("kp_deg_per_v"))
        tp.append(plant.get("tp_s"))
        delay.append(plant.get("delay_s"))
        rows.append([text(doc.get("volunteer")), text(doc.get("session")),
                     text(plant.get("source_trial")),
                     *[notes.cell(plant.get(key), why or reasons.get(key, NO_REASON), digits)
                       for key, digits in FIT_CELLS]])
    n = sum(1 for d in view.docs if section(d, "plant"))
    style = "histograms" if n >= figures.MIN_N_SUMMARY else \
        f"dots, one per session (N < {figures.MIN_N_SUMMARY}: no histogram)"
    fig = figures.distributions_figure(
        [("Kp (deg/Vpp)", kp), ("Tp (s)", tp), ("delay (s)", delay)],
        title=f"Identified plants, N = {n} sessions")
    return {"figure": figures.figure_entry(fig, f"plant parameters of {n} sessions: {style}"),
            "table": table(["volunteer", "session", "identified on", "Kp (deg/Vpp)", "Tp (s)",
                            "delay (s)", "fit (%)"], rows, notes),
            "inclusion": "; ".join(f"{d.get('volunteer')}/{d.get('session')}" for d in view.docs
                                   if section(d, "plant")), "n": n}


def build_params(view: CohortView) -> dict:
    """List the thresholds of every distinct parameter set, with the sessions that used it."""
    sets: dict[str, dict] = {}
    for doc in view.docs:
        rows = params_rows(doc.get("params"))
        entry = sets.setdefault(repr(rows), {"rows": rows, "sessions": []})
        entry["sessions"].append(f"{doc.get('volunteer')}/{doc.get('session')}")
    return {"sets": list(sets.values())}


# ---------------------------------------------------------------------------------------------
# provenance and run summary (cohort page and index)


def _stages_text(entry: Mapping) -> str:
    """Return ``ingest ran 2.04 s, analyze skipped (cached)`` of a run summary session entry."""
    log = [e for e in entry.get("log") or () if isinstance(e, Mapping)]
    if log:
        parts = []
        for e in log:
            seconds = e.get("seconds")
            took = f" {seconds:.2f} s" if isinstance(seconds, int | float) else ""
            action = {"skipped": "skipped (cached)"}.get(e.get("action"), e.get("action"))
            parts.append(f"{e.get('stage')} {action}{took if e.get('action') == 'ran' else ''}")
        return ", ".join(parts)
    from pipeline.run.stages import SESSION_STAGES  # run order (the summary sorts its keys)

    stages = entry.get("stages") if isinstance(entry.get("stages"), Mapping) else {}
    order = [k for k in SESSION_STAGES if k in stages] + [k for k in stages
                                                          if k not in SESSION_STAGES]
    return ", ".join(f"{k} {stages[k]:.2f} s" if isinstance(stages[k], int | float)
                     else f"{k} {stages[k]}" for k in order)


def run_summary(run: Mapping) -> dict:
    """Summarise the run: its start, the end of its session stages, each session's stages."""
    rows = []
    for s in [s for s in run.get("sessions") or () if isinstance(s, Mapping)]:
        rows.append([text(s.get("volunteer")), text(s.get("session")), text(s.get("status")),
                     text(s.get("error")), text(_stages_text(s) or None),
                     text(s.get("input_hash"))])
    return {"available": bool(run), "version": run.get("version"),
            "started": run.get("started"), "finished": run.get("finished"),
            "table": table(["volunteer", "session", "status", "error", "stages", "input hash"],
                           rows)}


def provenance(docs: Sequence[Mapping], context: Mapping) -> dict:
    """Tool version and, per session, the document's schema, version and input hash."""
    hashes = context.get("input_hashes", {})
    rows = [[text(d.get("volunteer")), text(d.get("session")), text(d.get("schema")),
             text(d.get("version")), text(hashes.get(f"{d.get('volunteer')}/{d.get('session')}"))]
            for d in docs]
    return {"tool_version": context.get("tool_version"), "generated": context.get("generated"),
            "table": table(["volunteer", "session", "schema", "analysed with", "input hash"], rows)}


# ---------------------------------------------------------------------------------------------
# index


def build_index_links(view: CohortView) -> dict:
    """Links to the cohort and volunteer pages, the tables and every session's outputs."""
    links = [{"name": v, "href": _volunteer_filename(v),
              "sessions": [s.get("session") for s in view.sessions if s.get("volunteer") == v]}
             for v in view.volunteers]
    outputs = []
    for s in view.sessions:
        if s.get("status") == "failed":
            continue
        vol, ses = str(s.get("volunteer")), str(s.get("session"))
        outputs.append({"label": f"{vol} / {ses}", "links": [
            (kind, f"../{kind}/{quote(vol, safe='')}/{quote(ses, safe='')}{suffix}")
            for kind, suffix in (("analysis", ".json"), ("mcap", ".mcap"), ("rerun", ".rrd"))]})
    return {"links": links, "outputs": outputs,
            "tables": [(name, f"../tables/{name}") for name in TABLE_FILES]}


def build_index_sessions(view: CohortView) -> dict:
    """Count ok, failed and skipped sessions; list the failed ones and the run summary."""
    failed = [[text(s.get("volunteer")), text(s.get("session")), text(s.get("path")),
               text(s.get("status")), text(s.get("error"))]
              for s in view.sessions if s.get("status") == "failed"]
    counts = {k: sum(1 for s in view.sessions if s.get("status") == k)
              for k in ("ok", "failed", "skipped")}
    return {"failed": table(["volunteer", "session", "path", "status", "error"], failed),
            "counts": counts, "n_sessions": len(view.sessions), "run": run_summary(view.run)}

"""Self-contained HTML reports: one per volunteer, one for the cohort, and an index.

Every page is a list of sections (:mod:`pipeline.report.sections`): each section's builder
arranges what the analysis documents, the cohort tables and the figures stage hold, and its
template block (``reports/section_<block>.html.j2``) prints it. Pages come from Jinja2 templates
(autoescape on: every user-provided string, from volunteer names to error messages, is rendered as
text). Figures are embedded as PNG ``data:`` URIs and the stylesheet is inlined, so a page opens
from disk with no network; a Content-Security-Policy meta tag forbids any script and any
non-``data:`` resource.

Each function returns the HTML text; the report stage writes it (``OUT/reports/``).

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

import re
import zlib
from collections.abc import Mapping, Sequence
from functools import lru_cache

import jinja2
import pandas as pd
from markupsafe import Markup

from pipeline._resources import resource_dir
from pipeline.report import sections as sections_mod
from pipeline.report.cohort_view import CohortView, provenance, run_summary
from pipeline.report.session_view import SessionView, inclusion, session_label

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


@lru_cache(maxsize=4)
def environment(folder: str | None = None) -> jinja2.Environment:
    """Return the Jinja2 environment of the report templates (``reports/`` unless ``folder``).

    Parameters
    ----------
    folder : str, optional
        Another template folder searched first (a test's extra section blocks).
    """
    base = resource_dir("reports")
    search = [folder, str(base)] if folder else [str(base)]
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(search),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    # The stylesheet is ours (not user input) and must not be HTML-escaped inside <style>.
    env.globals["stylesheet"] = Markup((base / "style.css").read_text(encoding="utf-8"))
    return env


def _render(template: str, context: Mapping, **values) -> str:
    return environment(context.get("template_folder")).get_template(template).render(
        ctx=context, **values)


def _context(context: Mapping | None) -> dict:
    from pipeline import __version__

    ctx = dict(context or {})
    ctx.setdefault("tool_version", __version__)
    ctx.setdefault("generated", None)
    ctx.setdefault("input_hashes", {})
    ctx.setdefault("reference_trials", {})
    ctx.setdefault("template_folder", None)
    return ctx


def _session_correlations(corr_df: pd.DataFrame | None, doc: Mapping) -> pd.DataFrame:
    if corr_df is None or corr_df.empty:
        return pd.DataFrame(columns=["volunteer_a", "session_a", "trial_a", "volunteer_b",
                                     "session_b", "trial_b", "r", "n", "reason"])
    vol, ses = doc.get("volunteer"), doc.get("session")
    return corr_df[(corr_df["volunteer_a"] == vol) & (corr_df["volunteer_b"] == vol)
                   & (corr_df["session_a"] == ses) & (corr_df["session_b"] == ses)]


def render_volunteer_report(volunteer: str, docs: Sequence[Mapping], *,
                            corr_df: pd.DataFrame | None,
                            figures: Mapping[str, Mapping] | None = None,
                            context: Mapping | None = None) -> str:
    """HTML report of one volunteer: every session (leg or arm) with its trials, fits, designs, replays.

    Parameters
    ----------
    volunteer : str
        Volunteer id (rendered as text).
    docs : sequence of dict
        This volunteer's analysis.json documents, one per session (others are ignored).
    corr_df : DataFrame
        ``OUT/tables/correlations.csv`` (only the pairs within each session are read).
    figures : dict, optional
        Session name -> its figures from the ``figures`` stage
        (:func:`pipeline.report.figures.session_figures`); rendered here when omitted.
    context : dict, optional
        See the module docstring.
    """
    from pipeline.report import figures as figures_mod

    ctx = _context(context)
    docs = [d for d in docs if d.get("volunteer") == volunteer]
    figures = dict(figures or {})
    sessions = []
    for i, doc in enumerate(docs):
        figs = figures.get(str(doc.get("session")))
        if figs is None:
            figs = figures_mod.session_figures(doc, label=session_label(doc))
        view = SessionView(doc, i, _session_correlations(corr_df, doc), figs, ctx)
        sessions.append({
            "anchor": view.anchor, "label": view.label, "name": doc.get("session"),
            "side": doc.get("side"), "joint": doc.get("joint"),
            "condition": doc.get("condition"), "inclusion": view.inclusion,
            "sections": sections_mod.render_sections(
                sections_mod.SESSION_SECTIONS, view, prefix=f"{view.anchor}-",
                labels={"limb": view.limb}),
        })
    n_trials = sum(len(d.get("trials") or ()) for d in docs)
    return _render(
        "volunteer.html.j2", ctx, title=f"fes-pipeline report: {volunteer}", volunteer=volunteer,
        sessions=sessions, n_sessions=len(docs), n_trials=n_trials,
        inclusion=inclusion(docs, [d.get("trials") or () for d in docs]),
        provenance=provenance(docs, ctx))


def render_cohort_report(docs: Sequence[Mapping], *, trials_df: pd.DataFrame,
                         corr_df: pd.DataFrame, trends_df: pd.DataFrame, groups_df: pd.DataFrame,
                         run_doc: Mapping | None = None, context: Mapping | None = None) -> str:
    """HTML report of the whole cohort: correlations, trends, muscle groups, plant distributions.

    Every figure and table states N and the volunteers and trials it includes.

    Parameters
    ----------
    docs : sequence of dict
        All analysis.json documents.
    trials_df, corr_df, trends_df, groups_df : DataFrame
        ``OUT/tables/trials.csv``, ``correlations.csv``, ``trends.csv`` and ``groups.csv``.
    run_doc : dict, optional
        The run summary (version, start, session statuses, stages and input hashes).
    context : dict, optional
        See the module docstring.
    """
    ctx = _context(context)
    run_doc = run_doc or {}
    view = CohortView(docs, trials_df, corr_df, trends_df, groups_df, run_doc, ctx)
    return _render(
        "cohort.html.j2", ctx, title="fes-pipeline cohort report",
        sections=sections_mod.render_sections(sections_mod.COHORT_SECTIONS, view),
        provenance=provenance(docs, ctx), run=run_summary(run_doc))


def render_index(volunteers: Sequence[str], *, run_doc: Mapping | None = None,
                 context: Mapping | None = None) -> str:
    """``index.html``: links to the cohort and volunteer reports, and every failed session.

    Parameters
    ----------
    volunteers : sequence of str
        Volunteers with a report (linked via :func:`volunteer_filename`).
    run_doc : dict, optional
        The run summary: ``{"sessions": [{"volunteer", "session", "status", "error", ...}]}``.
    context : dict, optional
        See the module docstring.
    """
    ctx = _context(context)
    empty = pd.DataFrame()
    view = CohortView([], empty, empty, empty, empty, run_doc or {}, ctx, names=list(volunteers))
    return _render("index.html.j2", ctx, title="fes-pipeline reports",
                   sections=sections_mod.render_sections(sections_mod.INDEX_SECTIONS, view))

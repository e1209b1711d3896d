"""report stage: cohort tables, per-session figures and self-contained HTML reports.

The run (``fes run``) builds the pieces in stages: the ``figures`` stage renders each session's
figures (:func:`pipeline.report.figures.session_figures`, cached per session, on the run's
workers), the ``tables`` stage writes ``OUT/tables/``, and the ``report`` stage only assembles
pages from those (:mod:`pipeline.report.html`, sections in :mod:`pipeline.report.sections`).

:func:`build_reports` does all of it in one call (tests, notebooks)::

    from pipeline.report import build_reports, write_pages
    pages = build_reports(docs, run_doc=run_doc)   # tables and figures made when not given
    write_pages(out / "reports", pages)           # index.html, cohort.html, <volunteer>.html
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path


def build_reports(docs: Sequence[Mapping], *, trials_df=None, corr_df=None, trends_df=None,
                  groups_df=None, figures: Mapping | None = None,
                  run_doc: Mapping | None = None, context: Mapping | None = None) -> dict[str, str]:
    """Render every page: ``{file name: HTML}`` for index, cohort and each volunteer.

    Parameters
    ----------
    docs : sequence of dict
        All analysis.json documents of the run.
    trials_df, corr_df, trends_df, groups_df : DataFrame, optional
        The tables stage's ``trials.csv``, ``correlations.csv``, ``trends.csv`` and
        ``groups.csv`` of ``docs``; each is computed here, as that stage does, when omitted.
    figures : dict, optional
        ``(volunteer, session)`` -> that session's figures from the figures stage
        (:func:`pipeline.report.figures.session_figures`); rendered here when omitted.
    run_doc : dict, optional
        The run summary; its input hashes are printed in the reports and its failed sessions
        on the index.
    context : dict, optional
        See :mod:`pipeline.report.html`.
    """
    from pipeline.report import html, tables

    trials_df = tables.trials_table(docs) if trials_df is None else trials_df
    corr_df = tables.correlation_table(docs) if corr_df is None else corr_df
    if trends_df is None or groups_df is None:
        from pipeline.analysis import cohort  # statsmodels: imported only when needed

        trends, groups = cohort.cohort_tables(trials_df)
        trends_df = trends if trends_df is None else trends_df
        groups_df = groups if groups_df is None else groups_df
    ctx = dict(context or {})
    hashes = {f"{s.get('volunteer')}/{s.get('session')}": s.get("input_hash")
              for s in (run_doc or {}).get("sessions") or () if isinstance(s, Mapping)}
    ctx["input_hashes"] = {**hashes, **ctx.get("input_hashes", {})}
    volunteers = list(dict.fromkeys(str(d.get("volunteer")) for d in docs))
    pages = {"index.html": html.render_index(volunteers, run_doc=run_doc, context=ctx),
             "cohort.html": html.render_cohort_report(
                 docs, trials_df=trials_df, corr_df=corr_df, trends_df=trends_df,
                 groups_df=groups_df, run_doc=run_doc, context=ctx)}
    figures = figures or {}
    for volunteer in volunteers:
        own = [d for d in docs if str(d.get("volunteer")) == volunteer]
        figs = {str(d.get("session")): figures[(volunteer, str(d.get("session")))]
                for d in own if (volunteer, str(d.get("session"))) in figures}
        pages[html.volunteer_filename(volunteer)] = html.render_volunteer_report(
            volunteer, own, corr_df=corr_df, figures=figs, context=ctx)
    return pages


def write_pages(folder: str | Path, pages: Mapping[str, str]) -> list[Path]:
    """Write ``pages`` into ``folder``, each to a temporary name first, then renamed."""
    from pipeline._io import atomic_write_text

    return [atomic_write_text(Path(folder) / name, text) for name, text in pages.items()]

"""report stage: cohort tables, figures and self-contained HTML reports.

Typical use by the runner (``fes report OUT``)::

    from pipeline.report import build_reports, write_pages
    from pipeline.report.tables import trials_table, correlation_table
    trials_df, corr_df = trials_table(docs), correlation_table(docs)
    pages = build_reports(docs, trials_df=trials_df, corr_df=corr_df, run_doc=run_doc)
    write_pages(out / "reports", pages)      # index.html, cohort.html, <volunteer>.html
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path


def build_reports(docs: Sequence[Mapping], *, trials_df=None, corr_df=None,
                  run_doc: Mapping | None = None, context: Mapping | None = None) -> dict[str, str]:
    """Render every page: ``{file name: HTML}`` for index, cohort and each volunteer.

    Parameters
    ----------
    docs : sequence of dict
        All analysis.json documents of the run.
    trials_df, corr_df : DataFrame, optional
        :func:`~pipeline.report.tables.trials_table` and
        :func:`~pipeline.report.tables.correlation_table` of ``docs`` (computed when omitted).
    run_doc : dict, optional
        run.json; its input hashes are printed in the reports and its failed sessions on the index.
    context : dict, optional
        See :mod:`pipeline.report.html`.
    """
    from pipeline.report import html, tables

    trials_df = tables.trials_table(docs) if trials_df is None else trials_df
    corr_df = tables.correlation_table(docs) if corr_df is None else corr_df
    ctx = dict(context or {})
    hashes = {f"{s.get('volunteer')}/{s.get('session')}": s.get("input_hash")
              for s in (run_doc or {}).get("sessions") or () if isinstance(s, Mapping)}
    ctx["input_hashes"] = {**hashes, **ctx.get("input_hashes", {})}
    volunteers = list(dict.fromkeys(str(d.get("volunteer")) for d in docs))
    pages = {"index.html": html.render_index(volunteers, run_doc=run_doc, context=ctx),
             "cohort.html": html.render_cohort_report(docs, trials_df=trials_df, corr_df=corr_df,
                                                      run_doc=run_doc, context=ctx)}
    for volunteer in volunteers:
        pages[html.volunteer_filename(volunteer)] = html.render_volunteer_report(
            volunteer, [d for d in docs if d.get("volunteer") == volunteer],
            trials_df=trials_df, corr_df=corr_df, context=ctx)
    return pages


def write_pages(folder: str | Path, pages: Mapping[str, str]) -> list[Path]:
    """Write ``pages`` into ``folder``, each to a temporary name first, then renamed."""
    from pipeline._io import atomic_write_text

    return [atomic_write_text(Path(folder) / name, text) for name, text in pages.items()]

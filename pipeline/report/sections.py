"""The sections of every report page, in page order (as MNE's ``Report`` builds pages).

A :class:`Section` names its HTML id, its title, a builder and a template block:

- the **builder** (:mod:`pipeline.report.session_view` for a session's part of a volunteer page,
  :mod:`pipeline.report.cohort_view` for the cohort page and the index) takes the page's view
  and returns the values the block reads;
- the **template block** is ``reports/section_<block>.html.j2``; it sees ``s`` (the builder's
  values), ``sec`` (the :class:`Section`), ``view`` and the macros ``m``
  (``reports/_macros.html.j2``).

Adding a section is one entry here, one builder and one template block (docs/reports.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from pipeline.identify.report import build_identification
from pipeline.report import cohort_view as cv
from pipeline.report import session_view as sv


@dataclass(frozen=True)
class Section:
    """One section of a report page.

    Parameters
    ----------
    id : str
        HTML id (on a volunteer page prefixed with the session's anchor: ``session-0-trials``).
    title : str
        Heading; ``{limb}`` is replaced by the view's limb ("leg", "arm") and a builder may give
        its own ``title`` in its values (e.g. the muscle groups' names).
    builder : callable
        ``builder(view) -> dict``: the values the template block reads.
    block : str
        Template block: ``reports/section_<block>.html.j2``.
    """

    id: str
    title: str
    builder: Callable[..., Mapping]
    block: str

    def __post_init__(self):
        if not self.id.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"section id must be letters, digits, '-' and '_', got {self.id!r}")

    @property
    def template(self) -> str:
        """File name of the template block."""
        return f"section_{self.block}.html.j2"


#: A session's part of a volunteer page (one per session, leg or arm).
SESSION_SECTIONS: list[Section] = [
    Section("trials", "Trials (source layout)", sv.build_trials, "trials"),
    Section("data-quality", "Data quality", sv.build_data_quality, "data_quality"),
    Section("overlay", "Angle and voltage aligned at stimulation onset", sv.build_overlay,
            "overlay"),
    Section("correlation", "Within-{limb} correlation", sv.build_correlation, "correlation"),
    Section("plants", "Identified plants", sv.build_plants, "plants"),
    Section("identification", "Session plant, drift and delay-true ARX", build_identification,
            "identification"),
    Section("pi-design", "PI design", sv.build_pi_design, "pi_design"),
    Section("recommended", "Recommended controller", sv.build_recommended, "recommended"),
    Section("robust", "Predicted bands under plant uncertainty", sv.build_robust, "robust"),
    Section("replay", "Replay: recorded vs recommended controller", sv.build_replay, "replay"),
    Section("fatigue", "Fatigue: voltage rise per trial", sv.build_fatigue, "fatigue"),
    Section("conventions", "Thresholds and conventions", sv.build_conventions, "conventions"),
]

#: The cohort page.
COHORT_SECTIONS: list[Section] = [
    Section("summary", "Cohort", cv.build_summary, "cohort_summary"),
    Section("correlation", "Cross-volunteer correlation", cv.build_heatmap, "heatmap"),
    Section("trends", "Metrics vs controller settings", cv.build_trends, "trends"),
    Section("muscles", "Muscle groups", cv.build_groups, "groups"),
    Section("plants", "Identified plants", cv.build_plants, "cohort_plants"),
    Section("params", "Thresholds and conventions", cv.build_params, "cohort_params"),
]

#: The index page.
INDEX_SECTIONS: list[Section] = [
    Section("reports", "Reports", cv.build_index_links, "index_links"),
    Section("sessions", "Sessions", cv.build_index_sessions, "index_sessions"),
]


def render_sections(sections: list[Section], view, *, prefix: str = "",
                    labels: Mapping[str, str] | None = None) -> list[dict]:
    """Build every section of a page: ``[{"id", "title", "template", "s"}]`` in order.

    Parameters
    ----------
    sections : list of Section
        The page's entries.
    view : SessionView or CohortView
        What the builders read.
    prefix : str, optional
        Prefix of the HTML ids (a session's anchor on a volunteer page).
    labels : dict, optional
        Replacements in the titles (``{"limb": "leg"}``).
    """
    ids = [s.id for s in sections]
    if len(set(ids)) != len(ids):
        raise ValueError(f"section ids must be unique on a page, got {ids}")
    out = []
    for sec in sections:
        values = dict(sec.builder(view))
        title = values.pop("title", None) or sec.title.format(**(labels or {}))
        out.append({"id": f"{prefix}{sec.id}", "title": title, "template": sec.template,
                    "s": values})
    return out

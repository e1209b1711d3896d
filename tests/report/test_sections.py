"""Pages are lists of sections: every registered section is complete, and a new one is 3 edits."""

from __future__ import annotations

import base64
import io

import pytest
from PIL import Image

from pipeline._resources import resource_dir
from pipeline.report import build_reports, sections
from pipeline.report.figures import SESSION_FIGURES

ALL = {"session": sections.SESSION_SECTIONS, "cohort": sections.COHORT_SECTIONS,
       "index": sections.INDEX_SECTIONS}


def _tiny_png() -> str:
    buf = io.BytesIO()
    Image.new("RGB", (4, 3), "white").save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _stub_figures(docs) -> dict:
    """Figures as the figures stage writes them, without rendering any (keeps the test fast)."""
    entry = {"img": _tiny_png(), "alt": "stub", "axes": ["time (s)"], "series": {}}
    return {(d["volunteer"], d["session"]): {**{k: entry for k in SESSION_FIGURES},
                                              "model_trial": "ol"} for d in docs}


@pytest.mark.parametrize("page", sorted(ALL))
def test_every_section_has_a_block_a_documented_builder_and_a_unique_id(page):
    entries = ALL[page]
    assert len({s.id for s in entries}) == len(entries)
    for sec in entries:
        assert (resource_dir("reports") / sec.template).is_file(), sec
        assert sec.builder.__doc__ and sec.builder.__doc__.strip(), sec
    with pytest.raises(ValueError, match="section id"):
        sections.Section("bad id!", "x", dict, "x")


def test_a_new_section_is_one_entry_one_builder_one_block(docs, tmp_path, monkeypatch):
    # 1. the template block (here in a lab's own folder, searched before reports/)
    (tmp_path / "section_fake.html.j2").write_text(
        '<p class="fake">{{ s.message }}</p>\n', encoding="utf-8")

    # 2. the builder
    def build_fake(view):
        """Count the closed-loop trials of the session."""
        return {"message": f"{len(view.closed)} closed-loop trials in {view.doc['session']}"}

    # 3. the entry
    monkeypatch.setattr(sections, "SESSION_SECTIONS", [
        *sections.SESSION_SECTIONS, sections.Section("fake", "A fake section", build_fake, "fake")])

    doc = docs[0]
    pages = build_reports([doc], figures=_stub_figures([doc]),
                          context={"template_folder": str(tmp_path)})
    page = pages["V01.html"]
    start = page.index('<section id="session-0-fake" class="report-section">')
    assert "<h3>A fake section</h3>" in page[start:]
    assert '<p class="fake">3 closed-loop trials in 2019-05-03_right</p>' in page[start:]
    # after the built-in sections, in list order
    assert page.index('id="session-0-conventions"') < start


def test_stub_figures_are_used_not_rendered(docs, monkeypatch):
    """With the figures stage's output given, assembling a page renders no figure."""
    from pipeline.report import figures

    def fail(doc, *, label):
        raise AssertionError(f"{label}: a session figure was rendered during assembly ({doc})")

    monkeypatch.setattr(figures, "session_figures", fail)
    pages = build_reports(docs[:1], figures=_stub_figures(docs[:1]))
    assert pages["V01.html"].count(_tiny_png()) == 4

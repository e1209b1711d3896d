"""Rendered reports: content, self-containment, escaping, missing sections."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from pipeline.analysis.cohort import cohort_trends, spearman
from pipeline.report import build_reports
from pipeline.report.html import render_index, volunteer_filename

XSS = "<script>alert(1)</script>"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.imgs, self.links, self.scripts, self.text = [], [], 0, []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.imgs.append(attrs.get("src", ""))
        elif tag == "a":
            self.links.append(attrs.get("href", ""))
        elif tag == "script":
            self.scripts += 1

    def handle_data(self, data):
        self.text.append(data)

    @property
    def plain(self) -> str:
        return re.sub(r"\s+", " ", " ".join(self.text))


def _parse(page: str) -> _Collector:
    collector = _Collector()
    collector.feed(page)
    collector.close()
    return collector


def test_pages_present(rendered):
    names = set(rendered.pages)
    assert {"index.html", "cohort.html", "V01.html", volunteer_filename(XSS)} == names
    assert all((rendered.folder / n).stat().st_size > 1000 for n in names)


def test_self_contained_no_urls_no_scripts(rendered):
    for name, page in rendered.pages.items():
        assert "http://" not in page and "https://" not in page, name
        assert "//" not in re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page).replace(
            "<!-- ", ""), name
        parsed = _parse(page)
        assert parsed.scripts == 0, f"{name}: a <script> element was rendered"
        for src in parsed.imgs:
            assert src.startswith("data:image/png;base64,"), (name, src[:40])
            png = base64.b64decode(src.split(",", 1)[1], validate=True)
            assert png.startswith(PNG_MAGIC)
        for href in parsed.links:
            assert href in rendered.pages or href.startswith(("#", "../")), (name, href)
            assert ":" not in href, (name, href)  # relative links only, no scheme


def test_volunteer_report_content(rendered):
    for volunteer in ("V01", XSS):
        page = rendered.pages[volunteer_filename(volunteer)]
        text = _parse(page).plain
        docs = [d for d in rendered.docs if d["volunteer"] == volunteer]
        n_trials = sum(len(d["trials"]) for d in docs)
        assert f"{n_trials} trials" in text and f"N = {n_trials} trials" in text
        for doc in docs:
            assert doc["session"] in text
            ids = ", ".join(t["trial"] for t in doc["trials"])
            assert f"{volunteer}/{doc['session']}: {ids}" in text
            for trial in doc["trials"]:
                assert re.search(rf"<td class=\"text\">{trial['trial']}</td>", page)
        # every threshold of params, and the ARX delay convention
        assert "metrics.settling_band" in text and "0.05" in text
        # both settling times, with the band and the hold from params
        assert ("Settling, held entry (TA, as the source reads it; settling_held_s): onset to the "
                "start of the first stay of at least 5 s (metrics.settled_hold_s) within the "
                "settling band, ±5 % of the target (metrics.settling_band = 0.05).") in text
        assert "Settling, final entry (settling_s): onset to the start of the stay" in text
        assert "nk = total input delay in samples (MATLAB)" in text
        # provenance at the end: tool version and input hashes from run.json
        tail = page[page.index("<footer>"):]
        assert "Tool version 0.1.0" in tail and "sha256:" in tail


@pytest.mark.parametrize("metrics, held, band", [
    ({"settling_band": 0.1, "settled_hold_s": 3.5}, "3.5 s (metrics.settled_hold_s)",
     "the settling band, ±10 % of the target (metrics.settling_band = 0.1)"),
    ({}, "metrics.settled_hold_s (not recorded in analysis.json)",
     "the settling band (metrics.settling_band: not recorded in analysis.json)"),
])
def test_settling_convention_prints_the_params_of_the_document(docs, metrics, held, band):
    """The held entry's hold and the band are read from analysis.json, never assumed."""
    from pipeline.report.session_view import SessionView, build_conventions

    doc = {**docs[0], "params": {**docs[0]["params"], "metrics": metrics}}
    out = build_conventions(SessionView(doc, 0, pd.DataFrame(), {}))["conventions"]
    settling = [c for c in out if c.startswith("Settling, held entry")]
    assert len(settling) == 1 and "(TA" not in " ".join(c for c in out if c not in settling)
    assert f"first stay of at least {held} within {band}." in settling[0]
    assert "Settling, final entry (settling_s)" in settling[0]
    assert not re.search(r"(?<![\d.])5 s\b", settling[0])  # the default hold is not hard-coded


def test_volunteer_report_figures(rendered):
    page = rendered.pages["V01.html"]
    imgs = _parse(page).imgs
    # right leg: overlay, model, replay, fatigue; left leg (two closed-loop trials, no replay):
    # overlay, model, fatigue. The within-leg matrix is a coloured table, not an image.
    assert len(imgs) == 7
    assert page.count("Angle and voltage aligned at stimulation onset") == 2
    right = page[page.index('id="session-0"'):page.index('id="session-1"')]
    assert right.count('style="background-color: rgb(') == 9  # 3 x 3 pairs of t01-t03


def test_source_layout_values_and_reasons(rendered):
    text = _parse(rendered.pages["V01.html"]).plain
    # Tabela 4 settings of the right leg
    for value in ("2.11", "3.20", "1.85", "6.77", "2.15", "4.98"):
        assert value in text
    # null metrics carry their reason as a footnote
    assert "never settles within 5 % of target" in text
    assert "no scope capture" in text
    assert "not defined for open-loop trials" in text


def test_failed_trial_and_excluded_design_points_listed(rendered):
    text = _parse(rendered.pages[volunteer_filename(XSS)]).plain
    assert "Trials that could not be analysed:" in text
    assert "t05: t05.csv:12: angle column is constant (goniometer unplugged?)" in text
    text = _parse(rendered.pages["V01.html"]).plain
    assert "phase margin 45 deg, ωc·Tp 4.00: needs 90 degrees of lead or more" in text


def test_missing_sections_say_not_available(rendered):
    page = rendered.pages["V01.html"]
    left = page[page.index("V01 / 2019-05-31_left"):]
    text = _parse(left).plain
    assert "PI design table: not available. analysis.json has no pi_design section" in text
    assert "Recommended controller: not available. analysis.json has no recommended section" in text
    assert "Session plant: not available. analysis.json has no plant section" in text
    assert "Replay plot: not available" in text


def test_within_leg_correlation_against_reference(rendered):
    text = _parse(rendered.pages["V01.html"]).plain
    corr = rendered.corr_df.set_index(["session_a", "trial_a", "session_b", "trial_b"])
    r = corr.loc[("2019-05-03_right", "t01", "2019-05-03_right", "t03"), "r"]
    assert "relative to trial t01" in text
    assert f"t01 & t03 {r:.4f}" in text


def test_reference_trial_from_context(docs, rendered):
    key = "V01/2019-05-03_right"
    pages = build_reports(docs[:1], trials_df=rendered.trials_df, corr_df=rendered.corr_df,
                          context={"reference_trials": {key: "t03"}})
    text = _parse(pages["V01.html"]).plain
    assert "relative to trial t03" in text and "t03 & t01" in text


def test_xss_volunteer_renders_as_text(rendered):
    for name, page in rendered.pages.items():
        assert XSS not in page, name
        assert "<script" not in page.lower(), name
    page = rendered.pages[volunteer_filename(XSS)]
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert f"Volunteer {XSS}" in _parse(page).plain
    assert "&lt;script&gt;" in rendered.pages["index.html"]
    assert re.fullmatch(r"volunteer-script-alert-1-script-[0-9a-f]{8}\.html", volunteer_filename(XSS))


def test_volunteer_filename():
    assert volunteer_filename("V01") == "V01.html"
    assert volunteer_filename("index") != "index.html"
    assert volunteer_filename("../etc") != volunteer_filename("..-etc")
    assert "/" not in volunteer_filename("a/b")


def test_cohort_report_n_and_stats(rendered):
    page = rendered.pages["cohort.html"]
    text = _parse(page).plain
    assert "N = 2 volunteers" in text and "3 sessions, 13 trials (10 closed loop)" in text
    df = rendered.trials_df
    closed = df[df["kind"] == "closed_loop"]
    # the report prints trends.csv as the tables stage computed it, every row
    trends = cohort_trends(closed)
    assert len(trends) == 48
    for row in trends.itertuples():
        if pd.notna(row.estimate):
            assert f"{row.estimate:.3f} [{row.ci_low:.3f}, {row.ci_high:.3f}]" in text, row
    stat = spearman(closed["kc"], closed["ppm_s"])
    pooled = trends[(trends.metric == "ppm_s") & (trends.predictor == "kc")
                    & (trends.method == "spearman_pooled")].iloc[0]
    assert stat.n == 9 and pooled.estimate == pytest.approx(stat.rho)
    assert re.search(r"first passage PPM \(s\) Kc \(Vpp/\(deg·s\)\) [^A-Za-z]* 9 / 2", text)
    # every figure and table says which trials it includes
    assert text.count("N = 10 trials from 2 volunteers") >= 4
    # the heatmap leaves out the failed trial, which has no trajectory, and says so
    assert "N = 9 trials from 2 volunteers" in text
    assert "q+i" in text and "N = 2 sessions with a plant" in text
    assert len(_parse(page).imgs) == 4


def test_index_links_and_failed_sessions(rendered):
    page = rendered.pages["index.html"]
    parsed = _parse(page)
    assert {"cohort.html", "V01.html", volunteer_filename(XSS)} <= set(parsed.links)
    text = parsed.plain
    assert "3 ok, 1 failed, 0 skipped" in text
    assert "../tables/trials.csv" in parsed.links and "../run.json" in parsed.links
    assert "../rerun/V01/2019-05-03_right.rrd" in parsed.links
    assert "../analysis/%3Cscript%3Ealert%281%29%3C%2Fscript%3E/2019-05-23_right.json" in parsed.links
    assert not any("V03" in link for link in parsed.links)  # the failed session has no outputs
    assert "/data/V03/x/t01.csv:17: expected 4 columns, got 3 <b>bold</b>" in text
    assert "&lt;b&gt;bold&lt;/b&gt;" in page


def test_index_without_run_doc():
    page = render_index(["V01"])
    assert "run.json was not given" in page and 'href="V01.html"' in page


_EXPECTED = {
    "arx": "not available: analysis.json has no arx for this trial",
    "replay": "not available: analysis.json has no replay for this trial",
    "first_order": "not available: analysis.json has no first_order for this trial",
    "pi_design": "PI design table: not available. analysis.json has no pi_design section",
    "recommended": "Recommended controller: not available. analysis.json has no recommended section",
    "plant": "Session plant: not available. analysis.json has no plant section",
    "trajectory": "Replay plot: not available",
}


@pytest.mark.parametrize("drop", sorted(_EXPECTED))
def test_missing_or_null_section_still_renders(docs, drop):
    from pipeline.report.tables import correlation_table, trials_table

    doc = docs[0]
    doc["trials"] = doc["trials"][:3]
    doc.pop(drop, None)
    for trial in doc["trials"]:
        if drop in ("trajectory", "first_order"):
            trial.pop(drop, None)
        else:
            trial[drop] = None
    pages = build_reports([doc], trials_df=trials_table([doc]), corr_df=correlation_table([doc]))
    text = _parse(pages["V01.html"]).plain
    assert _EXPECTED[drop] in text
    assert "V01/2019-05-03_right: ol, t01, t02" in text


def test_degenerate_cohorts_render(docs):
    """No documents at all, and a cohort with only an open-loop trial, still give every page."""
    empty = build_reports([], run_doc={"sessions": []})
    assert set(empty) == {"index.html", "cohort.html"}
    assert "N = 0 volunteers" in _parse(empty["cohort.html"]).plain
    doc = docs[0]
    doc["trials"] = doc["trials"][:1]
    pages = build_reports([doc])
    text = _parse(pages["cohort.html"]).plain
    assert "N = 1 volunteer" in text and "(0 closed loop)" in text
    assert "only 0 complete pairs (need 3)" in text
    v01 = _parse(pages["V01.html"]).plain
    assert "Within-leg correlation: not available. needs at least two closed-loop trials" in v01
    assert "Fatigue view: not available" in v01


def test_slips_warnings_and_own_fit_replay(rendered):
    (warning,) = rendered.docs[0]["trials"][2]["warnings"]
    page = rendered.pages["V01.html"]
    right = page[page.index('id="session-0"'):page.index('id="session-1"')]
    text = _parse(right).plain
    assert "<b>bold</b>" not in page and "&lt;b&gt;bold&lt;/b&gt;" in page
    assert f"t02: {warning}" in text
    # the slip table: trial clock 11.2 s is 10.2 s after the 1.0 s onset
    assert re.search(r"<td class=\"text\">t02</td><td class=\"num\">11\.20</td>"
                     r"<td class=\"num\">10\.20</td><td class=\"num\">-1\.43</td>"
                     r"<td class=\"num\">-10\.15</td>", right)
    # t02 replayed on the session plant (r 0.970, RMSE 1.30) and on its own fit (0.995, 0.97)
    assert re.search(r"<td class=\"num\">0\.970</td><td class=\"num\">1\.30</td>"
                     r"<td class=\"num\">0\.995</td><td class=\"num\">0\.97</td>", right)
    assert "whether a first-order loop explains the trial at all" in text
    # t01 has no replay_own: its own-fit cells say why instead of inventing a number
    assert "analysis.json has no replay_own for this trial" in text
    left = _parse(page[page.index('id="session-1"'):]).plain
    assert "No suspected goniometer slips." in left and "No trial warnings." in left


def test_slip_marker_on_overlay(docs):
    from pipeline.report import figures

    trial = docs[0]["trials"][2]
    assert figures._slip_times(trial).tolist() == pytest.approx([10.2])
    fig = figures.overlay_figure([trial], title="slip")
    markers = [ln for ln in fig.axes[0].lines if ln.get_marker() == "x"]
    assert len(markers) == 1
    x, y = markers[0].get_data()
    t = np.asarray(trial["trajectory"]["t_s"])
    assert x.tolist() == pytest.approx([10.2])
    assert y[0] == pytest.approx(np.interp(10.2, t, trial["trajectory"]["smoothed_deg"]))
    # a trial without slips draws no marker
    fig = figures.overlay_figure([docs[0]["trials"][1]], title="no slip")
    assert not [ln for ln in fig.axes[0].lines if ln.get_marker() == "x"]

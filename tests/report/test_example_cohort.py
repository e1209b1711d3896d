"""Reports of the committed example cohort (datasets/example) through the real stages."""

from __future__ import annotations

import base64
import re

from pipeline.report.html import volunteer_filename


def test_every_trial_present_and_n_printed(example_rendered):
    docs, pages = example_rendered.docs, example_rendered.pages
    volunteers = sorted({d["volunteer"] for d in docs})
    assert set(pages) == {"index.html", "cohort.html", *(volunteer_filename(v) for v in volunteers)}
    n_trials = sum(len(d["trials"]) for d in docs)
    n_closed = sum(t["kind"] == "closed_loop" for d in docs for t in d["trials"])
    cohort = pages["cohort.html"]
    assert f"N = {len(volunteers)} volunteers" in cohort
    assert f"{n_trials} trials ({n_closed} closed loop)" in cohort
    for doc in docs:
        page = pages[volunteer_filename(doc["volunteer"])]
        ids = ", ".join(t["trial"] for t in doc["trials"])
        assert f"{doc['volunteer']}/{doc['session']}: {ids}" in page
        assert f"{doc['volunteer']}/{doc['session']}: {ids}" in cohort
        for trial in doc["trials"]:
            assert f'<td class="text">{trial["trial"]}</td>' in page
            kc = (trial.get("controller") or {}).get("kc")
            if kc is not None:
                assert f"{kc:.2f}" in page
        assert f"N = {len(doc['trials'])} trials from 1 volunteer" in page
        assert "Tool version" in page and "metrics.settling_band" in page


def test_figures_embedded_and_no_external_urls(example_rendered):
    for name, page in example_rendered.pages.items():
        assert "http://" not in page and "https://" not in page, name
        srcs = re.findall(r'<img src="([^"]*)"', page)
        if name != "index.html":
            assert len(srcs) >= 4, name
        for src in srcs:
            assert src.startswith("data:image/png;base64,")
            assert base64.b64decode(src.split(",", 1)[1]).startswith(b"\x89PNG")


def test_tables_match_the_documents(example_rendered):
    df = example_rendered.trials_df
    assert len(df) == sum(len(d["trials"]) for d in example_rendered.docs)
    closed = df[df["kind"] == "closed_loop"]
    assert closed["kc"].notna().all() and closed["emd_s"].notna().all()
    n = len(closed)
    assert len(example_rendered.corr_df) == n * (n - 1) // 2
    assert example_rendered.corr_df["r"].between(-1, 1).all()

"""The reports in headless Chromium: no console error, every image decodes, names render as text,
and the report fixes of issue 12 hold in the rendered DOM.

Chromium is found on PATH or at /usr/bin/chromium; without it every test here skips with one line
(the suite installs no system package).

Console errors are collected over the DevTools protocol (Runtime.exceptionThrown,
Runtime.consoleAPICalled of type error/assert, Log.entryAdded of level error, which includes
Content-Security-Policy violations and failed loads, and any JavaScript dialog). Negative
controls prove the check fails on a page with a JS error, a console.error and a blocked inline
script.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

tornado_websocket = pytest.importorskip("tornado.websocket")

XSS = "<script>alert(1)</script>"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-extensions", "--mute-audio")
#: Where Debian and Ubuntu install Chromium; ``chromium`` on PATH is tried first.
CHROMIUM_PATHS = ("/usr/bin/chromium", "/usr/bin/chromium-browser")


def _find_chromium() -> str | None:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    return found or next((p for p in CHROMIUM_PATHS if Path(p).exists()), None)


def _chromium() -> str:
    """Path of an installed Chromium, else skip (the suite installs no system package)."""
    found = _find_chromium()
    if found is None:
        pytest.skip("chromium not found (PATH, /usr/bin/chromium): install it to run the "
                    "browser tests")
    return found


class Browser:
    """One headless Chromium and a DevTools websocket to it."""

    def __init__(self, exe: str, user_data_dir: Path):
        self.loop = asyncio.new_event_loop()
        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}", "--remote-debugging-port=0",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            # Debian's /usr/bin/chromium is a wrapper script: own the whole process group so
            # that closing kills the real browser too.
            start_new_session=True)
        port_file = user_data_dir / "DevToolsActivePort"
        deadline = time.monotonic() + 90
        while not (port_file.exists() and len(port_file.read_text().split()) >= 2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port, path = port_file.read_text().split()[:2]
        self.ids = itertools.count(1)
        async def connect():
            # created inside the running loop so tornado binds the connection to it
            return await tornado_websocket.websocket_connect(
                f"ws://127.0.0.1:{port}{path}", max_message_size=256 * 1024 * 1024)

        self.ws = self.loop.run_until_complete(connect())
        self.events: list[dict] = []

    async def _call(self, method: str, params: dict | None = None, session: str | None = None):
        msg_id = next(self.ids)
        payload = {"id": msg_id, "method": method, "params": params or {}}
        if session:
            payload["sessionId"] = session
        await self.ws.write_message(json.dumps(payload))
        while True:
            raw = await asyncio.wait_for(self.ws.read_message(), timeout=60)
            if raw is None:
                raise RuntimeError("DevTools connection closed")
            msg = json.loads(raw)
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    async def _drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                raw = await asyncio.wait_for(self.ws.read_message(), timeout=left)
            except TimeoutError:
                return
            if raw is None:
                return
            self.events.append(json.loads(raw))

    async def _open(self, url: str, expression: str):
        target = (await self._call("Target.createTarget", {"url": "about:blank"}))["targetId"]
        session = (await self._call("Target.attachToTarget",
                                    {"targetId": target, "flatten": True}))["sessionId"]
        for domain in ("Runtime.enable", "Log.enable", "Page.enable"):
            await self._call(domain, session=session)
        self.events = []
        await self._call("Page.navigate", {"url": url}, session=session)
        deadline = time.monotonic() + 60
        while not any(e.get("method") == "Page.loadEventFired" and e.get("sessionId") == session
                      for e in self.events):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{url} did not finish loading")
            await self._drain(0.2)
        await self._drain(0.5)  # late errors (deferred loads) still count
        value = (await self._call("Runtime.evaluate", {"expression": expression,
                                                       "returnByValue": True}, session=session))
        errors = [_describe(e) for e in self.events
                  if e.get("sessionId") == session and _is_error(e)]
        await self._call("Target.closeTarget", {"targetId": target})
        return errors, value.get("result", {}).get("value")

    def open(self, path: Path, expression: str = "null") -> tuple[list[str], object]:
        """Load ``path``; return its console errors and the value of ``expression``."""
        return self.loop.run_until_complete(self._open(path.resolve().as_uri(), expression))

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                self.loop.run_until_complete(self._call("Browser.close"))
            except (RuntimeError, TimeoutError):
                pass
            ws.close()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=20)
        self.loop.close()


def _is_error(event: dict) -> bool:
    method, params = event.get("method"), event.get("params", {})
    if method == "Runtime.exceptionThrown" or method == "Page.javascriptDialogOpening":
        return True
    if method == "Runtime.consoleAPICalled":
        return params.get("type") in ("error", "assert")
    if method == "Log.entryAdded":
        return params.get("entry", {}).get("level") == "error"
    return False


def _describe(event: dict) -> str:
    params = event.get("params", {})
    if event["method"] == "Runtime.exceptionThrown":
        details = params.get("exceptionDetails", {})
        return details.get("exception", {}).get("description") or details.get("text", "exception")
    if event["method"] == "Log.entryAdded":
        return params["entry"].get("text", "")
    if event["method"] == "Page.javascriptDialogOpening":
        return f"dialog: {params.get('message')}"
    return " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe = _chromium()
    instance = Browser(exe, tmp_path_factory.mktemp("chromium-profile"))
    yield instance
    instance.close()


_PAGE_STATE = """(() => {
  const imgs = Array.from(document.images);
  return {title: document.title, images: imgs.length,
          decoded: imgs.filter(i => i.complete && i.naturalWidth > 0).length,
          volunteer: (document.querySelector('.volunteer') || {}).textContent || null,
          scripts: document.scripts.length, text: document.body.innerText.length};
})()"""


@pytest.mark.parametrize("negative", [
    "<script>undefinedFunction();</script>",
    "<script>console.error('deliberate error')</script>",
    '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'">'
    "<script>document.title = 'ran';</script>",
], ids=["js-error", "console-error", "csp-blocked-script"])
def test_negative_control_is_detected(browser, tmp_path, negative):
    page = tmp_path / "bad.html"
    page.write_text(f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>x</title></head>"
                    f"<body><p>control</p>{negative}</body></html>", encoding="utf-8")
    errors, _ = browser.open(page)
    assert errors, "the console-error check missed a deliberate error"


def test_clean_control_has_no_error(browser, tmp_path):
    page = tmp_path / "ok.html"
    page.write_text("<!DOCTYPE html><html><head><meta charset='utf-8'><title>ok</title></head>"
                    "<body><p>fine</p><script>console.log('fine')</script></body></html>",
                    encoding="utf-8")
    errors, _ = browser.open(page)
    assert errors == []


def test_reports_open_without_console_errors(browser, rendered):
    for name in rendered.pages:
        errors, state = browser.open(rendered.folder / name, _PAGE_STATE)
        assert errors == [], f"{name}: {errors}"
        assert state["scripts"] == 0 and state["text"] > 200, name
        assert state["images"] == state["decoded"], f"{name}: an embedded image did not decode"
        if name != "index.html":
            assert state["images"] >= 4, name


def test_xss_volunteer_is_text_in_the_browser(browser, rendered):
    from pipeline.report.html import volunteer_filename

    errors, state = browser.open(rendered.folder / volunteer_filename(XSS), _PAGE_STATE)
    assert errors == []
    assert state["volunteer"] == XSS
    assert state["title"] == f"fes-pipeline report: {XSS}"


def test_dump_dom(rendered, tmp_path):
    """The plain ``--dump-dom`` path works too and serialises the rendered volunteer page."""
    exe = _chromium()
    proc = subprocess.Popen(
        [exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
         (rendered.folder / "V01.html").resolve().as_uri()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        proc.wait()
    assert proc.returncode == 0, stderr[-500:]
    assert "fes-pipeline report: V01" in stdout
    assert stdout.count("data:image/png;base64,") == 7


def test_example_cohort_reports_in_the_browser(browser, example_rendered):
    for name in example_rendered.pages:
        errors, state = browser.open(example_rendered.folder / name, _PAGE_STATE)
        assert errors == [], f"{name}: {errors}"
        assert state["images"] == state["decoded"], name


# ---------------------------------------------------------------------------------------------
# The report fixes of issue 12, read back from the DOM Chromium rendered.

_DOM_FACTS = r"""(() => {
  const words = (td) => {
    const node = Array.from(td.childNodes).find(n => n.nodeType === 3);
    const out = [];
    if (!node) return out;
    const re = /\S+/g; let m;
    while ((m = re.exec(node.data))) {
      const r = document.createRange();
      r.setStart(node, m.index); r.setEnd(node, m.index + m[0].length);
      out.push([m[0], r.getClientRects().length]);
    }
    return out;
  };
  const rows = (table) => Array.from(table.tBodies[0].rows).map(tr => ({
    cls: tr.className, cells: Array.from(tr.cells).map(td => td.textContent.trim())}));
  const heads = (table) => Array.from(table.tHead.rows[0].cells).map(th => th.textContent.trim());
  const section = (el) => { const s = el.closest('section.report-section'); return s ? s.id : null; };
  return {
    width: window.innerWidth,
    kinds: Array.from(document.querySelectorAll('td.kind')).map(words),
    fits: Array.from(document.querySelectorAll('table.fits')).map(heads),
    oneStep: Array.from(document.querySelectorAll('details.one-step')).map(d => ({
      summary: d.querySelector('summary').textContent, heads: heads(d.querySelector('table')),
      cells: rows(d.querySelector('table')).map(r => r.cells[1])})),
    pi: Array.from(document.querySelectorAll('table.pi')).map(t => ({
      section: section(t), heads: heads(t), rows: rows(t)})),
    recommended: Array.from(document.querySelectorAll('table.recommended')).map(t => ({
      section: section(t), heads: heads(t), rows: rows(t)})),
    heat: Array.from(document.querySelectorAll('table.heat td[style]')).map(td => {
      const cs = getComputedStyle(td);
      return [td.firstChild.textContent, cs.backgroundColor, cs.color];
    }),
    images: Array.from(document.images).map(img => ({
      section: section(img), alt: img.alt, axes: img.dataset.axes,
      series: JSON.parse(img.dataset.series || '{}')})),
    deltaV: Array.from(document.querySelectorAll('.delta-v-note')).map(p => ({
      section: section(p), text: p.textContent})),
    captions: Array.from(document.querySelectorAll('figcaption')).map(c => ({
      section: section(c), text: c.textContent})),
    runTimes: Array.from(document.querySelectorAll('.run-times')).map(p => p.textContent),
    runTable: Array.from(document.querySelectorAll('table.run')).map(t => ({
      heads: heads(t), rows: rows(t)})),
  };
})()"""

#: Axis labels that name categories, not quantities: no unit.
_CATEGORICAL = {"trial (in recording order)", "trial (volunteer/session/trial)", "muscle group",
                "one dot per session"}
_UNIT = re.compile(r"\((s|deg|Vpp|deg/Vpp|Vpp/\(deg·s\)|%|count|unitless|deg from baseline)\)$")


def _facts(browser, page: Path) -> dict:
    errors, facts = browser.open(page, _DOM_FACTS)
    assert errors == [], f"{page.name}: {errors}"
    return facts


def _rgb(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in re.findall(r"[\d.]+", text)[:3])


def _contrast(fg: tuple[float, ...], bg: tuple[float, ...]) -> float:
    """WCAG 2 contrast ratio of two sRGB colours."""
    def lum(c):
        lin = [v / 255 / 12.92 if v / 255 <= 0.04045 else ((v / 255 + 0.055) / 1.055) ** 2.4
               for v in c]
        return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]
    hi, lo = sorted((lum(fg), lum(bg)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


@pytest.fixture(scope="module")
def example_facts(browser, example_rendered):
    from pipeline.report.html import volunteer_filename

    return {name: _facts(browser, example_rendered.folder / name)
            for name in ["cohort.html", *sorted({volunteer_filename(d["volunteer"])
                                                 for d in example_rendered.docs})]}


def test_closed_loop_never_breaks_inside_a_word(example_facts):
    for name, facts in example_facts.items():
        if name == "cohort.html":
            continue
        assert facts["width"] <= 1000  # a narrow window: the trials table is under pressure
        kinds = [tuple(w) for cell in facts["kinds"] for w in cell]
        assert ("closed", 1) in kinds and ("loop", 1) in kinds, name
        assert all(lines == 1 for _, lines in kinds), f"{name}: a kind wraps inside a word: {kinds}"


def test_one_step_prediction_is_not_shown_as_a_fit(example_facts, example_rendered):
    facts = example_facts["V01.html"]
    (fits,) = facts["fits"]
    assert "ARX fit, simulation (%)" in fits
    assert not [h for h in fits if "1-step" in h or "one-step" in h.lower() or "pred" in h]
    (one,) = facts["oneStep"]
    assert "not a fit" in one["summary"]
    assert one["heads"] == ["Test", "ARX one-step prediction fit (%)"]
    # the one-step values are printed there, and only there
    doc = next(d for d in example_rendered.docs if d["volunteer"] == "V01")
    values = [f"{t['arx']['fit_pred_pct_one_step']:.1f}" for t in doc["trials"]]
    assert values == [c for c in one["cells"]]


def test_pi_table_collapses_capped_rows_and_marks_the_recommended_one(example_facts,
                                                                       example_rendered):
    n_capped = 0
    for doc in example_rendered.docs:
        facts = example_facts[f"{doc['volunteer']}.html"]
        (pi,) = facts["pi"]
        grid = doc["pi_design"]["rows"]
        rec = doc["recommended"]
        is_rec = [abs(r["kc"] - rec["kc"]) < 1e-9 and abs(r["tc"] - rec["tc"]) < 1e-9
                  for r in grid]
        assert sum(is_rec) == 1
        capped = [r for r, hit in zip(grid, is_rec, strict=True) if r["kc_capped"] and not hit]
        n_capped += len(capped)
        assert len(pi["rows"]) == len(grid) - len(capped) + bool(capped)
        marked = [r for r in pi["rows"] if r["cls"] == "recommended"]
        assert len(marked) == 1
        cells = dict(zip(pi["heads"], marked[0]["cells"], strict=True))
        assert cells[""] == "recommended"
        assert cells["Kc (Vpp/(deg·s))"] == f"{rec['kc']:.3f}"
        assert cells["Tc (s)"] == f"{rec['tc']:.3f}"
        collapsed = [r for r in pi["rows"] if r["cls"] == "collapsed"]
        if capped:
            assert f"{len(capped)} of {len(grid)} grid points have Kc at the cap" in \
                collapsed[0]["cells"][0]
        else:
            assert collapsed == []
    assert n_capped >= 1


def test_the_issues_60_row_grid_collapses_to_11_rows(browser, docs, tmp_path):
    """The grid the issue saw: 60 rows, 51 at the Kc cap, the recommended one among them."""
    from pipeline.report import build_reports, write_pages

    doc = docs[0]
    grid = [{"pm_deg": 45.0 + 5 * (i // 6), "wc_tp": 1.5 + 0.5 * (i % 6), "wc": 0.6 + 0.1 * i,
             "kc": 1.0 + 0.3 * i if i < 9 else 4.0, "kc_formula": 1.0 + 0.3 * i,
             "tc": 0.3 + 0.04 * i, "kc_capped": i >= 9} for i in range(60)]
    doc["pi_design"] = {"rows": grid, "excluded": [], "params": {"kc_max": 4.0}}
    doc["recommended"] = {"kc": 4.0, "tc": grid[40]["tc"], "pm_deg": 80.0, "wc_tp": 3.5,
                          "criterion": "fastest", "predicted": {}}
    pages = build_reports([doc], figures=_stub_figures([doc]))
    write_pages(tmp_path, {"V01.html": pages["V01.html"]})
    (pi,) = _facts(browser, tmp_path / "V01.html")["pi"]
    assert [r["cls"] for r in pi["rows"]] == [""] * 9 + ["recommended", "collapsed"]
    assert pi["rows"][-1]["cells"][0].startswith(
        "50 of 60 grid points have Kc at the cap, Kc = 4.000 Vpp/(deg·s) (phase margin 50-90 deg")


def _stub_figures(docs) -> dict:
    """Figures as the figures stage writes them, without rendering any."""
    from pipeline.report.figures import SESSION_FIGURES

    png = ("data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAIAAACQd1PeAAAADElEQVR4nGP4"
           "//8/AAX+Av4N70a4AAAAAElFTkSuQmCC")
    entry = {"img": png, "alt": "stub", "axes": ["time (s)"], "series": {}}
    return {(d["volunteer"], d["session"]): {**{k: entry for k in SESSION_FIGURES},
                                              "model_trial": "ol"} for d in docs}


def test_negative_delta_v_is_explained(example_facts, example_rendered):
    for doc in example_rendered.docs:
        facts = example_facts[f"{doc['volunteer']}.html"]
        negative = [t["trial"] for t in doc["trials"]
                    if (t["metrics"].get("delta_v_vpp") or 0) < 0]
        (note,) = facts["deltaV"]
        assert "negative bar means it lowered the amplitude" in note["text"]
        if negative:
            assert f"Negative here: {', '.join(negative)}." in note["text"]
    assert any((t["metrics"].get("delta_v_vpp") or 0) < 0
               for d in example_rendered.docs for t in d["trials"])  # V02's trials


def test_measured_voltage_ends_when_stimulation_stops(example_facts, example_rendered):
    for doc in example_rendered.docs:
        facts = example_facts[f"{doc['volunteer']}.html"]
        (overlay,) = [i for i in facts["images"] if i["section"].endswith("-overlay")]
        for trial in doc["trials"]:
            stop = trial["stim_off_s"] - trial["stim_on_s"]
            first, last = overlay["series"][f"{trial['trial']} measured"]
            assert last < stop, (trial["trial"], last, stop)
            # the trajectory runs on past the stop: the old hold drew 80-112 Vpp there
            assert trial["trajectory"]["t_s"][-1] > stop
            assert overlay["series"][f"{trial['trial']} commanded"][1] > stop


def test_every_axis_has_its_unit(example_facts, browser, rendered):
    pages = dict(example_facts)
    pages.update({name: _facts(browser, rendered.folder / name) for name in rendered.pages
                  if name != "index.html"})
    seen = set()
    for name, facts in pages.items():
        for img in facts["images"]:
            labels = [a.strip() for a in img["axes"].split("|") if a.strip()]
            assert labels, f"{name}: an image has no axis labels: {img['alt']}"
            for label in labels:
                seen.add(label)
                assert label in _CATEGORICAL or _UNIT.search(label), f"{name}: {label!r}"
    assert {"Kc (Vpp/(deg·s))", "ΔV (Vpp)", "correlation factor r (unitless)"} <= seen


def test_heatmaps_scale_from_the_data_and_stay_readable(browser, rendered, example_facts,
                                                        example_rendered):
    facts = _facts(browser, rendered.folder / "V01.html")
    cells = [(float(t), _rgb(bg), _rgb(fg)) for t, bg, fg in facts["heat"]]
    assert len(cells) == 9 + 4  # right leg 3 x 3, left leg 2 x 2
    for _, bg, fg in cells:
        assert _contrast(fg, bg) >= 4.5  # WCAG AA for normal text
    right = cells[:9]
    off = [c for i, c in enumerate(right) if i % 4]  # off-diagonal cells
    lo, hi = min(off), max(off)
    assert hi[0] - lo[0] < 0.2 and lo[1] != hi[1]  # close values, distinct colours
    cohort = example_facts["cohort.html"]
    (caption,) = [c["text"] for c in cohort["captions"] if c["section"] == "correlation"]
    r = example_rendered.corr_df["r"]
    assert f"Colour scale r = {r.min():.3f} to {r.max():.3f}" in caption  # not a fixed -1..1
    assert r.min() > 0.5  # the example's trials all correlate: -1..1 would paint them alike


def test_small_groups_are_dots(browser, rendered):
    facts = _facts(browser, rendered.folder / "cohort.html")
    alts = {i["section"]: i["alt"] for i in facts["images"]}
    assert "dots, one per session (N < 5: no histogram)" in alts["plants"]
    assert "dots only for q+i (N < 5)" in alts["muscles"]


def test_provenance_shows_stages_and_run_times(browser, rendered):
    for name in ("cohort.html", "index.html"):
        facts = _facts(browser, rendered.folder / name)
        (times,) = facts["runTimes"]
        assert "ran from 2026-12-13T12:00:00Z to 2026-12-13T12:00:09Z" in times
        assert "None" not in times
        (run,) = facts["runTable"]
        stages = run["heads"].index("stages")
        ok = [r["cells"] for r in run["rows"] if r["cells"][2] == "ok"]
        assert ok and all(r[stages] == "ingest 0.40 s, analyze 1.20 s" for r in ok)


def test_provenance_of_a_real_run_shows_stages_and_times(browser, example_analyzed, tmp_path):
    """Through the real run: the figures, tables and report stages from OUT, then the DOM."""
    from pipeline import run
    from pipeline._io import dump_json

    source, made = example_analyzed
    out = tmp_path / "out"
    shutil.copytree(source / "mcap", out / "mcap")
    for _, doc in made:
        path = out / "analysis" / doc["volunteer"] / f"{doc['session']}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(dump_json(doc), encoding="utf-8")
    report = run.run(None, out, stages=("figures", "tables", "report"), jobs=1)
    assert report.cohort["report"]["action"] == "ran"
    for name in ("cohort.html", "index.html"):
        facts = _facts(browser, out / "reports" / name)
        (times,) = facts["runTimes"]
        assert re.search(r"ran from 20\d\d-\d\d-\d\dT[\d:]+\+00:00 to 20\d\d-", times), times
        assert "None" not in times and "not recorded" not in times
        (table,) = facts["runTable"]
        stages = table["heads"].index("stages")
        assert all(re.fullmatch(r"figures \d+\.\d\d s", r["cells"][stages])
                   for r in table["rows"]), table["rows"]

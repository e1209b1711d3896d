"""The reports in headless Chromium: no console error, every image decodes, names render as text.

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
_install_attempted = False


def _find_chromium() -> str | None:
    return shutil.which("chromium") or (
        "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


def _chromium() -> str:
    """Path of Debian's chromium; tries one apt-get install when missing, else skips."""
    global _install_attempted
    found = _find_chromium()
    if found is None and not _install_attempted and shutil.which("apt-get"):
        _install_attempted = True
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "chromium"]):
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                                      env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
            except (OSError, subprocess.TimeoutExpired) as exc:
                print(f"chromium install failed: {' '.join(cmd)}: {exc}")
                break
            if proc.returncode != 0:
                print(f"chromium install failed: {' '.join(cmd)}: {proc.stderr.strip()[-300:]}")
                break
        found = _find_chromium()
    if found is None:
        reason = "chromium is not installed and `apt-get install -y chromium` did not succeed"
        print(reason)
        pytest.skip(reason)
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
    assert stdout.count("data:image/png;base64,") == 8


def test_example_cohort_reports_in_the_browser(browser, example_rendered):
    for name in example_rendered.pages:
        errors, state = browser.open(example_rendered.folder / name, _PAGE_STATE)
        assert errors == [], f"{name}: {errors}"
        assert state["images"] == state["decoded"], name

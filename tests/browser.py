"""A headless Chromium driven over the Chrome DevTools Protocol (CDP), for the UI test.

Nothing is downloaded: the browser is the system's (Debian's ``chromium``, installed by
``.ci/run``), the protocol runs over one websocket (the ``websockets`` package). Chromium is
started with ``--remote-debugging-port=0`` and a fresh ``--user-data-dir``; it writes the port it
chose to ``<user-data-dir>/DevToolsActivePort``, and the page target's websocket is found at
``http://127.0.0.1:<port>/json/list``. `Browser.close` ends the process it started (and only it).
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect

BINARIES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--remote-debugging-port=0")


def find_chromium() -> str | None:
    """Path of a Chromium binary ($CHROMIUM, else the first of `BINARIES` on PATH), or None."""
    named = os.environ.get("CHROMIUM")
    if named:
        return shutil.which(named)
    return next((path for name in BINARIES if (path := shutil.which(name))), None)


class BrowserError(RuntimeError):
    pass


class Browser:
    """One headless Chromium with one page; `evaluate`, `wait_for`, `navigate`, `screenshot`."""

    def __init__(self, binary: str, *, width: int = 1600, height: int = 1000, timeout: float = 30.0):
        self.profile = Path(tempfile.mkdtemp(prefix="mcgru-chromium-"))
        self.log = open(self.profile / "chromium.log", "wb")
        self.process = subprocess.Popen(
            [binary, *FLAGS, f"--user-data-dir={self.profile}", f"--window-size={width},{height}",
             "about:blank"], stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT)
        self._ids = itertools.count(1)
        self.size = (width, height)
        try:
            port = self._devtools_port(timeout)
            targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10))
            page = next(t for t in targets if t["type"] == "page")
            self.socket = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout)
            self.send("Page.enable")
            self.send("Runtime.enable")
            self.send("Emulation.setDeviceMetricsOverride", width=width, height=height,
                      deviceScaleFactor=1, mobile=False)
        except BaseException:
            self.close()
            raise

    def _devtools_port(self, timeout: float) -> int:
        active = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise BrowserError(f"chromium exited with {self.process.returncode}: {self.log_text()}")
            if active.exists() and active.read_text().strip():
                return int(active.read_text().split()[0])
            time.sleep(0.1)
        raise BrowserError(f"chromium wrote no DevToolsActivePort in {timeout:g} s: {self.log_text()}")

    def log_text(self) -> str:
        self.log.flush()
        return (self.profile / "chromium.log").read_text(errors="replace")[-2000:]

    def send(self, method: str, timeout: float = 60.0, **params) -> dict:
        """One CDP command; its result (events that arrive in between are dropped)."""
        message_id = next(self._ids)
        self.socket.send(json.dumps({"id": message_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.socket.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == message_id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression}: {result['exceptionDetails'].get('text')} "
                               f"{result['exceptionDetails'].get('exception', {}).get('description', '')}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0, what: str | None = None):
        """Poll `expression` until it is truthy; its value. BrowserError naming `what` after
        `timeout` seconds, with the page's visible text."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out after {timeout:g} s waiting for {what or expression}; "
                                   f"the page shows: {self.text()[:3000]!r}")
            time.sleep(0.25)

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'", what=f"{url} to load")

    def click_text(self, text: str, timeout: float = 30.0) -> None:
        """A real mouse click (pressed, released) on the middle of the innermost visible element
        whose text is ``text``, waited for up to ``timeout`` seconds (the page renders
        asynchronously); BrowserError when none appears."""
        point = self.wait_for(
            "(() => { const hits = [...document.querySelectorAll('body *')].filter(e =>"
            f" e.innerText && e.innerText.trim() === {json.dumps(text)} && e.getClientRects().length);"
            " const inner = hits.filter(e => !hits.some(o => o !== e && e.contains(o)));"
            " if (!inner.length) return null; const r = inner[0].getBoundingClientRect();"
            " return [r.x + r.width / 2, r.y + r.height / 2]; })()", timeout, f"an element showing {text!r}")
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", type=kind, x=point[0], y=point[1], button="left",
                      clickCount=1)

    def text(self) -> str:
        """The page's visible text."""
        return self.evaluate("document.body ? document.body.innerText : ''") or ""

    def screenshot(self, path: str | Path, *, full_page: bool = False) -> Path:
        """A PNG of the viewport (or of the whole scrollable page) to ``path``."""
        params = {"format": "png"}
        if full_page:
            width, height = self.evaluate(
                "[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
            params.update(captureBeyondViewport=True, clip={
                "x": 0, "y": 0, "width": max(width, self.size[0]), "height": min(height, 6000),
                "scale": 1})
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(self.send("Page.captureScreenshot", **params)["data"]))
        return path

    def close(self) -> None:
        """Close the page's socket and end the Chromium process this object started."""
        socket = getattr(self, "socket", None)
        if socket is not None:
            try:
                self.send("Browser.close", timeout=5)
            except Exception:  # the browser closing its socket first is fine
                pass
            socket.close()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10)
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""Headless Chromium driven over the Chrome DevTools protocol (tests and `rtctl bench ar`).

Debian's ``chromium`` runs headless with software WebGL (SwiftShader); the
DevTools endpoint is found from the "DevTools listening on ws://..." line
chromium prints, and the page target from ``/json/list``.  A fresh
``--user-data-dir`` per run keeps runs independent.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

log = logging.getLogger(__name__)

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # software WebGL: newer chromium wants the opt-in for SwiftShader
    "--enable-unsafe-swiftshader",
    # keep animation frames coming although no window is visible
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
]


class BrowserError(RuntimeError):
    """Chromium missing, not starting, or a page evaluation that failed."""


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessChromium:
    """One headless chromium showing ``url``; use as a context manager."""

    def __init__(
        self,
        url: str,
        width: int = 1280,
        height: int = 800,
        start_timeout_s: float = 60.0,
        extra_flags: list[str] | None = None,
    ):
        self.url, self.width, self.height = url, width, height
        self.extra_flags = list(extra_flags or [])
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._ws = None
        self._id = 0
        self._profile: str | None = None
        self._devtools = threading.Event()
        self._devtools_url: str | None = None
        self._lock = threading.Lock()

    def __enter__(self) -> "HeadlessChromium":
        from websockets.sync.client import connect

        exe = find_chromium()
        if exe is None:
            raise BrowserError("chromium not found: apt-get install -y chromium (listed in .ci/setup)")
        self._profile = tempfile.mkdtemp(prefix="rtctl-chromium-")
        cmd = [
            exe,
            *FLAGS,
            *self.extra_flags,
            f"--user-data-dir={self._profile}",
            "--remote-debugging-port=0",
            "--remote-allow-origins=*",
            f"--window-size={self.width},{self.height}",
            self.url,
        ]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            self._attach(connect)
        except BaseException:
            self.close()  # never leave a browser behind
            raise
        return self

    def _attach(self, connect) -> None:
        threading.Thread(target=self._drain, daemon=True).start()
        if not self._devtools.wait(self.start_timeout_s) or not self._devtools_url:
            raise BrowserError(f"chromium did not open its DevTools endpoint within {self.start_timeout_s} s")
        port = re.search(r":(\d+)/", self._devtools_url).group(1)
        deadline = time.monotonic() + self.start_timeout_s
        page = None
        while page is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                    page = next((t for t in json.load(r) if t.get("type") == "page"), None)
            except (OSError, ValueError) as exc:  # a loaded machine: the endpoint answers late
                log.debug("DevTools /json/list not ready: %s", exc)
            if page is None:
                time.sleep(0.05)  # the page target appears a moment after the browser endpoint
        if page is None:
            raise BrowserError(f"chromium opened no page target within {self.start_timeout_s} s")
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(
            connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        )

    def __exit__(self, *exc) -> None:
        self.close()

    def _drain(self) -> None:
        for line in self._proc.stderr:
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m and not self._devtools.is_set():
                self._devtools_url = m.group(1)
                self._devtools.set()
        self._devtools.set()  # process ended

    def call(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        """Send one DevTools command and return its result."""
        with self._lock:
            self._id += 1
            cid = self._id
            self._ws.send(json.dumps({"id": cid, "method": method, "params": params or {}}))
            deadline = time.monotonic() + timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BrowserError(f"{method}: no answer within {timeout_s} s")
                msg = json.loads(self._ws.recv(timeout=left))
                if msg.get("id") == cid:
                    if "error" in msg:
                        raise BrowserError(f"{method}: {msg['error']}")
                    return msg.get("result", {})

    def evaluate(self, expression: str):
        """Value of a JavaScript expression in the page (JSON-serialisable values)."""
        r = self.call(
            "Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True}
        )
        if "exceptionDetails" in r:
            raise BrowserError(f"page raised: {r['exceptionDetails'].get('text')} {r['exceptionDetails']}")
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 30.0, poll_s: float = 0.02):
        """Poll ``expression`` until it is truthy; returns its value, raises BrowserError on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out after {timeout_s} s waiting for {expression}")
            time.sleep(poll_s)

    def screenshot(self, path: str | Path) -> Path:
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._stack.close()
            except Exception:  # the browser already went away
                pass
            self._ws = None
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(10)
            self._proc = None
        if self._profile:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None

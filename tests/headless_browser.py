"""A real headless Chromium driven over the DevTools protocol, standard library only.

``--remote-debugging-pipe``: the browser reads commands from its fd 3 and writes replies and
events to its fd 4, one JSON object per message, each followed by a NUL byte. :class:`Browser`
opens one page target, records what a page did wrong (console errors, uncaught exceptions, log
errors, failed requests) and every URL it requested, evaluates scripts and takes screenshots.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
INSTALL_HINT = ("no chromium found: run `bash scripts/ensure-chromium.sh` (root with apt installs Debian's "
                "chromium; `make venv` runs it) or set PIH_CHROMIUM to a Chromium or Chrome binary")


def find_chromium() -> str | None:
    """The browser binary: ``$PIH_CHROMIUM``, else the first of :data:`CANDIDATES` on the PATH."""
    given = os.environ.get("PIH_CHROMIUM")
    if given:
        return given if shutil.which(given) else None
    return next((shutil.which(c) for c in CANDIDATES if shutil.which(c)), None)


def _high_fd(fd: int) -> int:
    """``fd`` moved to a number >= 10 (close-on-exec), so the child's dup2 onto 3 and 4 cannot clobber it."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return high


class BrowserError(RuntimeError):
    pass


class Browser:
    """One headless Chromium with one page of ``width`` x ``height`` CSS pixels."""

    def __init__(self, executable: str, width: int = 1280, height: int = 800, timeout: float = 30.0) -> None:
        self.timeout = timeout
        self._profile = tempfile.mkdtemp(prefix="pih-chromium-")
        to_browser_r, self._to_browser = (_high_fd(f) for f in os.pipe())
        self._from_browser, from_browser_w = (_high_fd(f) for f in os.pipe())

        def child_fds() -> None:  # runs in the child between fork and exec
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self._stderr = tempfile.TemporaryFile()
        args = [executable, "--headless=new", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--enable-logging=stderr", "--v=0", f"--user-data-dir={self._profile}",
                f"--window-size={width},{height}", "about:blank"]
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
                                     close_fds=False, preexec_fn=child_fds)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._next_id = 0
        self._replies: dict[int, dict] = {}
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.session = self._open_page(width, height)

    # ------------------------------------------------------------------ protocol
    def _read(self) -> None:
        buffer = b""
        while True:
            chunk = os.read(self._from_browser, 1 << 16)
            if not chunk:
                break
            buffer += chunk
            *messages, buffer = buffer.split(b"\0")
            with self._cond:
                for m in messages:
                    msg = json.loads(m)
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send a command and wait for its result; :class:`BrowserError` on a protocol error."""
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        with self._cond:
            while msg["id"] not in self._replies:
                if not self._cond.wait(max(0.0, deadline - time.monotonic())) and time.monotonic() > deadline:
                    raise BrowserError(f"{method}: no reply in {self.timeout} s; {self.stderr_tail()}")
                if self.proc.poll() is not None and msg["id"] not in self._replies:
                    raise BrowserError(f"{method}: the browser exited ({self.proc.returncode}); {self.stderr_tail()}")
            reply = self._replies.pop(msg["id"])
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    def page(self, method: str, params: dict | None = None) -> dict:
        """A command to the page's session."""
        return self.send(method, params, self.session)

    def wait_event(self, method: str, since: int = 0) -> dict:
        """The first event ``method`` of the page at index ``since`` or later (waiting for it)."""
        deadline = time.monotonic() + self.timeout
        with self._cond:
            while True:
                for e in self.events[since:]:
                    if e.get("method") == method and e.get("sessionId") == self.session:
                        return e
                if time.monotonic() > deadline:
                    raise BrowserError(f"no {method} in {self.timeout} s; {self.stderr_tail()}")
                self._cond.wait(0.1)

    def _open_page(self, width: int, height: int) -> str:
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable", {}, session)
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session)
        return session

    # ------------------------------------------------------------------ use
    def load(self, url: str) -> None:
        """Navigate to ``url`` and wait for its load event."""
        since = len(self.events)
        result = self.page("Page.navigate", {"url": url})
        if result.get("errorText"):
            raise BrowserError(f"cannot load {url}: {result['errorText']}")
        self.wait_event("Page.loadEventFired", since)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression (promises awaited); :class:`BrowserError` if it throws."""
        result = self.page("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in result:
            raise BrowserError(f"script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        """The viewport as a PNG."""
        data = self.page("Page.captureScreenshot", {"format": "png"})["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)

    def problems(self) -> list[str]:
        """Console errors, uncaught exceptions, log errors and failed requests of the page so far."""
        out = []
        with self._cond:
            events = [e for e in self.events if e.get("sessionId") == self.session]
        for e in events:
            method, p = e.get("method"), e.get("params", {})
            if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console." + p["type"] + ": " + " ".join(str(a.get("value", a.get("description", "")))
                                                                    for a in p.get("args", [])))
            elif method == "Runtime.exceptionThrown":
                details = p.get("exceptionDetails", {})
                out.append(f"exception: {details.get('exception', {}).get('description') or details.get('text')}")
            elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(f"log error: {p['entry'].get('text')} ({p['entry'].get('url', '')})")
            elif method == "Network.loadingFailed":
                out.append(f"failed request: {p.get('errorText')} ({self._url_of(events, p.get('requestId'))})")
        return out

    def requested_urls(self) -> list[str]:
        """Every URL the page requested (data: URLs included where the browser reports them)."""
        with self._cond:
            return [e["params"]["request"]["url"] for e in self.events
                    if e.get("sessionId") == self.session and e.get("method") == "Network.requestWillBeSent"]

    @staticmethod
    def _url_of(events: list[dict], request_id: str | None) -> str:
        for e in events:
            if e.get("method") == "Network.requestWillBeSent" and e["params"].get("requestId") == request_id:
                return e["params"]["request"]["url"]
        return "?"

    def stderr_tail(self, n: int = 1500) -> str:
        self._stderr.seek(0)
        return "browser stderr: " + self._stderr.read().decode(errors="replace")[-n:]

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.send("Browser.close")
        except (BrowserError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for fd in (self._to_browser, self._from_browser):
            try:
                os.close(fd)
            except OSError:
                pass
        self._stderr.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

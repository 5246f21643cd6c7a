"""Headless Chromium driven through the DevTools protocol over a pipe (``--remote-debugging-pipe``).

Chromium reads commands from its fd 3 and writes replies and events to fd 4, one JSON object
per message, each ended by a NUL byte. A page is opened in its own target; the ``Network``
domain of that target reports every request the page makes (``Network.requestWillBeSent``,
``Network.webSocketCreated``), which is how the tests see that the page made none: requests
of the browser itself (update checks, sign-in probes) belong to no page and are not counted.
All host names resolve to nothing (``--host-resolver-rules``), so no test can reach the network
even if a page tried. ``Page.captureScreenshot`` takes the picture.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time

import pytest

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu",
    # WebGL through SwiftShader (software) when there is no GPU; plotly's 3D scenes need WebGL.
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-default-apps", "--disable-extensions", "--disable-domain-reliability", "--disable-breakpad",
    "--metrics-recording-only", "--no-default-browser-check", "--mute-audio", "--hide-scrollbars",
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--remote-debugging-pipe",
]


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class DevToolsError(RuntimeError):
    pass


class Browser:
    """One headless Chromium; :meth:`open` loads a page and returns its :class:`PageResult`."""

    def __init__(self, executable: str, profile: str):
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        # Moved above fd 4 so that the child's dup2 onto 3 and 4 cannot overwrite them.
        high_r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD_CLOEXEC, 10)
        high_w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(to_browser_r)
        os.close(from_browser_w)

        def wire_pipes():  # in the child: fd 3 reads commands, fd 4 writes replies (dup2: inheritable)
            os.dup2(high_r, 3)
            os.dup2(high_w, 4)

        # close_fds=False keeps the fds 3 and 4 made by wire_pipes; every other fd of ours is
        # close-on-exec (PEP 446), so nothing else leaks into the browser.
        self.proc = subprocess.Popen(
            [executable, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=wire_pipes, close_fds=False,
        )
        to_browser_r, from_browser_w = high_r, high_w
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
        except (DevToolsError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_browser)
        os.close(self._from_browser)

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DevToolsError("timed out waiting for Chromium")
            ready, _, _ = select.select([self._from_browser], [], [], left)
            if ready:
                chunk = os.read(self._from_browser, 1 << 20)
                if not chunk:
                    raise DevToolsError(f"Chromium closed the pipe (exit code {self.proc.poll()})")
                self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def send(self, method: str, params: dict | None = None, *, session: str | None = None, timeout: float = 30) -> dict:
        self._next_id += 1
        msg = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise DevToolsError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_for(self, predicate, timeout: float) -> bool:
        """Reads events until ``predicate(event)`` holds for one (True) or the time is up (False)."""
        if any(predicate(e) for e in self.events):
            return True
        deadline = time.monotonic() + timeout
        try:
            while True:
                event = self._read_message(deadline)
                self.events.append(event)
                if predicate(event):
                    return True
        except DevToolsError:
            return False

    def open(self, url: str, *, width: int = 1400, height: int = 850, ready_js: str = "true",
             timeout: float = 30) -> "PageResult":
        """Loads ``url`` in a new tab, waits for the load event and for ``ready_js`` to be true
        (or ``timeout``), then two animation frames, and takes a screenshot."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        try:
            self.events.clear()
            for domain in ("Network.enable", "Page.enable", "Runtime.enable"):
                self.send(domain, session=session)
            self.send("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=session)
            self.send("Page.navigate", {"url": url}, session=session)
            start = time.monotonic()
            loaded = self.wait_for(lambda e: e.get("method") == "Page.loadEventFired" and e.get("sessionId") == session,
                                   timeout)
            ready = False
            while loaded and time.monotonic() - start < timeout:
                value = self.send("Runtime.evaluate", {"expression": f"Boolean({ready_js})", "returnByValue": True},
                                  session=session)["result"].get("value")
                if value:
                    ready = True
                    break
                time.sleep(0.1)
            frames = "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))"
            self.send("Runtime.evaluate", {"expression": frames, "awaitPromise": True}, session=session)
            shot = self.send("Page.captureScreenshot", {"format": "png"}, session=session)["data"]
            events = [e for e in self.events if e.get("sessionId") == session]
            return PageResult(url, loaded, ready, base64.b64decode(shot), events)
        finally:
            self.send("Target.closeTarget", {"targetId": target})


class PageResult:
    def __init__(self, url: str, loaded: bool, ready: bool, screenshot_png: bytes, events: list[dict]):
        self.url = url
        self.loaded = loaded
        self.ready = ready
        self.screenshot_png = screenshot_png
        self.events = events

    @property
    def request_urls(self) -> list[str]:
        """Every URL the page requested or opened a WebSocket to (the page's own URL included)."""
        urls = []
        for e in self.events:
            if e.get("method") == "Network.requestWillBeSent":
                urls.append(e["params"]["request"]["url"])
            elif e.get("method") == "Network.webSocketCreated":
                urls.append(e["params"]["url"])
        return urls

    @property
    def remote_request_urls(self) -> list[str]:
        """Requests that would leave the machine: anything but file:, data:, blob:, about:."""
        return [u for u in self.request_urls if u.split(":", 1)[0].lower() not in ("file", "data", "blob", "about")]


@pytest.fixture(scope="session")
def browser():
    executable = find_chromium()
    if executable is None:
        pytest.skip("chromium is not installed (scripts/bootstrap.sh installs it; CI runs this test)")
    with tempfile.TemporaryDirectory(prefix="sbax-chromium-") as profile:
        b = Browser(executable, profile)
        try:
            b.send("Browser.getVersion", timeout=30)
        except DevToolsError as exc:
            b.proc.kill()
            pytest.fail(f"chromium did not answer on the DevTools pipe: {exc}")
        yield b
        b.close()

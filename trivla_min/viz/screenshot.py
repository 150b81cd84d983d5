"""Headless screenshots of web pages (the viser HTML export, the rerun web viewer) with Chromium.

Chromium's own ``--screenshot`` flag fires at the load event, before a WebGL scene has drawn,
so :func:`screenshot_url` drives the DevTools protocol: start ``chromium --headless
--remote-debugging-port=0``, ``Page.navigate``, wait, ``Page.captureScreenshot``. Software WebGL
(SwiftShader, ``--enable-unsafe-swiftshader``) renders both viewers on a machine with no GPU.
Used by tests/test_viewers.py and figures/viewer_screenshots.py; needs Debian's ``chromium``.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",  # software WebGL, without the deprecation fallback warning
    "--disable-background-networking",
    "--no-first-run",
    "--disable-quic",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--mute-audio",
)
# viser's "software WebGL" toast, and its canvas fade-in: the canvas opacity creeps from 0 to 1
# frame by frame, which takes 15+ s with software WebGL.
_HIDE_NOTIFICATIONS_JS = (
    "document.querySelectorAll('.mantine-Notifications-root, .mantine-Notification-root')"
    ".forEach(e => e.remove());"
    "const st = document.createElement('style');"
    "st.textContent = 'canvas { opacity: 1 !important; }';"
    "document.head.appendChild(st);"
)


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable on PATH (Debian's package is ``chromium``), or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def screenshot_html(html: str | Path, png: str | Path, **options) -> Path:
    """:func:`screenshot_url` of a local HTML file; ``options`` are that function's (size, wait_s,
    hide_notifications, chromium, timeout_s)."""
    html = Path(html).resolve()
    if not html.is_file():
        raise FileNotFoundError(f"no HTML file at {html}")
    return screenshot_url(html.as_uri(), png, **options)


def screenshot_url(
    url: str,
    png: str | Path,
    size: tuple[int, int] = (800, 600),
    wait_s: float = 8.0,
    hide_notifications: bool = True,
    chromium: str | None = None,
    timeout_s: float = 60.0,
) -> Path:
    """Open ``url`` (file://, http://127.0.0.1:...) in headless Chromium, let it run ``wait_s``
    seconds (the page plays its timeline meanwhile), and save a PNG of the window. Chromium's
    ``--screenshot`` flag fires at the load event, before a WebGL scene has drawn (and software
    WebGL fades the scene in over several seconds), so this drives the DevTools protocol:
    Page.navigate, wait, Page.captureScreenshot. ``hide_notifications`` removes viser's "software
    WebGL" toast and ends the canvas fade-in (opacity 1) before the shot."""
    from websockets.sync.client import connect

    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no chromium on PATH: install Debian's 'chromium' package (apt-get install chromium)")
    png = Path(png)
    profile = tempfile.mkdtemp(prefix="trivla-chromium-")
    w, h = size
    proc = _start_chromium(exe, profile, w, h)
    try:
        deadline = time.monotonic() + timeout_s + wait_s
        port = _devtools_port(proc, deadline)
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep draining its log
        with connect(_page_websocket_url(port), max_size=None, open_timeout=10) as ws:
            shot = _capture(_DevTools(ws, deadline), url, size, wait_s, hide_notifications)
        png.parent.mkdir(parents=True, exist_ok=True)
        png.write_bytes(base64.b64decode(shot["data"]))
        return png
    finally:
        _stop_chromium(proc, profile)


def _start_chromium(exe: str, profile: str, w: int, h: int) -> subprocess.Popen:
    """Start headless Chromium on about:blank with DevTools on a free port (its log on stderr)."""
    return subprocess.Popen(
        [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={w},{h}",
         "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _devtools_port(proc: subprocess.Popen, deadline: float) -> int:
    """The DevTools port Chromium announces on stderr, waiting for it until ``deadline``."""
    port = None
    while port is None:  # "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/..."
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            raise RuntimeError(f"chromium exited with code {proc.returncode} before DevTools started")
        m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
        if m:
            port = int(m.group(1))
        if time.monotonic() > deadline:
            raise TimeoutError("chromium did not start DevTools in time")
    return port


def _page_websocket_url(port: int) -> str:
    """The DevTools websocket of Chromium's first page (tab)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
        pages = [p for p in json.load(r) if p.get("type") == "page"]
    return pages[0]["webSocketDebuggerUrl"]


class _DevTools:
    """DevTools protocol calls over one websocket: send a command, wait for its answer."""

    def __init__(self, ws, deadline: float):
        self.ws, self.deadline = ws, deadline
        self._ids = iter(range(1, 1 << 30))

    def call(self, method: str, **params) -> dict:
        """Send ``method`` with ``params`` and return its result (RuntimeError on a DevTools error)."""
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=max(1.0, self.deadline - time.monotonic())))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})


def _capture(dev: _DevTools, url: str, size: tuple[int, int], wait_s: float, hide_notifications: bool) -> dict:
    """Open ``url`` in a ``size`` window, wait ``wait_s`` seconds and take the screenshot (base64 PNG)."""
    w, h = size
    dev.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
    dev.call("Page.navigate", url=url)
    time.sleep(wait_s)
    if hide_notifications:
        dev.call("Runtime.evaluate", expression=_HIDE_NOTIFICATIONS_JS)
        time.sleep(0.5)
    return dev.call("Page.captureScreenshot", format="png")


def _stop_chromium(proc: subprocess.Popen, profile: str) -> None:
    """End Chromium (killing it if it does not stop within 10 s) and remove its profile folder."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    shutil.rmtree(profile, ignore_errors=True)

"""Headless screenshots of web pages (the viser HTML export, the rerun web viewer) with Chromium.

Chromium's own ``--screenshot`` flag fires at the load event, before a WebGL scene has drawn,
so :func:`screenshot_url` drives the DevTools protocol: start ``chromium --headless
--remote-debugging-port=0``, ``Page.navigate``, wait, ``Page.captureScreenshot``. Software WebGL
(SwiftShader, ``--enable-unsafe-swiftshader``) renders both viewers on a machine with no GPU.
Used by tests/test_viewers.py and figures/viewer_screenshots.py; needs Debian's ``chromium``.
"""

from __future__ import annotations

import threading
import time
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


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable on PATH (Debian's package is ``chromium``), or None."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def screenshot_html(
    html: str | Path,
    png: str | Path,
    size: tuple[int, int] = (800, 600),
    wait_s: float = 8.0,
    hide_notifications: bool = True,
    chromium: str | None = None,
    timeout_s: float = 60.0,
) -> Path:
    """Open ``html`` in headless Chromium, let it run ``wait_s`` seconds (the page plays its
    timeline meanwhile), and save a PNG of the window. Chromium's ``--screenshot`` flag fires at
    the load event, before a WebGL scene has drawn (and software WebGL fades the scene in over
    several seconds), so this drives the DevTools protocol: Page.navigate, wait,
    Page.captureScreenshot. ``hide_notifications`` removes viser's "software WebGL" toast and ends the canvas fade-in
    (opacity 1) before the shot."""
    html = Path(html).resolve()
    if not html.is_file():
        raise FileNotFoundError(f"no HTML file at {html}")
    return screenshot_url(html.as_uri(), png, size, wait_s, hide_notifications, chromium, timeout_s)


def screenshot_url(
    url: str,
    png: str | Path,
    size: tuple[int, int] = (800, 600),
    wait_s: float = 8.0,
    hide_notifications: bool = True,
    chromium: str | None = None,
    timeout_s: float = 60.0,
) -> Path:
    """:func:`screenshot_html` for any URL (file://, http://127.0.0.1:...)."""
    import base64
    import json
    import re
    import shutil
    import subprocess
    import tempfile
    import urllib.request

    from websockets.sync.client import connect

    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no chromium on PATH: install Debian's 'chromium' package (apt-get install chromium)")
    png = Path(png)
    profile = tempfile.mkdtemp(prefix="trivla-chromium-")
    w, h = size
    proc = subprocess.Popen(
        [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={w},{h}",
         "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + timeout_s + wait_s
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
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep draining its log
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [p for p in json.load(r) if p.get("type") == "page"]
        with connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
            ids = iter(range(1, 1 << 30))

            def call(method, **params):
                i = next(ids)
                ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv(timeout=max(1.0, deadline - time.monotonic())))
                    if msg.get("id") == i:
                        if "error" in msg:
                            raise RuntimeError(f"DevTools {method}: {msg['error']}")
                        return msg.get("result", {})

            call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
            call("Page.navigate", url=url)
            time.sleep(wait_s)
            if hide_notifications:
                # viser's "software WebGL" toast, and its canvas fade-in: the canvas opacity
                # creeps from 0 to 1 frame by frame, which takes 15+ s with software WebGL.
                call("Runtime.evaluate", expression=(
                    "document.querySelectorAll('.mantine-Notifications-root, .mantine-Notification-root')"
                    ".forEach(e => e.remove());"
                    "const st = document.createElement('style');"
                    "st.textContent = 'canvas { opacity: 1 !important; }';"
                    "document.head.appendChild(st);"))  # fmt: skip
                time.sleep(0.5)
            shot = call("Page.captureScreenshot", format="png")
        png.parent.mkdir(parents=True, exist_ok=True)
        png.write_bytes(base64.b64decode(shot["data"]))
        return png
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(profile, ignore_errors=True)

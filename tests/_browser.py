"""A real headless browser for the viewer tests: Debian's chromium driven over the DevTools protocol.

No browser download, no driver: ``chromium --headless --remote-debugging-port=0`` is started with background
networking off, and this module talks to its page target through a websocket (``websockets`` is a viser
dependency).  WebGL is rendered by SwiftShader (``--disable-gpu`` / ``--enable-unsafe-swiftshader``).
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """Path of a chromium binary ($POPESFM_CHROMIUM, then the usual names on PATH), or None."""
    env = os.environ.get("POPESFM_CHROMIUM")
    if env and Path(env).is_file():
        return env
    for name in CANDIDATES:
        p = shutil.which(name)
        if p:
            return p
    return None


CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-default-apps",
    "--disable-dev-shm-usage",
    "--mute-audio",
    "--hide-scrollbars",
    "--metrics-recording-only",
    "--password-store=basic",
    "--use-mock-keychain",
    "--disable-features=Translate,MediaRouter,OptimizationHints",
]


class Browser:
    """One headless chromium with one page.  ``with Browser() as b: b.goto(url); b.screenshot()``."""

    def __init__(self, width: int = 1280, height: int = 800, binary: str | None = None, timeout: float = 20.0):
        self.binary = binary or find_chromium()
        if self.binary is None:
            raise FileNotFoundError("no chromium found (install Debian's chromium: make test-sysdeps)")
        self.width, self.height, self.timeout = width, height, timeout
        self._ids = itertools.count(1)
        self._tmp = tempfile.mkdtemp(prefix="popesfm-chromium-")
        self.proc = subprocess.Popen(
            [
                self.binary,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={self._tmp}",
                f"--window-size={width},{height}",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        from websockets.sync.client import connect

        port_file = Path(self._tmp) / "DevToolsActivePort"
        t_end = time.monotonic() + self.timeout
        while not port_file.is_file() or len(port_file.read_text().splitlines()) < 2:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self.proc.returncode}")
            if time.monotonic() > t_end:
                raise TimeoutError("chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(port_file.read_text().splitlines()[0])
        page = None
        while page is None:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                targets = json.loads(r.read())
            page = next((t for t in targets if t.get("type") == "page"), None)
            if page is None:
                if time.monotonic() > t_end:
                    raise TimeoutError("chromium has no page target")
                time.sleep(0.05)
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=self.timeout)
        self.send("Page.enable")
        self.send("Runtime.enable")
        self.send(
            "Emulation.setDeviceMetricsOverride",
            width=self.width,
            height=self.height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def send(self, method: str, **params):
        """One DevTools command; returns its result (events in between are dropped)."""
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        t_end = time.monotonic() + self.timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, t_end - time.monotonic())))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    # ---------------------------------------------------------------------------------------------------
    def goto(self, url: str) -> None:
        self.send("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'")

    def evaluate(self, expression: str):
        r = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"JS error: {r['exceptionDetails'].get('text')} in {expression[:80]}")
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout: float | None = None, interval: float = 0.1):
        """Poll a JS expression until it is truthy; returns its value (TimeoutError otherwise)."""
        t_end = time.monotonic() + (timeout or self.timeout)
        while True:
            v = self.evaluate(expression)
            if v:
                return v
            if time.monotonic() > t_end:
                raise TimeoutError(f"timed out waiting for: {expression[:120]}")
            time.sleep(interval)

    def text(self) -> str:
        """The page's visible text (document.body.innerText)."""
        return self.evaluate("document.body ? document.body.innerText : ''") or ""

    def click_text(self, text: str, selector: str = "button") -> bool:
        """Click the first ``selector`` element whose text contains ``text``; True when one was found."""
        js = (
            f"(() => {{ const t = {json.dumps(text)}; for (const e of document.querySelectorAll("
            f"{json.dumps(selector)})) {{ if (e.innerText.includes(t)) {{ e.scrollIntoView(); e.click(); "
            f"return true; }} }} return false; }})()"
        )
        return bool(self.evaluate(js))

    def screenshot(self, path: str | Path | None = None) -> np.ndarray:
        """PNG screenshot of the viewport as (H, W, 3) uint8 RGB; also written to ``path`` if given."""
        from PIL import Image

        data = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        if path is not None:
            Path(path).write_bytes(data)
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    # ---------------------------------------------------------------------------------------------------
    def close(self) -> None:
        try:
            if getattr(self, "ws", None) is not None:
                self.ws.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def count_color(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 60) -> int:
    """Number of pixels of ``img`` within ``tol`` (per channel) of ``rgb``."""
    d = np.abs(img.astype(np.int16) - np.array(rgb, np.int16)).max(axis=-1)
    return int((d <= tol).sum())

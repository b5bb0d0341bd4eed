"""Headless Chromium driven over the DevTools protocol on a pipe (--remote-debugging-pipe:
NUL-separated JSON on fds 3 and 4), so a test can wait for a WebGL page such as Rerun's
web viewer to draw before it takes the screenshot. Standard library only; nothing listens
on the network."""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                  "--remote-debugging-pipe")


def chromium() -> str | None:
    """The browser binary (Debian's /usr/bin/chromium is a wrapper script)."""
    for exe in ("/usr/lib/chromium/chromium", shutil.which("chromium"),
                shutil.which("chromium-browser")):
        if exe and Path(exe).exists():
            return exe
    return None


class Chromium:
    """One headless browser; ``screenshot(url, wait_s)`` returns PNG bytes."""

    def __init__(self, width: int = 1400, height: int = 1000):
        exe = chromium()
        if exe is None:
            raise RuntimeError("chromium not installed")
        self.profile = tempfile.mkdtemp(prefix="prvbench-chromium-")
        to_r, to_w = os.pipe()      # commands: browser reads fd 3
        from_r, from_w = os.pipe()  # replies: browser writes fd 4

        def fds():   # runs before the child closes its fds: 3 and 4 are kept
            t, f = (fcntl.fcntl(x, fcntl.F_DUPFD, 10) for x in (to_r, from_w))
            os.dup2(t, 3)
            os.dup2(f, 4)

        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", "about:blank"],
            preexec_fn=fds, pass_fds=(3, 4), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(to_r)
        os.close(from_w)
        self.w, self.r = os.fdopen(to_w, "wb"), os.fdopen(from_r, "rb")
        self.next_id, self.buf = 0, b""
        self.width, self.height = width, height

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        self.w.flush()
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            while b"\0" not in self.buf:
                chunk = os.read(self.r.fileno(), 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self.buf += chunk
            raw, self.buf = self.buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
        raise TimeoutError(method)

    def screenshot(self, url: str, wait_s: float = 20.0) -> bytes:
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target,
                                                      "flatten": True})["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": self.width, "height": self.height, "deviceScaleFactor": 1,
                   "mobile": False}, session)
        self.call("Page.navigate", {"url": url}, session)
        self.session = session
        time.sleep(wait_s)      # the viewer's wasm loads, then it fetches and draws
        return self.capture()

    def capture(self) -> bytes:
        """The page opened by the last ``screenshot``, as it is now."""
        shot = self.call("Page.captureScreenshot", {"format": "png"}, self.session)
        return base64.b64decode(shot["data"])

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.call("Browser.close", timeout_s=5)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
        for f in (self.w, self.r):
            with contextlib.suppress(OSError):
                f.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def png_pixels(png: bytes):
    """The screenshot as an (h, w, 3) uint8 array (matplotlib reads PNG)."""
    import io

    import matplotlib.image as mpimg
    import numpy as np

    img = mpimg.imread(io.BytesIO(png), format="png")
    return (np.asarray(img)[..., :3] * 255).round().astype("uint8")


def save(png: bytes, path: Path) -> Path:
    path.write_bytes(png)
    return path

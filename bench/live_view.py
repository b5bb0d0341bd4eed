"""``--live``: measured, twin and residual signals streamed to a Rerun viewer with the
replay's blueprint. Modes: ``serve`` (a web viewer bound to 127.0.0.1 only, started as
a child process), ``spawn`` (a native viewer), or a ``rerun+http://...`` URL to connect
to. Samples are decimated to at most 1 kS/s per signal for the viewer; the recording
keeps them all."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import rerun as rr

from drivers.daq import Chunk
from prvbench.errors import PrvbenchError
from recordings.rerun_export import blueprint, send_events, send_scalars, stop_serving

VIEW_RATE_HZ = 1000.0


class LiveViewError(PrvbenchError):
    """The live viewer cannot start (no display, no viewer binary, port in use)."""


def _wait_port(port: int, proc: subprocess.Popen | None = None, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise LiveViewError(f"the Rerun viewer exited at start (code {proc.returncode})")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise LiveViewError(f"the Rerun viewer did not come up on 127.0.0.1:{port}")


def has_display() -> bool:
    """A native viewer needs a window system (X11 or Wayland on Linux)."""
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class LiveView:
    FLUSH_TIMEOUT_S = 2.0   # a viewer that stopped reading never holds the run's exit

    def __init__(self, mode: str = "serve", web_port: int = 9090, grpc_port: int = 9876):
        self.mode = mode
        self.flush_error = ""
        self.proc: subprocess.Popen | None = None
        self.rec = rr.RecordingStream("prvbench-live")
        if mode == "serve":
            self.proc = serve_empty(web_port, grpc_port)
            _wait_port(grpc_port, self.proc)
            self.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self.link = viewer_link(web_port, self.url)
        elif mode == "spawn":
            if not has_display():
                raise LiveViewError("--live spawn needs a display for the native viewer and "
                                    "none is set (DISPLAY/WAYLAND_DISPLAY); use --live serve "
                                    "for a web viewer on 127.0.0.1")
            self.proc = spawn_viewer(grpc_port)
            _wait_port(grpc_port, self.proc)
            self.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self.link = f"a native Rerun viewer window ({self.url})"
        else:
            self.url = mode
            self.link = mode
        self.rec.connect_grpc(self.url)
        self.rec.send_blueprint(blueprint())

    def _send(self, path: str, t: np.ndarray, v: np.ndarray) -> None:
        send_scalars(self.rec, path, t, v)

    def chunk(self, c: Chunk) -> None:
        step = max(1, int(c.rate_hz / VIEW_RATE_HZ))
        t = c.t_s[::step]
        for i, name in enumerate(c.names):
            self._send(f"/daq/{name}", t, c.values[i, : c.n : step])

    def twin(self, name: str, t: np.ndarray, pred: np.ndarray, res: np.ndarray) -> None:
        step = max(1, int(len(t) / max(1, (t[-1] - t[0]) * VIEW_RATE_HZ + 1)))
        self._send(f"/twin/{name}", t[::step], pred[::step])
        self._send(f"/residual/{name}", t[::step], res[::step])

    def event(self, t_s: float, text: str) -> None:
        send_events(self.rec, [t_s], [text])

    def close(self) -> None:
        """Flush for at most FLUSH_TIMEOUT_S (rerun then gives up a dead connection
        within its own 5 s): a viewer that is gone costs the run seconds, never its exit."""
        try:
            try:
                self.rec.flush(timeout_sec=self.FLUSH_TIMEOUT_S)
            except RuntimeError as e:     # "Flush timed out": the viewer is not reading
                self.flush_error = str(e)
            self.rec.disconnect()
        finally:
            if self.proc is not None and self.mode == "serve":
                stop_serving(self.proc)


def viewer_link(web_port: int, grpc_url: str) -> str:
    """The web viewer's address with the data source in it: the bare address opens
    Rerun's welcome page, not the stream."""
    from urllib.parse import quote

    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"


def spawn_viewer(grpc_port: int) -> subprocess.Popen:
    """The native viewer, listening on 127.0.0.1 only, detached: it outlives the run."""
    from recordings.rerun_export import rerun_cli

    return subprocess.Popen([rerun_cli(), "--bind", "127.0.0.1", "--port", str(grpc_port)],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def serve_empty(web_port: int, grpc_port: int):
    """A viewer server with no file, waiting for the live stream (127.0.0.1 only)."""
    from recordings.rerun_export import rerun_cli

    return subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port",
                             str(grpc_port), "--web-viewer-port", str(web_port)],
                            start_new_session=True)


__all__ = ["LiveView", "LiveViewError"]

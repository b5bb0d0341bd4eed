"""``--live``: measured, twin and residual signals streamed to a Rerun viewer with the
replay's blueprint. Modes: ``serve`` (a web viewer bound to 127.0.0.1 only, started as
a child process), ``spawn`` (a native viewer), or a ``rerun+http://...`` URL to connect
to. Samples are decimated to at most 1 kS/s per signal for the viewer; the recording
keeps them all."""

from __future__ import annotations

import socket
import time

import numpy as np
import rerun as rr

from drivers.daq import Chunk
from recordings.rerun_export import blueprint, send_events, send_scalars, stop_serving

VIEW_RATE_HZ = 1000.0


def _wait_port(port: int, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun viewer did not come up on 127.0.0.1:{port}")


class LiveView:
    def __init__(self, mode: str = "serve", web_port: int = 9090, grpc_port: int = 9876):
        self.mode = mode
        self.proc = None
        self.rec = rr.RecordingStream("prvbench-live")
        if mode == "serve":
            self.proc = serve_empty(web_port, grpc_port)
            _wait_port(grpc_port)
            self.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self.rec.connect_grpc(self.url)
            self.link = viewer_link(web_port, self.url)
        elif mode == "spawn":
            self.rec.spawn()
            self.url = "spawned viewer"
            self.link = "a native Rerun viewer window"
        else:
            self.url = mode
            self.rec.connect_grpc(mode)
            self.link = mode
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
        try:
            self.rec.flush()
            self.rec.disconnect()
        finally:
            if self.proc is not None:
                stop_serving(self.proc)


def viewer_link(web_port: int, grpc_url: str) -> str:
    """The web viewer's address with the data source in it: the bare address opens
    Rerun's welcome page, not the stream."""
    from urllib.parse import quote

    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"


def serve_empty(web_port: int, grpc_port: int):
    """A viewer server with no file, waiting for the live stream (127.0.0.1 only)."""
    import subprocess

    from recordings.rerun_export import rerun_cli

    return subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port",
                             str(grpc_port), "--web-viewer-port", str(web_port)],
                            start_new_session=True)


__all__ = ["LiveView"]

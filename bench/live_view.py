"""``--live``: measured, twin and residual signals streamed to a Rerun viewer with the
replay's views. Modes: ``serve`` (a web viewer bound to 127.0.0.1 only, started as a
child process), ``spawn`` (a native viewer), or a ``rerun+http://...`` URL to connect
to. Samples are copied into shared-memory rings that a sender process reads
(``live_sender``, ``live_ring``), where they are cut to a min/max envelope of 500 points/s
per signal for the viewer (the recording keeps them all): the loop never waits for the
viewer and runs no numpy for it."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import numpy as np

from bench.live_sender import LiveSender, below_the_loop
from drivers.daq import Chunk
from prvbench.errors import PrvbenchError
from recordings import rerun_style as style
from recordings.rerun_export import event_level, stop_serving, viewer_link

CASE_GAP_S = 0.5          # run time between one case's last sample and the next's first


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
        self.offset_s = 0.0       # run time of this case's t = 0 (each case's DAQ starts at 0)
        self.t_end_s = 0.0        # run time of the last sample handed over
        self._twin_paths: dict[tuple[str, ...], tuple[str, ...]] = {}
        if mode == "serve":
            self.proc = serve_empty(web_port, grpc_port)
            _wait_port(grpc_port, self.proc)
            self.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self.link = viewer_link(web_port, grpc_port)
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
        self.sender = LiveSender(self.url, style.LIVE_APP,
                                 flush_timeout_s=self.FLUSH_TIMEOUT_S)
        try:
            self.sender.start()
        except RuntimeError as e:
            if self.proc is not None and mode == "serve":
                stop_serving(self.proc)
            raise LiveViewError(str(e)) from None

    # -- from the loop (and the twin's thread): hand over, never wait ----------------
    def new_case(self) -> None:
        """A case opens its DAQ, which counts from 0: its run time starts CASE_GAP_S
        after the last sample shown."""
        if self.t_end_s > 0.0:
            self.offset_s = self.t_end_s + CASE_GAP_S
            self.sender.gap(self.t_end_s + CASE_GAP_S / 2)   # no line across the gap

    def begin(self, case_id: str, repetition: int, name: str = "") -> None:
        """A repetition starts (its knock is not known yet)."""
        self.sender.knock(None)
        self.sender.event(max(self.t_end_s, self.offset_s),
                          f"recording: {name or f'{case_id} r{repetition}'}")

    def knock(self, t_s: float) -> None:
        self.sender.knock(t_s + self.offset_s)

    def chunk(self, c: Chunk) -> None:
        """The chunk as it is, copied into the sender's ring: the envelope for the viewer
        is cut in the sender's process, so the loop runs no numpy for the view."""
        if not c.n:
            return
        self.sender.block("/daq/", tuple(c.names), c.first_index, c.rate_hz,
                          c.values[:, : c.n], self.offset_s)
        self.t_end_s = (c.first_index + c.n - 1) / c.rate_hz + self.offset_s

    def can(self, c: Chunk, names: tuple[str, ...], latest: dict[str, tuple[float, float]]
            ) -> None:
        """The CAN gateway's redundant readings of ``names`` (DAQ signals it also sends)
        as the interlocks compare them with this chunk: each one's latest value, one
        sample at the chunk's last sample (NaN before its first frame)."""
        if not c.n or not names:
            return
        values = np.array([[latest.get(n, (math.nan, 0.0))[0]] for n in names])
        self.sender.block("/can/", names, c.first_index + c.n - 1, c.rate_hz, values,
                          self.offset_s)

    def twin(self, names: tuple[str, ...], first_index: int, rate_hz: float,
             pred: np.ndarray, res: np.ndarray) -> None:
        """A chunk's twin predictions and residuals (a row per signal, from twin sample
        ``first_index`` at ``rate_hz``): one hand-over."""
        if pred.shape[1] < 2:
            return
        paths = self._twin_paths.get(names)
        if paths is None:
            paths = self._twin_paths[names] = (tuple(f"twin/{n}" for n in names)
                                               + tuple(f"residual/{n}" for n in names))
        self.sender.block("/", paths, first_index, rate_hz, np.vstack((pred, res)),
                          self.offset_s)

    def event(self, t_s: float, text: str, kind: str = "") -> None:
        self.sender.event(t_s + self.offset_s, text, event_level(kind))

    @property
    def stats(self) -> dict:
        return self.sender.stats

    def close(self) -> None:
        """Flush for at most FLUSH_TIMEOUT_S (rerun then gives up a dead connection
        within its own 5 s): a viewer that is gone costs the run seconds, never its exit."""
        try:
            self.flush_error = self.sender.stop().get("flush_error", "")
        finally:
            if self.proc is not None and self.mode == "serve":
                stop_serving(self.proc)


def spawn_viewer(grpc_port: int) -> subprocess.Popen:
    """The native viewer, listening on 127.0.0.1 only, detached: it outlives the run.
    It runs at idle priority like the sender, taking only the time the loop leaves
    (tests/benchmarks/loop.py --live --viewer-priority measures both priorities); once
    the run is over the cores are its own again."""
    from recordings.rerun_export import rerun_cli

    return subprocess.Popen([rerun_cli(), "--bind", "127.0.0.1", "--port", str(grpc_port)],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=below_the_loop)


def serve_empty(web_port: int, grpc_port: int):
    """A viewer server with no file, waiting for the live stream (127.0.0.1 only)."""
    from recordings.rerun_export import rerun_cli

    return subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port",
                             str(grpc_port), "--web-viewer-port", str(web_port)],
                            start_new_session=True, preexec_fn=below_the_loop)


__all__ = ["LiveView", "LiveViewError"]

"""The live view's sender thread: the loop hands it one batch per chunk and never waits.

The sender coalesces each entity's batches and sends them ~10 times per second (a viewer
does not redraw faster, and 100 tiny sends per second per signal was what made the viewer
fall a minute behind). If sending falls behind, the oldest pending samples are dropped
first and counted; the loop's own samples (the recording) are never touched.

Time: ``time`` is run time, continuing across cases (each case's DAQ counts from 0);
``t_knock`` is time from the repetition's detected knock, sent from the knock on, and the
pre-trigger history on the knock's arrival, so the capture window is whole."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from recordings import rerun_style as style

SEND_HZ = 10.0
MAX_PENDING_S = 2.0     # run time per entity held while sending lags; older is dropped
HISTORY_S = 0.2         # kept per entity for the pre-trigger part of t_knock


@dataclass
class SenderStats:
    sends: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0
    events_sent: int = 0
    max_queue_latency_s: float = 0.0   # batch handed by the loop -> sent
    max_send_s: float = 0.0
    send_errors: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "send_errors"} | {
            "send_errors": self.send_errors[:5]}


class LiveSender(threading.Thread):
    def __init__(self, rec: rr.RecordingStream, send_hz: float = SEND_HZ,
                 max_pending_s: float = MAX_PENDING_S):
        super().__init__(name="prvbench-live-sender", daemon=True)
        self.rec, self.period = rec, 1.0 / send_hz
        self.max_pending_s = max_pending_s
        self.stats = SenderStats()
        self._lock = threading.Lock()
        self._pending: dict[str, deque] = {}     # path -> (t_run, values, handed_wall)
        self._history: dict[str, deque] = {}
        self._events: list[tuple[float, str, str]] = []
        self._styled: set[str] = set()
        self._t_knock: float | None = None      # run time of the knock
        self._knock_news = False
        self._halt = threading.Event()

    # -- called by the loop / the twin thread: append, never wait --------------------
    def samples(self, path: str, t_run: np.ndarray, values: np.ndarray) -> None:
        if not len(t_run):
            return
        item = (np.asarray(t_run, np.float64), np.asarray(values, np.float64),
                time.monotonic())
        with self._lock:
            q = self._pending.setdefault(path, deque())
            q.append(item)
            while len(q) > 1 and q[-1][0][-1] - q[0][0][0] > self.max_pending_s:
                self.stats.samples_dropped += len(q.popleft()[0])

    def event(self, t_run: float, text: str, level: str = "INFO") -> None:
        with self._lock:
            self._events.append((t_run, text, level))

    def knock(self, t_run: float | None) -> None:
        """The repetition's detected knock (run time), or None when a new one starts."""
        with self._lock:
            self._t_knock, self._knock_news = t_run, t_run is not None

    # -- the thread ------------------------------------------------------------------
    def run(self) -> None:
        while not self._halt.wait(self.period):
            self.send_pending()
        self.send_pending()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._halt.set()
        self.join(timeout_s)

    def send_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
            events, self._events = self._events, []
            t_knock, news = self._t_knock, self._knock_news
            self._knock_news = False
        t0 = time.monotonic()
        try:
            if news and t_knock is not None:     # the pre-trigger part of the window
                for path, hist in self._history.items():
                    if hist:
                        t = np.concatenate([h[0] for h in hist])
                        v = np.concatenate([h[1] for h in hist])
                        keep = t >= t_knock + style.CAPTURE_S[0]
                        if keep.any():
                            self.rec.send_columns(path, indexes=[rr.TimeColumn(
                                style.KNOCK_TIMELINE, duration=t[keep] - t_knock)],
                                columns=rr.Scalars.columns(scalars=v[keep]))
            for path, q in pending.items():
                t = np.concatenate([b[0] for b in q])
                v = np.concatenate([b[1] for b in q])
                self.stats.max_queue_latency_s = max(self.stats.max_queue_latency_s,
                                                     t0 - q[0][2])
                idx = [rr.TimeColumn(style.TIMELINE, duration=t)]
                if t_knock is not None:
                    idx.append(rr.TimeColumn(style.KNOCK_TIMELINE, duration=t - t_knock))
                self.rec.send_columns(path, indexes=idx,
                                      columns=rr.Scalars.columns(scalars=v))
                self.stats.samples_sent += len(t)
                self._remember(path, t, v)
                if path not in self._styled:
                    src, name = path.strip("/").split("/", 1)
                    self.rec.log(path, style.series_style(name, src), static=True)
                    self._styled.add(path)
            if events:
                t = np.array([e[0] for e in events])
                idx = [rr.TimeColumn(style.TIMELINE, duration=t)]
                if t_knock is not None:
                    idx.append(rr.TimeColumn(style.KNOCK_TIMELINE, duration=t - t_knock))
                self.rec.send_columns("/events", indexes=idx, columns=rr.TextLog.columns(
                    text=[e[1] for e in events], level=[e[2] for e in events]))
                self.rec.send_columns("/markers/events", indexes=idx,
                                      columns=rr.Scalars.columns(scalars=np.zeros(len(t))))
                if "/markers/events" not in self._styled:
                    self.rec.log("/markers/events", style.event_style(), static=True)
                    self._styled.add("/markers/events")
                self.stats.events_sent += len(events)
            self.stats.sends += 1
        except Exception as e:   # a viewer problem never reaches the loop
            self.stats.send_errors.append(f"{type(e).__name__}: {e}")
        self.stats.max_send_s = max(self.stats.max_send_s, time.monotonic() - t0)

    def _remember(self, path: str, t: np.ndarray, v: np.ndarray) -> None:
        h = self._history.setdefault(path, deque())
        h.append((t, v))
        while len(h) > 1 and t[-1] - h[0][0][-1] > HISTORY_S:
            h.popleft()


__all__ = ["LiveSender", "SenderStats"]

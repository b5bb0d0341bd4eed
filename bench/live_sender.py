"""The live view's sender, in its own process: the loop hands it one batch per chunk and
never waits, and Rerun's encoding never competes with the loop for the GIL (in a thread
it raised the loop's p99 load by ~0.12 of a chunk at 8 x 100 kS/s).

The parent (:class:`LiveSender`) puts each batch on a bounded queue; when the queue is
full the oldest batch is dropped and counted. The child (:class:`SenderCore`, run by
:func:`sender_main`) coalesces each entity's batches and sends them ~10 times per second
(a viewer does not redraw faster; one send per 10 ms chunk per signal was what made the
viewer fall a minute behind), dropping the oldest pending samples first if sending
lags. The recordings are never touched.

Time: ``time`` is run time, continuing across cases (each case's DAQ counts from 0);
``t_knock`` is time from the repetition's detected knock, sent from the knock on, with
the pre-trigger history sent on the knock's arrival, so the capture window is whole."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

SEND_HZ = 10.0
MAX_PENDING_S = 2.0     # run time per entity held while sending lags; older is dropped
HISTORY_S = 0.2         # kept per entity for the pre-trigger part of t_knock
NICE = 10               # the sender's scheduling priority below the loop's
QUEUE_BATCHES = 20      # hand-overs of 1/SEND_HZ s each: ~2 s


def below_the_loop() -> None:
    """Run this process (and the threads it starts after) below the loop: Linux's
    SCHED_IDLE, which takes a core only when nothing else wants it (a niced process
    still takes ~10 % of a busy core's time), else nice. Lowering one's own priority
    needs no privileges."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return
    with contextlib.suppress(OSError):
        os.nice(NICE)


@dataclass
class SenderStats:
    sends: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0            # by the child, pending too long
    queue_dropped: int = 0              # samples of batches dropped by the parent
    events_sent: int = 0
    max_queue_latency_s: float = 0.0    # batch handed by the loop -> sent
    max_send_s: float = 0.0
    flush_error: str = ""
    send_errors: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "send_errors"}
        return d | {"send_errors": self.send_errors[:5]}


class SenderCore:
    """Coalesce and send (runs where the RecordingStream lives: the child process)."""

    def __init__(self, rec, max_pending_s: float = MAX_PENDING_S):
        self.rec, self.max_pending_s = rec, max_pending_s
        self.stats = SenderStats()
        self.pending: dict[str, deque] = {}     # path -> (t_run, values, handed_wall)
        self.history: dict[str, deque] = {}
        self.events: list[tuple[float, str, str]] = []
        self.styled: set[str] = set()
        self.t_knock: float | None = None       # run time of the knock
        self.knock_news = False
        self.gaps: list[float] = []             # run times where a case changes

    def samples(self, path: str, t_run: np.ndarray, values: np.ndarray,
                handed: float | None = None) -> None:
        if not len(t_run):
            return
        q = self.pending.setdefault(path, deque())
        q.append((np.asarray(t_run, np.float64), np.asarray(values, np.float64),
                  time.monotonic() if handed is None else handed))
        while len(q) > 1 and q[-1][0][-1] - q[0][0][0] > self.max_pending_s:
            self.stats.samples_dropped += len(q.popleft()[0])

    def block(self, prefix: str, names: tuple[str, ...], t_run: np.ndarray,
              values: np.ndarray, handed: float) -> None:
        for i, name in enumerate(names):
            self.samples(f"{prefix}{name}", t_run, values[i], handed)

    def event(self, t_run: float, text: str, level: str = "INFO") -> None:
        self.events.append((t_run, text, level))

    def knock(self, t_run: float | None) -> None:
        """The repetition's detected knock (run time), or None when a new one starts."""
        self.t_knock, self.knock_news = t_run, t_run is not None

    def gap(self, t_run: float) -> None:
        """A case ends and the next starts later: no line is drawn across ``t_run``."""
        self.gaps.append(t_run)

    def send_pending(self) -> None:
        """What arrived since the last send, one columnar send per entity, with the
        replay's own senders (``recordings.rerun_export``): same timelines, same looks."""
        import rerun as rr

        from recordings import rerun_style as style
        from recordings.rerun_export import send_events, send_knock_relative, send_scalars

        pending, self.pending = self.pending, {}
        events, self.events = self.events, []
        gaps, self.gaps = self.gaps, []
        t_knock, news = self.t_knock, self.knock_news
        self.knock_news = False
        t0 = time.monotonic()
        try:
            if news and t_knock is not None:     # the pre-trigger part of the window
                for path, hist in self.history.items():
                    t = np.concatenate([h[0] for h in hist])
                    v = np.concatenate([h[1] for h in hist])
                    keep = t >= t_knock + style.CAPTURE_S[0]
                    if keep.any():
                        send_knock_relative(self.rec, path, t[keep] - t_knock, v[keep])
            for path, q in pending.items():
                t = np.concatenate([b[0] for b in q])
                v = np.concatenate([b[1] for b in q])
                self.stats.max_queue_latency_s = max(self.stats.max_queue_latency_s,
                                                     t0 - q[0][2])
                send_scalars(self.rec, path, t, v, t_knock)
                self.stats.samples_sent += len(t)
                self._remember(path, t, v)
                if path not in self.styled:
                    src, name = path.strip("/").split("/", 1)
                    self.rec.log(path, style.series_style(name, src), static=True)
                    self.styled.add(path)
            for t_gap in gaps:    # the viewer breaks a series' line at a Clear
                self.rec.set_time(style.TIMELINE, duration=t_gap)
                for root in style.SAMPLE_ROOTS:
                    self.rec.log(root, rr.Clear(recursive=True))
                self.rec.reset_time()
            if events:
                send_events(self.rec, [e[0] for e in events], [e[1] for e in events],
                            [e[2] for e in events], t_knock)
                if "/markers/events" not in self.styled:
                    self.rec.log("/markers/events", style.event_style(), static=True)
                    self.styled.add("/markers/events")
                self.stats.events_sent += len(events)
            self.stats.sends += 1
        except Exception as e:   # a viewer problem never reaches the loop
            self.stats.send_errors.append(f"{type(e).__name__}: {e}")
        self.stats.max_send_s = max(self.stats.max_send_s, time.monotonic() - t0)

    def _remember(self, path: str, t: np.ndarray, v: np.ndarray) -> None:
        h = self.history.setdefault(path, deque())
        h.append((t, v))
        while len(h) > 1 and t[-1] - h[0][0][-1] > HISTORY_S:
            h.popleft()


def sender_main(url: str, app: str, q, out, send_hz: float, max_pending_s: float,
                flush_timeout_s: float) -> None:
    """The child: connect, then coalesce what arrives and send every 1/send_hz s until
    the parent sends None; report the stats on ``out``."""
    import signal

    import rerun as rr

    from recordings import rerun_style as style

    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the parent stops us, in order
    below_the_loop()        # on a busy machine the loop's process gets the cores first
    rec = rr.RecordingStream(app)
    rec.connect_grpc(url)
    rec.send_recording_name("prvbench live run")
    rec.send_blueprint(style.live_blueprint(), make_active=True, make_default=True)
    core = SenderCore(rec, max_pending_s)
    out.put("ready")
    period = 1.0 / send_hz
    next_send = time.monotonic() + period
    running = True
    while running:
        try:
            msg = q.get(timeout=max(0.0, next_send - time.monotonic()))
            if msg is None:
                running = False
            else:
                for m in msg[1]:
                    getattr(core, m[0])(*m[1:])
        except queue.Empty:
            pass
        if time.monotonic() >= next_send or not running:
            core.send_pending()
            next_send = time.monotonic() + period
    try:
        rec.flush(timeout_sec=flush_timeout_s)
    except RuntimeError as e:       # "Flush timed out": the viewer is not reading
        core.stats.flush_error = str(e)
    out.put(core.stats.as_dict())   # first: the parent may end us during disconnect
    rec.disconnect()


def _samples_in(msg: tuple) -> int:
    if msg[0] == "samples":
        return len(msg[2])
    if msg[0] == "block":
        return len(msg[3]) * len(msg[2])
    return 0


class LiveSender:
    """The loop's side: hand over and return (a put on a bounded queue; when it is full
    the oldest batch is dropped and its samples counted)."""

    def __init__(self, url: str, app: str, send_hz: float = SEND_HZ,
                 max_pending_s: float = MAX_PENDING_S, flush_timeout_s: float = 2.0,
                 max_batches: int = QUEUE_BATCHES):
        ctx = mp.get_context("spawn")    # no fork of a threaded process
        self.q = ctx.Queue(max_batches)
        self.period = 1.0 / send_hz
        self._buf: deque = deque()     # append/popleft: atomic, no lock for the loop
        self._halt = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, daemon=True,
                                         name="prvbench-live-handover")
        self._out = ctx.Queue()
        self.queue_dropped = 0
        self.proc = ctx.Process(target=sender_main, name="prvbench-live-sender",
                                args=(url, app, self.q, self._out, send_hz, max_pending_s,
                                      flush_timeout_s), daemon=True)
        self.flush_timeout_s = flush_timeout_s
        self.final: dict | None = None

    def start(self, timeout_s: float = 60.0) -> None:
        """Start the child and wait until it is connected: its imports (~1 s of CPU)
        happen before the run, not during the first case."""
        self.proc.start()
        try:
            msg = self._out.get(timeout=timeout_s)
        except queue.Empty:
            msg = None
        if msg != "ready":
            self.proc.terminate()
            raise RuntimeError(f"the live view's sender did not start within {timeout_s:g} s")
        self._flusher.start()

    def _put(self, msg: tuple) -> None:
        """The loop's whole cost: a deque append."""
        self._buf.append(msg)

    def _flush_loop(self) -> None:
        """Every 1/send_hz s, everything handed over goes to the child as one message:
        the queue's feeder thread wakes ~10 times per second, not 500."""
        while not self._halt.wait(self.period):
            self._flush()
        self._flush()

    def _flush(self) -> None:
        batch = []
        while self._buf:
            batch.append(self._buf.popleft())
        if batch:
            self._enqueue(("batch", batch))

    def _enqueue(self, msg) -> None:
        while True:
            try:
                self.q.put_nowait(msg)
                return
            except queue.Full:
                try:
                    old = self.q.get_nowait()       # drop the oldest batch
                    if old:
                        self.queue_dropped += sum(_samples_in(m) for m in old[1])
                except queue.Empty:
                    pass

    def samples(self, path: str, t_run: np.ndarray, values: np.ndarray) -> None:
        self._put(("samples", path, t_run, values, time.monotonic()))

    def block(self, prefix: str, names: tuple[str, ...], t_run: np.ndarray,
              values: np.ndarray) -> None:
        """Several signals on one time base (a chunk): one hand-over."""
        self._put(("block", prefix, tuple(names), t_run, values, time.monotonic()))

    def event(self, t_run: float, text: str, level: str = "INFO") -> None:
        self._put(("event", t_run, text, level))

    def knock(self, t_run: float | None) -> None:
        self._put(("knock", t_run))

    def gap(self, t_run: float) -> None:
        self._put(("gap", t_run))

    def stop(self) -> dict:
        """Send what is pending, flush (bounded), end the child; its stats."""
        if self.final is not None:
            return self.final
        self._halt.set()
        if self._flusher.is_alive():
            self._flusher.join(5.0)
        else:
            self._flush()
        self._enqueue(None)
        try:
            self.final = self._out.get(timeout=self.flush_timeout_s + 10.0)
        except queue.Empty:
            self.final = SenderStats(flush_error="the live sender did not report").as_dict()
        self.proc.join(1.0 if self.final.get("flush_error") else 5.0)
        if self.proc.is_alive():      # rerun waits 5 s more for a viewer that is gone
            self.proc.terminate()
            self.proc.join(5.0)
        self.final["queue_dropped"] = self.queue_dropped
        return self.final

    @property
    def stats(self) -> dict:
        if self.final is not None:
            return self.final
        return SenderStats(queue_dropped=self.queue_dropped).as_dict()


__all__ = ["LiveSender", "SenderCore", "SenderStats"]

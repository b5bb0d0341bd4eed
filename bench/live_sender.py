"""The live view's sender, in its own process: the loop hands it one block per chunk and
never waits, and Rerun's encoding never competes with the loop for the GIL (in a thread
it raised the loop's p99 load by ~0.12 of a chunk at 8 x 100 kS/s).

The parent (:class:`LiveSender`) copies each block as it is into a shared-memory ring
(``live_ring``): no thread, pickle, pipe or view code in the loop's process. A hand-over
thread and a queue's feeder thread there had raised the loop's p99 load by ~0.15 of a
chunk on a busy machine, and cutting the viewer's envelope in the loop (31 us alone)
took 0.27 ms of its step at the median and 2 ms in its slowest 1 % of chunks: each
numpy call on a chunk lets the GIL go to another thread. When the sender lags, the
oldest slots are overwritten and counted. The child (:class:`SenderCore`, run by
:func:`sender_main`) cuts each block to a min/max envelope for the viewer
(:func:`view_envelope`), coalesces each entity's blocks and sends them ~10 times per
second (a viewer does not redraw faster; one send per 10 ms
chunk per signal was what made the viewer fall a minute behind), dropping the oldest
pending samples first if sending lags. The recordings are never touched.

Time: ``time`` is run time, continuing across cases (each case's DAQ counts from 0);
``t_knock`` is time from the repetition's detected knock, sent from the knock on, with
the pre-trigger history sent on the knock's arrival, so the capture window is whole."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from bench.live_ring import SLOTS, Block, RingReader, RingWriter

VIEW_POINTS_PER_S = 500.0  # per signal to the viewer (a 60 bar spike keeps its height)
SEND_HZ = 10.0
RING_S = 2.5           # run time of blocks a hand-over ring holds before it overwrites
MAX_PENDING_S = 2.0     # run time per entity held while sending lags; older is dropped
HISTORY_S = 0.2         # kept per entity for the pre-trigger part of t_knock
NICE = 10               # the sender's scheduling priority below the loop's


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
    queue_dropped: int = 0              # samples overwritten in the rings before sending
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
                for root in (*style.SAMPLE_ROOTS, style.CAN_ROOT):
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


def view_envelope(t: np.ndarray, values: np.ndarray, rate_hz: float,
                  points_per_s: float = VIEW_POINTS_PER_S) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``values`` on one time base cut to ~points_per_s: per bin its minimum and
    maximum (falling bins maximum first), at the bin's start and middle, so a spike
    keeps its height (a plain stride would cut a 60 bar peak)."""
    n = values.shape[1]
    bins = int(n * points_per_s / (2 * rate_hz))
    if bins < 1 or 2 * bins >= n:
        return t[:n], values
    edges = np.linspace(0, n, bins + 1).astype(np.intp)
    lo = np.minimum.reduceat(values, edges[:-1], axis=1)
    hi = np.maximum.reduceat(values, edges[:-1], axis=1)
    falling = values[:, edges[:-1]] > values[:, edges[1:] - 1]
    out = np.empty((values.shape[0], 2 * bins), values.dtype)
    out[:, 0::2] = np.where(falling, hi, lo)
    out[:, 1::2] = np.where(falling, lo, hi)
    times = np.empty(2 * bins)
    times[0::2] = t[edges[:-1]]
    times[1::2] = t[(edges[:-1] + edges[1:]) // 2]
    return times, out


def _whole_blocks(parts: list[Block]) -> Iterator[Block]:
    """Join the slots one hand-over was split over (they share its hand-over time), so
    the envelope is cut over the block as handed, not over its pieces."""
    i = 0
    while i < len(parts):
        j = i + 1
        while j < len(parts) and parts[j].handed == parts[i].handed:
            j += 1
        if j == i + 1:
            yield parts[i]
        else:
            yield parts[i]._replace(t=np.concatenate([p.t for p in parts[i:j]]),
                                    values=np.hstack([p.values for p in parts[i:j]]))
        i = j


def sender_main(url: str, app: str, q, out, send_hz: float, max_pending_s: float,
                flush_timeout_s: float) -> None:
    """The child: connect, then read the rings and the control queue and send every
    1/send_hz s until the parent says "end"; report the stats on ``out``. A control
    message carries the rings' counts when it was sent: what the loop handed over before
    it is taken first, so a knock or a case gap applies to exactly the samples after it."""
    import signal

    import rerun as rr

    from recordings import rerun_style as style

    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the parent stops us, in order
    below_the_loop()        # on a busy machine the loop's process gets the cores first
    rec = rr.RecordingStream(app)
    try:
        rec.connect_grpc(url)
        rec.send_recording_name("prvbench live run")
        rec.send_blueprint(style.live_blueprint(), make_active=True, make_default=True)
    except Exception as e:      # said by the parent's start(), which is waiting for us
        out.put(("error", f"{type(e).__name__}: {e}"))
        return
    core = SenderCore(rec, max_pending_s)
    readers: dict[str, RingReader] = {}

    def take(marks: dict[str, int] | None) -> None:
        for key, r in readers.items():
            upto = None if marks is None else marks.get(key, 0)
            for b in _whole_blocks(r.take(upto)):
                t, v = view_envelope(b.t, b.values, b.rate_hz)  # for the viewer, not the loop
                core.block(r.spec.prefix, r.spec.names, t, v, b.handed)

    out.put("ready")
    period = 1.0 / send_hz
    next_send = time.monotonic() + period
    running = True
    try:
        while running:
            try:
                kind, marks, *args = q.get(timeout=max(0.0, next_send - time.monotonic()))
                if kind == "ring":
                    readers[args[0].key] = RingReader(args[0])
                else:
                    take(marks)
                    if kind == "end":
                        running = False
                    else:
                        getattr(core, kind)(*args)
            except queue.Empty:
                pass
            if time.monotonic() >= next_send or not running:
                take(None)
                core.send_pending()
                next_send = time.monotonic() + period
        try:
            rec.flush(timeout_sec=flush_timeout_s)
        except RuntimeError as e:       # "Flush timed out": the viewer is not reading
            core.stats.flush_error = str(e)
        core.stats.queue_dropped = sum(r.dropped for r in readers.values())
        out.put(core.stats.as_dict())   # first: the parent may end us during disconnect
    finally:
        for r in readers.values():
            r.close()
    rec.disconnect()


class LiveSender:
    """The loop's side: hand over and return. Samples go into a shared-memory ring per
    kind of block (``live_ring``: a copy, no thread, no pickle); the rare control
    messages (a knock, an event, a case gap) go on a queue, stamped with the rings'
    counts. A ring the sender has not read in time loses its oldest slots, counted."""

    CONTROL_MESSAGES = 10_000   # a few per repetition; full only if the sender is stuck

    def __init__(self, url: str, app: str, send_hz: float = SEND_HZ,
                 max_pending_s: float = MAX_PENDING_S, flush_timeout_s: float = 2.0,
                 slots: int | None = None):
        ctx = mp.get_context("spawn")    # no fork of a threaded process
        self.q = ctx.Queue(self.CONTROL_MESSAGES)
        self._out = ctx.Queue()
        self.slots = slots
        self.rings: dict[tuple[str, tuple[str, ...]], RingWriter] = {}
        self._unsent_rings: list = []    # announcements the full queue refused
        self.control_dropped = 0
        self.proc = ctx.Process(target=sender_main, name="prvbench-live-sender",
                                args=(url, app, self.q, self._out, send_hz, max_pending_s,
                                      flush_timeout_s), daemon=True)
        self.flush_timeout_s = flush_timeout_s
        self.final: dict | None = None
        self._closed = False

    def start(self, timeout_s: float = 60.0) -> None:
        """Start the child and wait until it is connected: its imports (~1 s of CPU)
        happen before the run, not during the first case."""
        self.proc.start()
        end = time.monotonic() + timeout_s
        msg = None
        while msg is None and time.monotonic() < end:
            try:
                msg = self._out.get(timeout=0.2)
            except queue.Empty:     # a sender that died at start is said at once
                if not self.proc.is_alive():
                    self.proc.join()
                    raise RuntimeError("the live view's sender exited at start (code "
                                       f"{self.proc.exitcode})") from None
        if msg == "ready":
            return
        self.proc.terminate()
        if isinstance(msg, tuple) and msg[0] == "error":
            raise RuntimeError(f"the live view cannot connect to the viewer: {msg[1]}")
        raise RuntimeError(f"the live view's sender did not start within {timeout_s:g} s")

    def _marks(self) -> dict[str, int]:
        return {w.key: w.written for w in list(self.rings.values())}

    def _control(self, msg: tuple) -> None:
        """A control message, never waiting: a full queue (a stuck sender) drops it and
        counts it, but a ring's announcement is kept and sent with the next one."""
        for m in [*self._unsent_rings, msg]:
            try:
                self.q.put_nowait(m)
                if m is not msg:
                    self._unsent_rings.remove(m)
            except queue.Full:
                if m[0] == "ring" and m not in self._unsent_rings:
                    self._unsent_rings.append(m)
                elif m[0] != "ring":
                    self.control_dropped += 1

    def block(self, prefix: str, names: tuple[str, ...], first_index: int, rate_hz: float,
              values: np.ndarray, t_offset: float = 0.0) -> None:
        """Several signals on one sample clock (a chunk: rows x n from sample
        ``first_index``; run time (first_index + k) / rate_hz + t_offset): one copy into
        their ring. Each ring has one writing thread (the loop's chunks, or the twin's
        batches); a ring holds ~RING_S of blocks like its first."""
        if self._closed:         # a late twin batch after stop: its ring is gone
            return
        w = self.rings.get((prefix, names))
        if w is None:
            n = values.shape[1]
            slots = self.slots or int(np.clip(RING_S * rate_hz / max(n, 1), 16, SLOTS))
            w = RingWriter(prefix, names, cols=max(n, 64), slots=slots)
            self.rings[(prefix, names)] = w
            self._control(("ring", None, w.spec))
        w.put(values, time.monotonic(), first_index, rate_hz, t_offset)

    def event(self, t_run: float, text: str, level: str = "INFO") -> None:
        self._control(("event", self._marks(), t_run, text, level))

    def knock(self, t_run: float | None) -> None:
        self._control(("knock", self._marks(), t_run))

    def gap(self, t_run: float) -> None:
        self._control(("gap", self._marks(), t_run))

    def stop(self) -> dict:
        """Send what is pending, flush (bounded), end the child; its stats."""
        if self.final is not None:
            return self.final
        self._closed = True
        self._control(("end", self._marks()))
        try:
            self.final = self._out.get(timeout=self.flush_timeout_s + 10.0)
        except queue.Empty:
            self.final = SenderStats(flush_error="the live sender did not report").as_dict()
        self.proc.join(1.0 if self.final.get("flush_error") else 5.0)
        if self.proc.is_alive():      # rerun waits 5 s more for a viewer that is gone
            self.proc.terminate()
            self.proc.join(5.0)
        for w in list(self.rings.values()):
            w.close()
        self.final["control_dropped"] = self.control_dropped
        return self.final

    @property
    def stats(self) -> dict:
        if self.final is not None:
            return self.final
        return SenderStats().as_dict() | {"control_dropped": self.control_dropped}


__all__ = ["LiveSender", "SenderCore", "SenderStats"]

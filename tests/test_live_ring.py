"""The live view's hand-over: shared-memory rings the loop writes without waiting and the
sender process reads, oldest slots overwritten and counted when it lags; the control
messages that travel beside them."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import time
from pathlib import Path

import numpy as np

from bench.live_ring import RingReader, RingWriter
from bench.live_sender import LiveSender, _whole_blocks
from recordings import rerun_style as style

DEAD_URL = "rerun+http://127.0.0.1:9/proxy"     # never connected: the child is not started


def _block(k: int, n: int = 4) -> tuple[np.ndarray, int, float]:
    """Block k: both rows = k (a torn read would mix two k), samples k*n .. k*n+n-1 at
    1 Hz (times k*n .. k*n+n-1 s)."""
    return np.full((2, n), float(k)), k * n, 1.0


def test_a_lagging_reader_loses_the_oldest_slots_and_counts_their_samples():
    w = RingWriter("/daq/", ("a", "b"), cols=4, slots=8)
    r = RingReader(w.spec)
    try:
        for k in range(5):
            v, first, rate = _block(k)
            w.put(v, float(k), first, rate)
        got = r.take()
        assert [b[1][0, 0] for b in got] == [0, 1, 2, 3, 4] and r.dropped == 0
        for k in range(5, 25):          # 20 more than the reader takes: 8 slots
            v, first, rate = _block(k)
            w.put(v, float(k), first, rate)
        got = r.take()
        # the newest 7 (the 8th slot is the one the writer would reuse next)
        assert [b[1][0, 0] for b in got] == list(range(18, 25))
        assert [b[2] for b in got] == list(range(18, 25))
        assert r.dropped == 13 * 4 and r.got + r.dropped == w.samples == 100
        assert r.take() == []
    finally:
        r.close()
        w.close()


def test_a_block_wider_than_a_slot_is_split_and_read_back_whole():
    w = RingWriter("/", ("twin/p2v_bar", "residual/p2v_bar"), cols=4, slots=8)
    r = RingReader(w.spec)
    try:
        t = np.arange(10) / 1e3 + 5.0
        v = np.vstack((t * 2, -t))
        w.put(v, 1.0, 0, 1e3, t_offset=5.0)
        got = r.take()
        assert [len(b[0]) for b in got] == [4, 4, 2]
        np.testing.assert_allclose(np.concatenate([b[0] for b in got]), t, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.hstack([b[1] for b in got]), v)
        # the sender joins the pieces before cutting its envelope (one block as handed)
        assert len(list(_whole_blocks(got))) == 1
        w.put(v, 2.0, 10, 1e3, t_offset=5.0)
        (whole,) = list(_whole_blocks(r.take()))
        np.testing.assert_array_equal(whole[1], v)
        assert whole[2] == 2.0 and len(whole[0]) == 10
    finally:
        r.close()
        w.close()


def _write_fast(spec_q, done_q, end_q, blocks: int) -> None:
    w = RingWriter("/daq/", ("a", "b"), cols=4, slots=16)
    spec_q.put(w.spec)
    end_q.get()                         # the reader has attached
    for k in range(blocks):
        v, first, rate = _block(k)
        w.put(v, 0.0, first, rate)
    done_q.put((w.written, w.samples))
    end_q.get()                         # keep the segment until the reader is done
    w.close()


def test_a_reader_beside_a_writer_process_never_returns_a_torn_block():
    """A writer in another process laps a 16-slot ring while the reader copies: every
    block read is whole (both rows and the times of one block), in order, and what was
    read plus what was counted lost is everything written."""
    ctx = mp.get_context("spawn")
    spec_q, done_q, end_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
    p = ctx.Process(target=_write_fast, args=(spec_q, done_q, end_q, 200_000))
    p.start()
    try:
        r = RingReader(spec_q.get(timeout=60))
        end_q.put("attached")
        seen: list[float] = []
        result = None
        deadline = time.monotonic() + 120
        while result is None:
            assert time.monotonic() < deadline and p.is_alive(), "the writer did not finish"
            with contextlib.suppress(queue.Empty):
                result = done_q.get_nowait()
            for b in r.take():
                t, v = b.t, b.values
                k = v[0, 0]
                assert np.all(v == k) and np.array_equal(t, np.arange(k * 4, k * 4 + 4))
                seen.append(k)
        for b in r.take():                  # what is left after the writer stopped
            seen.append(b.values[0, 0])
        written, samples = result
        assert seen == sorted(seen) and len(set(seen)) == len(seen)
        assert seen[-1] == written - 1                  # the newest block always arrives
        assert r.got == 4 * len(seen) and r.got + r.dropped == samples
        assert len(seen) > 16                           # it did read while the writer ran
        r.close()
        end_q.put("done")
    finally:
        p.join(30)
        if p.is_alive():
            p.terminate()


def test_the_loop_side_never_waits_for_a_sender_that_does_not_read():
    """Not started: nothing reads. Hand-overs go on (the ring overwrites its oldest
    slots); a full control queue drops events and counts them, but keeps a ring's
    announcement until there is room; closing removes the segments."""

    class Small(LiveSender):
        CONTROL_MESSAGES = 3

    s = Small(DEAD_URL, style.LIVE_APP, slots=8)
    for k in range(100):
        v, first, rate = _block(k)
        s.block("/daq/", ("p2v_bar", "p1_bar"), first, rate, v)
    (w,) = s.rings.values()
    assert w.written == 100 and w.samples == 400
    r = RingReader(w.spec)
    assert [b[1][0, 0] for b in r.take()] == list(range(93, 100)) and r.dropped == 93 * 4
    r.close()
    for k in range(3):
        s.event(float(k), f"event {k}")
    assert s.control_dropped == 1               # the ring's announcement + 2 events fit
    s.block("/", ("twin/p2v_bar",), 0, 1e3, np.zeros((1, 3)))     # a new ring: no room
    assert len(s._unsent_rings) == 1 and s.control_dropped == 1
    got = [s.q.get(timeout=5) for _ in range(3)]
    assert got[0][0] == "ring" and got[0][2].key == "/daq/p2v_bar|p1_bar"
    assert [m[3] for m in got[1:]] == ["event 0", "event 1"]
    assert got[1][1] == {"/daq/p2v_bar|p1_bar": 100}       # stamped with the rings' counts
    s.knock(0.5)                                # room again: the late announcement first
    late, knock = s.q.get(timeout=5), s.q.get(timeout=5)
    assert late[0] == "ring" and late[2].key == "/twin/p2v_bar" and not s._unsent_rings
    assert knock[0] == "knock" and knock[1]["/twin/p2v_bar"] == 1
    names = [w.shm.name.lstrip("/") for w in s.rings.values()]
    for w in s.rings.values():
        w.close()
    for q in (s.q, s._out):     # no feeder thread left behind for other tests
        q.close()
        q.join_thread()
    assert not any((Path("/dev/shm") / n).exists() for n in names)

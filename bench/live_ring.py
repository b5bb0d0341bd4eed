"""A ring of fixed slots in shared memory: how the loop hands the live view its samples
without a thread, a lock, a pickle or a pipe in the loop's process.

Each slot holds one hand-over (a block of rows on one sample clock: a chunk, or a twin
batch), with its first sample's index and the rate: the reader makes the times, so the
writer runs one numpy copy per hand-over and nothing else (a numpy operation on a
chunk-sized array lets the GIL go, and another thread may then hold it for a while). The
writer (one thread: the loop, or the twin's thread) copies into the next slot and then
advances the header's count; the reader (the sender process) copies what
is new and re-reads the count: a slot the writer may have reused meanwhile is discarded.
The writer never waits: when the reader lags, the oldest slots are overwritten, and the
reader counts their samples as dropped (each slot carries the writer's running total).

The count is stored after the slot's data, so on x86-64's ordered stores a reader that
sees a count sees the data before it (the loop runs on Linux x86-64 benches). A block
wider than a slot is split over several slots."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

SLOTS = 256         # at most (~2.5 s of 10 ms chunks before the oldest is overwritten)
_HEADER = 8         # bytes: the count of slots written (int64)
_META = 6           # per slot, float64: samples, running total after it, handed at,
                    # first sample's index, sample rate, time offset


class Block(NamedTuple):
    """One slot's hand-over as the reader gets it."""
    t: np.ndarray           # s: (first index + k) / rate + offset
    values: np.ndarray      # rows x n
    handed: float           # time.monotonic() when the writer put it
    rate_hz: float


@dataclass(frozen=True)
class RingSpec:
    """What the reader needs to attach (sent to the sender process once)."""
    key: str            # entity prefix + names: one ring per kind of hand-over
    prefix: str
    names: tuple[str, ...]
    shm_name: str
    cols: int
    slots: int

    @property
    def rows(self) -> int:
        return len(self.names)


def ring_key(prefix: str, names: tuple[str, ...]) -> str:
    return prefix + "|".join(names)


def _views(buf, rows: int, cols: int, slots: int):
    count = np.ndarray((1,), np.int64, buf, 0)
    meta = np.ndarray((slots, _META), np.float64, buf, _HEADER)
    v = np.ndarray((slots, rows, cols), np.float64, buf, _HEADER + meta.nbytes)
    return count, meta, v


def _size(rows: int, cols: int, slots: int) -> int:
    return _HEADER + 8 * slots * (_META + rows * cols)


class RingWriter:
    """The loop's side (one writing thread per ring)."""

    def __init__(self, prefix: str, names: tuple[str, ...], cols: int, slots: int = SLOTS):
        self.prefix, self.names = prefix, tuple(names)
        self.key = ring_key(prefix, self.names)
        self.cols, self.slots = max(1, int(cols)), int(slots)
        self.shm = shared_memory.SharedMemory(
            create=True, size=_size(len(self.names), self.cols, self.slots))
        self._count, self._meta, self._v = _views(self.shm.buf, len(self.names),
                                                  self.cols, self.slots)
        self._count[0] = 0
        self.written = 0            # slots written (the header's count, kept here too)
        self.samples = 0            # samples written in all

    @property
    def spec(self) -> RingSpec:
        return RingSpec(self.key, self.prefix, self.names,
                        self.shm.name, self.cols, self.slots)

    def put(self, values: np.ndarray, handed: float, first_index: int, rate_hz: float,
            t_offset: float = 0.0) -> None:
        """Copy ``values`` (rows x n, sample ``first_index`` on) into the next slot(s);
        never waits. The reader's times: (first_index + k) / rate_hz + t_offset."""
        n = values.shape[1]
        for a in range(0, n, self.cols):
            b = min(n, a + self.cols)
            s = self.written % self.slots
            self._v[s, :, : b - a] = values[:, a:b]
            self.samples += b - a
            self._meta[s] = (b - a, self.samples, handed, first_index + a, rate_hz, t_offset)
            self.written += 1
            self._count[0] = self.written          # last: the slot is whole

    def close(self) -> None:
        """Release and remove the segment (the reader has detached or is gone)."""
        self._count = self._meta = self._v = None
        self.shm.close()
        with contextlib.suppress(FileNotFoundError):
            self.shm.unlink()


class RingReader:
    """The sender's side: what is new since the last read, oldest first."""

    def __init__(self, spec: RingSpec):
        self.spec = spec
        self.shm = shared_memory.SharedMemory(name=spec.shm_name)
        self._count, self._meta, self._v = _views(self.shm.buf, spec.rows, spec.cols,
                                                  spec.slots)
        self.read = 0               # slots consumed (read or lost)
        self.got = 0                # samples read
        self.last_total = 0         # the writer's running total at the last slot read

    @property
    def dropped(self) -> int:
        """Samples written before the last slot read that were overwritten unread."""
        return self.last_total - self.got

    def take(self, upto: int | None = None) -> list[Block]:
        """Blocks written since the last take, oldest first, up to slot ``upto`` (a
        count the writer had reached; default: all there is)."""
        w = int(self._count[0])
        end = w if upto is None else min(upto, w)
        start = max(self.read, end - self.spec.slots + 1)  # slot `end - slots` may be in reuse
        got: list[tuple[int, int, Block]] = []
        for k in range(start, end):
            s = k % self.spec.slots
            n, total, handed, first_index, rate, offset = self._meta[s]
            n = int(n)
            got.append((k, int(total), Block((first_index + np.arange(n)) / rate + offset,
                                             self._v[s, :, :n].copy(), float(handed),
                                             float(rate))))
        now = int(self._count[0])               # a slot reused while we copied is lost
        got = [g for g in got if g[0] > now - self.spec.slots]
        self.read = max(self.read, end)
        if not got:
            return []
        self.got += sum(len(g[2].t) for g in got)
        self.last_total = got[-1][1]
        return [g[2] for g in got]

    def close(self) -> None:
        self._count = self._meta = self._v = None
        self.shm.close()


__all__ = ["SLOTS", "Block", "RingReader", "RingSpec", "RingWriter", "ring_key"]

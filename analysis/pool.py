"""Worker processes that start warm, used only when a batch pays for them.

Spawned workers repeat every import (numpy, matplotlib, the twin's numba kernels) per
worker, which made ``--workers 2`` slower than one process at every batch size measured.
Here a worker is a fork of this process, which has already imported what the task needs
(plain fork where the platform has it and this process runs no other thread, since forking
a threaded process can copy a held lock; otherwise a forkserver that preloads the heavy
modules once). :class:`WorkerPool` falls back to a plain loop for a batch too small to
win and keeps its workers for a job's next phase.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

PRELOAD = ["numpy", "scipy.optimize", "sim", "sim.solvers.fast", "analysis.features",
           "analysis.knock", "analysis.figures", "recordings"]
# a pool costs ~30-60 ms to fork and collect; below this many items per worker a plain
# loop is as fast (measured: 12 recordings analysed in ~0.25 s serially)
MIN_ITEMS_PER_WORKER = 4


def _warm() -> None:
    from sim.solvers.fast import warm_up

    warm_up()


def _context() -> multiprocessing.context.BaseContext:
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    if "forkserver" in methods:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")  # no fork on this platform


@contextlib.contextmanager
def warm_pool(workers: int, *, twin: bool = True) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` warm processes; ``twin`` compiles the twin's kernels in each
    (a no-op when they were compiled before the fork)."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=_context(),
                             initializer=_warm if twin else None) as ex:
        yield ex


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Everything already allocated kept out of the garbage collector's passes while the
    block runs. After a run in the same process (``prvbench run`` reports at its end)
    the heap holds millions of objects: every full collection walked them all, in this
    process and, writing their headers, in each forked worker (copying the pages it
    inherited). Measured on 120 recordings after an in-process run: 2.86 -> 2.39 s on
    one worker, 2.15 -> 1.33 s on two. Not nested; a no-op while already frozen."""
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def effective_workers(workers: int, n_items: int,
                      min_per_worker: int = MIN_ITEMS_PER_WORKER) -> int:
    """How many workers a batch of ``n_items`` is worth (1: run it in this process)."""
    workers = max(1, min(workers, os.cpu_count() or 1))
    return max(1, min(workers, n_items // max(1, min_per_worker)))


# tasks for forked workers: a forked child reads them from its copy of this process's
# memory, so only an index crosses the pipe (no pickling of the figures' traces)
_FORKED_TASKS: Sequence[tuple[Callable, tuple, dict]] = ()


def _run_forked(i: int) -> Any:
    fn, args, kwargs = _FORKED_TASKS[i]
    return fn(*args, **kwargs)


def run_tasks(tasks: Sequence[tuple[Callable, tuple, dict]], workers: int,
              min_per_worker: int = 1) -> list:
    """Run ``(fn, args, kwargs)`` tasks, in forked workers when it pays; results in order.

    Without plain fork (another platform, or threads running here) the tasks run in this
    process: pickling them to a forkserver would cost what the workers save."""
    global _FORKED_TASKS
    n = effective_workers(workers, len(tasks), min_per_worker)
    ctx = _context()
    if n <= 1 or ctx.get_start_method() != "fork":
        return [fn(*args, **kwargs) for fn, args, kwargs in tasks]
    _FORKED_TASKS = tasks
    if gc.get_freeze_count():   # inside frozen_heap: what was made since joins it
        gc.freeze()
    try:
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as ex:
            return list(ex.map(_run_forked, range(len(tasks))))
    finally:
        _FORKED_TASKS = ()


class WorkerPool:
    """One set of warm workers for the phases of a job (a report: its recordings, then
    its figures), opened when the first phase pays for it and kept for the next.

    A second pool for the figures cost a second fork of every worker (55-75 ms measured
    after a run), and the analysis's last chunk left one worker idle while the other
    finished. Tasks of a later phase are pickled to the open workers (the figures'
    traces of 120 recordings: ~9 MB, ~10 ms); without an open pool ``run`` behaves as
    :func:`run_tasks`."""

    def __init__(self, workers: int, *, fork_only: bool = False):
        self.workers = workers
        self.fork_only = fork_only
        self._ex: ProcessPoolExecutor | None = None
        self._closing: threading.Thread | None = None

    def __enter__(self) -> WorkerPool:
        return self

    def release(self) -> None:
        """No more tasks: the workers start exiting (tens of ms for forks of a large
        process) while this process goes on; the pool's end waits for them."""
        if self._ex is not None:
            # shutdown(wait=False) forgets the manager thread that a later wait would join
            self._closing = getattr(self._ex, "_executor_manager_thread", None)
            self._ex.shutdown(wait=False)
            self._ex = None

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=exc_type is not None)
            self._ex = None
        if self._closing is not None:   # a later fork must not meet the manager thread
            self._closing.join()
            self._closing = None

    def _executor(self, n: int) -> ProcessPoolExecutor | None:
        if self._ex is None and n > 1 and not (
                self.fork_only and _context().get_start_method() != "fork"):
            if gc.get_freeze_count():   # inside frozen_heap: what was made since joins it
                gc.freeze()
            self._ex = ProcessPoolExecutor(max_workers=n, mp_context=_context())
        return self._ex

    def map(self, fn: Callable, items: Sequence,
            min_per_worker: int = MIN_ITEMS_PER_WORKER) -> list:
        """``[fn(x) for x in items]``, in small chunks so no worker idles long at the end."""
        n = effective_workers(self.workers, len(items), min_per_worker)
        ex = self._executor(n) if n > 1 else None
        if ex is None:
            return [fn(x) for x in items]
        return list(ex.map(fn, items, chunksize=max(1, len(items) // (8 * n))))

    def run(self, tasks: Sequence[tuple[Callable, tuple, dict]],
            min_per_worker: int = 1) -> list:
        """``(fn, args, kwargs)`` tasks, longest first as given; results in order."""
        n = effective_workers(self.workers, len(tasks), min_per_worker)
        if self._ex is None or n <= 1:
            return run_tasks(tasks, self.workers, min_per_worker)
        futs = [self._ex.submit(fn, *args, **kwargs) for fn, args, kwargs in tasks]
        return [f.result() for f in futs]


__all__ = ["WorkerPool", "effective_workers", "frozen_heap", "run_tasks", "warm_pool"]

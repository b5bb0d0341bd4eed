"""Warm worker pools: used only when a batch pays, results in order, forked not spawned."""

from __future__ import annotations

import os
import sys

import pytest

from analysis.pool import WorkerPool, effective_workers, run_tasks


def _pid_and(x: int) -> tuple[int, int, bool]:
    # a forked worker has this module's imports already: nothing was re-imported
    return os.getpid(), x * x, "analysis.knock" in sys.modules


def test_small_batch_runs_in_this_process() -> None:
    assert effective_workers(2, 3) == 1
    with WorkerPool(2) as pool:
        out = pool.map(_pid_and, [1, 2, 3])
    assert [r[1] for r in out] == [1, 4, 9]
    assert {r[0] for r in out} == {os.getpid()}


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores")
def test_large_batch_uses_forked_workers_in_order() -> None:
    import analysis.knock  # noqa: F401  (imported before the fork)

    items = list(range(40))
    with WorkerPool(2) as pool:
        out = pool.map(_pid_and, items)
    assert [r[1] for r in out] == [x * x for x in items]
    assert os.getpid() not in {r[0] for r in out}
    assert all(r[2] for r in out)

RUN_TASKS_CHECK = """
import json, os, threading
from analysis.pool import run_tasks
from tests.test_pool import _pid_and
assert threading.active_count() == 1
res = run_tasks([(_pid_and, (x,), {}) for x in range(6)], 2, min_per_worker=2)
print(json.dumps({"pid": os.getpid(), "res": res}))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not sys.platform.startswith("linux"),
                    reason="needs two cores and fork")
def test_tasks_run_on_forked_workers_in_a_single_threaded_process() -> None:
    """In a fresh interpreter (this test process may have threads from other tests, and
    then run_tasks rightly stays in-process), the tasks run on forked workers, in order."""
    import json
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-c", RUN_TASKS_CHECK], capture_output=True,
                       text=True, cwd=root, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert [x[1] for x in got["res"]] == [x * x for x in range(6)]
    assert got["pid"] not in {x[0] for x in got["res"]}


def test_tasks_stay_in_process_while_threads_run() -> None:
    """Forking a process with other threads could copy a held lock: run_tasks runs the
    tasks here instead (the forkserver would pickle what the fork shares)."""
    import threading

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        res = run_tasks([(_pid_and, (x,), {}) for x in range(6)], 2, min_per_worker=2)
    finally:
        stop.set()
        t.join()
    assert {r[0] for r in res} == {os.getpid()} and [r[1] for r in res][-1] == 25


def test_workers_are_bounded_by_cores_and_batch() -> None:
    n = os.cpu_count() or 1
    assert effective_workers(64, 10_000) == n
    assert effective_workers(2, 7, min_per_worker=4) == 1
    assert effective_workers(1, 10_000) == 1


def _objects_a_fork_collects(conn) -> None:
    """In a forked child: how many objects a full collection there has to walk."""
    import gc

    conn.send(len(gc.get_objects()))
    conn.close()


def _fork_collects() -> int:
    import multiprocessing

    ctx = multiprocessing.get_context("fork")      # as the pool forks its workers
    parent, child = ctx.Pipe()
    p = ctx.Process(target=_objects_a_fork_collects, args=(child,))
    p.start()
    n = parent.recv()
    p.join()
    return n


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork: Linux")
def test_frozen_heap_keeps_the_parents_objects_out_of_collections_and_thaws() -> None:
    import gc

    from analysis.pool import frozen_heap

    ballast = [[i] for i in range(200_000)]     # what a run leaves on the heap
    assert gc.get_freeze_count() == 0
    assert _fork_collects() > len(ballast)      # unfrozen, a forked child walks them all
    with frozen_heap():
        assert gc.get_freeze_count() >= len(ballast)
        with frozen_heap():                    # nested: still frozen inside and after
            pass
        assert gc.get_freeze_count() >= len(ballast)
        assert _fork_collects() < len(ballast) / 4    # a forked worker does not walk them
    assert gc.get_freeze_count() == 0          # thawed: collected as before
    del ballast


def _boom(x: int) -> int:
    if x == 3:
        raise ValueError("task 3 failed")
    return x


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not sys.platform.startswith("linux"),
                    reason="needs two cores and fork")
def test_one_pool_serves_both_phases_of_a_report() -> None:
    """The figures run on the workers the analysis forked (a second fork of each worker
    was ~60 ms), pickled to them, longest first; results in order; a failing task
    raises here and leaves no pool open."""
    import threading

    threads = set(threading.enumerate())
    with WorkerPool(2) as pool:
        first = pool.map(_pid_and, list(range(40)))
        workers = set(pool._ex._processes)      # the executor's worker pids
        second = pool.run([(_pid_and, (x,), {}) for x in range(6)], min_per_worker=2)
        ex = pool._ex
        assert set(ex._processes) == workers    # no worker forked for the second phase
        pool.release()
    assert [r[1] for r in first] == [x * x for x in range(40)]
    assert [r[1] for r in second] == [x * x for x in range(6)]
    # (which worker ran which task is the OS's choice: one may have run them all)
    assert os.getpid() not in workers and len(workers) == 2
    assert {r[0] for r in first} | {r[0] for r in second} <= workers
    assert pool._ex is None and ex is not None and ex._shutdown_thread
    # its manager thread was waited for (other tests' threads may end meanwhile)
    assert not set(threading.enumerate()) - threads
    with pytest.raises(ValueError, match="task 3 failed"), WorkerPool(2) as pool:
        pool.map(_boom, list(range(40)))
    with WorkerPool(2) as pool:        # a small batch: no pool at all
        assert pool.map(_pid_and, [1, 2])[0][0] == os.getpid() and pool._ex is None

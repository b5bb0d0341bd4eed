"""Worker processes that start warm: a forkserver that has imported the heavy modules
(scipy, matplotlib's Agg, the twin's numba kernels) once, so each worker is a fork of it
and pays none of those imports per task; spawned workers repeated them (slower than one
process at every batch size measured). Used only when a batch is large enough to pay
for the pool at all."""

from __future__ import annotations

import contextlib
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

PRELOAD = ["numpy", "scipy.signal", "scipy.optimize", "sim", "sim.solvers.fast",
           "analysis.features", "analysis.knock", "recordings"]


def _warm() -> None:
    from sim.solvers.fast import warm_up

    warm_up()


@contextlib.contextmanager
def warm_pool(workers: int):
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
    else:                         # no fork on this platform: spawn, warmed per worker
        ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm) as ex:
        yield ex


__all__ = ["warm_pool"]

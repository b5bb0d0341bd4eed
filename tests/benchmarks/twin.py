"""Benchmark of the twin's solvers (a script, not a timed test).

    python tests/benchmarks/twin.py [--json]

fast_realtime_factor        simulated s per wall s, fast solver, 0.2 s V=105 transient,
                            10 kS/s output (best of 5, after compilation)
fast_realtime_factor_long   the same over a 10 s run with 10 knocks (valve reopened
                            over 50 ms between them)
reference_realtime_factor   Radau rtol 1e-9 on the 0.2 s transient
fast_max_dev_p1_bar / fast_max_dev_p2v_bar / fast_max_dev_x_um
                            largest deviation of fast from reference on that transient
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sim import FastSolver, ReferenceSolver, prepare
from sim import circuit as c

RATE = 10_000.0
PRE, POST = 0.01, 0.2


def transient(solver_cls, p, y0, u) -> tuple[float, np.ndarray]:
    s = solver_cls(p, y0, u, -PRE, RATE)
    s.knock(0.0)
    t = time.perf_counter()
    out = s.advance(round((PRE + POST) * RATE))
    return time.perf_counter() - t, out.y


def long_run(p, y0, u) -> float:
    s = FastSolver(p, y0, u, 0.0, RATE)
    t = time.perf_counter()
    for _ in range(10):
        s.knock(s.t + 0.01)
        s.advance(int(0.5 * RATE))
        s.set_valve(float(u[c.U_QD_FROM]), s.t, t_ramp=0.05)
        s.advance(int(0.5 * RATE))
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    _, ss, p, u = prepare()
    transient(FastSolver, p, ss.y, u)  # compile / load the numba cache
    fast_s = min(transient(FastSolver, p, ss.y, u)[0] for _ in range(5))
    _, y_fast = transient(FastSolver, p, ss.y, u)
    ref_s, y_ref = transient(ReferenceSolver, p, ss.y, u)
    long_s = long_run(p, ss.y, u)
    sim_s = PRE + POST
    res = {
        "fast_realtime_factor": sim_s / fast_s,
        "fast_realtime_factor_long": 10.0 / long_s,
        "reference_realtime_factor": sim_s / ref_s,
        "fast_max_dev_p1_bar": float(np.max(np.abs(y_fast[:, c.P1] - y_ref[:, c.P1])) / 1e5),
        "fast_max_dev_p2v_bar": float(np.max(np.abs(y_fast[:, c.P2V] - y_ref[:, c.P2V])) / 1e5),
        "fast_max_dev_x_um": float(np.max(np.abs(y_fast[:, c.X] - y_ref[:, c.X])) * 1e6),
        "fast_step_us": 1e6 / (RATE * FastSolver(p, ss.y, u, 0.0, RATE).substeps),
        "output_rate_hz": RATE,
    }
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v:12.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

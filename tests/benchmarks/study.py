"""Benchmark of design studies and the predictive interlock (a script, not a timed test).

    python tests/benchmarks/study.py [--json]

cases_per_s_serial      0.15 s transients, each from its own steady state, one process
cases_per_s_workers2    the same on 2 warm worker processes
cases_per_s_per_core    the better of the two, per core used (goal >= 200)
prediction_ms           the predictive interlock's wall time per prediction (goal <= 5)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

from analysis.study import (  # noqa: E402
    _execute,
    parse_study,
    run_case,
)

N = 400


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    s = parse_study({"study": {"name": "bench", "method": "lhs", "samples": N, "seed": 1,
                               "duration_s": 0.15},
                     "vary": [{"name": "q20_lpm", "range": [4.0, 14.0]},
                              {"name": "prv.r_d", "range": [0.5, 2.0]}]}, "bench")
    todo = [(i, c, s.duration_s) for i, c in enumerate(s.cases)]
    run_case(s.cases[0], s.duration_s)                 # compile / load the numba cache
    t = time.perf_counter()
    list(_execute(todo, 1, None))
    serial = N / (time.perf_counter() - t)
    list(_execute(todo[:40], 2, None))                  # pool start-up not in the figure
    t = time.perf_counter()
    list(_execute(todo, 2, None))
    two = N / (time.perf_counter() - t)
    from sim import Case, load_parameters
    from sim.predict import predict

    p = load_parameters()
    predict(Case(volume_cm3=105, q20_lpm=10), p, 80.0, 20.0)
    walls = [predict(Case(volume_cm3=105, q20_lpm=10), p, 80.0 + 0.01 * k, 20.0).wall_s
             for k in range(50)]
    res = {"cases_per_s_serial": serial, "cases_per_s_workers2": two,
           "cases_per_s_per_core": max(serial, two / 2), "prediction_ms": 1e3 * min(walls),
           "prediction_ms_median": 1e3 * sorted(walls)[len(walls) // 2], "cases": N}
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v:10.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

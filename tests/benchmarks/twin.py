"""Benchmark of the twin's solvers (a script, not a timed test).

    python tests/benchmarks/twin.py [--json]

fast_realtime_factor        simulated s per wall s, fast solver, 0.21 s V=105 transient,
                            10 kS/s output (best of 5, after compilation); goal >= 200
fast_realtime_factor_long   the same over a 10 s run with 10 knocks (valve reopened
                            over 50 ms between them)
reference_realtime_factor   Radau rtol 1e-9 on the 0.21 s transient
fast_max_dev_p1_bar / fast_max_dev_p2v_bar / fast_max_dev_x_um
                            largest deviation of fast from Radau on that transient
fast_max_dev_p2v_bar_all_cases / fast_max_dev_x_um_all_cases
                            the largest over the Fig.4/Fig.6 cases (V = 105, 250, 700 at
                            q20 = 10; V = 105 at q20 = 5); bound 0.1 bar and 2 um
fast_ns_per_step            wall time per internal ROS2 step (fine or coarse)
fast_ns_per_sample          wall time per 10 kS/s output sample
fast_rhs_per_sim_s          right-hand-side evaluations per simulated second (those of
                            the Jacobians included)
fast_coarse_share           share of samples on the coarse step
lsoda_rtol                  the loosest scipy LSODA rtol (atol = rtol * state scale, the
                            same numba right-hand side and Jacobian) whose p2V and x
                            deviations from Radau are no larger than the fast solver's
lsoda_vs_fast               LSODA wall time / fast wall time at that matched accuracy
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
from scipy.integrate import solve_ivp

from sim import Case, FastSolver, ReferenceSolver, prepare
from sim import circuit as c

RATE = 10_000.0
PRE, POST = 0.01, 0.2
CASES = ((105, 10), (250, 10), (700, 10), (105, 5))
LSODA_RTOLS = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8)


def transient(solver_cls, p, y0, u) -> tuple[float, np.ndarray, object]:
    s = solver_cls(p, y0, u, -PRE, RATE)
    s.knock(0.0)
    t = time.perf_counter()
    out = s.advance(round((PRE + POST) * RATE))
    return time.perf_counter() - t, out.y, s


def lsoda(p, y0, u, rtol: float) -> tuple[float, np.ndarray]:
    """scipy LSODA on the same compiled model, restarted at the ramp's kinks like Radau."""
    s = ReferenceSolver(p, y0, u, -PRE, RATE)     # its knock, right-hand side and Jacobian
    s.knock(0.0)
    n = round((PRE + POST) * RATE)
    t_out = -PRE + np.arange(1, n + 1) / RATE
    kinks = [s.u[c.U_T_CHANGE], s.u[c.U_T_CHANGE] + s.u[c.U_T1]]
    edges = [-PRE] + [k for k in kinks if -PRE < k < t_out[-1]] + [t_out[-1]]
    out = np.empty((n, c.N_STATE))
    y = np.array(y0, dtype=float)
    t0 = time.perf_counter()
    for a, b in itertools.pairwise(edges):
        sel = (t_out > a) & (t_out <= b)
        sol = solve_ivp(s._fun, (a, b), y, method="LSODA", rtol=rtol,
                        atol=rtol * c.STATE_SCALE, jac=s._jac, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"LSODA rtol {rtol:g}: {sol.message}")
        out[sel] = sol.sol(t_out[sel]).T
        y = sol.y[:, -1].copy()
    return time.perf_counter() - t0, out


def long_run(p, y0, u) -> float:
    s = FastSolver(p, y0, u, 0.0, RATE)
    t = time.perf_counter()
    for _ in range(10):
        s.knock(s.t + 0.01)
        s.advance(int(0.5 * RATE))
        s.set_valve(float(u[c.U_QD_FROM]), s.t, t_ramp=0.05)
        s.advance(int(0.5 * RATE))
    return time.perf_counter() - t


def _dev(y, y_ref, i, scale) -> float:
    return float(np.max(np.abs(y[:, i] - y_ref[:, i])) * scale)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    _, ss, p, u = prepare()
    transient(FastSolver, p, ss.y, u)  # compile / load the numba cache
    fast_s = min(transient(FastSolver, p, ss.y, u)[0] for _ in range(5))
    _, y_fast, solver = transient(FastSolver, p, ss.y, u)
    ref_s, y_ref, _ = transient(ReferenceSolver, p, ss.y, u)
    long_s = long_run(p, ss.y, u)
    sim_s = PRE + POST
    st = solver.stats
    n_samples = st["fine_samples"] + st["coarse_samples"]
    steps = (st["fine_samples"] * solver.substeps + st["coarse_samples"]
             * solver.coarse_substeps)
    dev_p2v, dev_x = _dev(y_fast, y_ref, c.P2V, 1e-5), _dev(y_fast, y_ref, c.X, 1e6)
    all_p2v, all_x = [], []
    for v, q in CASES:
        _, ssc, pc, uc = prepare(Case(volume_cm3=v, q20_lpm=q))
        yf = transient(FastSolver, pc, ssc.y, uc)[1]
        yr = transient(ReferenceSolver, pc, ssc.y, uc)[1]
        all_p2v.append(_dev(yf, yr, c.P2V, 1e-5))
        all_x.append(_dev(yf, yr, c.X, 1e6))
    matched = None
    for rtol in LSODA_RTOLS:
        ls_s, y_ls = lsoda(p, ss.y, u, rtol)
        if _dev(y_ls, y_ref, c.P2V, 1e-5) <= dev_p2v and _dev(y_ls, y_ref, c.X, 1e6) <= dev_x:
            matched = (rtol, min(ls_s, *(lsoda(p, ss.y, u, rtol)[0] for _ in range(2))))
            break
    res = {
        "fast_realtime_factor": sim_s / fast_s,
        "fast_realtime_factor_long": 10.0 / long_s,
        "reference_realtime_factor": sim_s / ref_s,
        "fast_max_dev_p1_bar": _dev(y_fast, y_ref, c.P1, 1e-5),
        "fast_max_dev_p2v_bar": dev_p2v,
        "fast_max_dev_x_um": dev_x,
        "fast_max_dev_p2v_bar_all_cases": max(all_p2v),
        "fast_max_dev_x_um_all_cases": max(all_x),
        "fast_step_us": 1e6 / (RATE * solver.substeps),
        "fast_coarse_step_us": 1e6 / (RATE * solver.coarse_substeps),
        "fast_ns_per_step": fast_s / steps * 1e9,
        "fast_ns_per_sample": fast_s / n_samples * 1e9,
        "fast_rhs_per_sim_s": st["rhs_evaluations"] / sim_s,
        "fast_coarse_share": st["coarse_samples"] / n_samples,
        "lsoda_rtol": None if matched is None else matched[0],
        "lsoda_vs_fast": None if matched is None else matched[1] / fast_s,
        "output_rate_hz": RATE,
    }
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v if v is None else format(v, '12.4g')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

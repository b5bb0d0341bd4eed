"""Benchmark of the analysis room (a script, not a timed test).

    python tests/benchmarks/analysis.py [--json] [--workers N]

report_seconds        prvbench report of the default plan's recordings in process (12
                      knocks, 4 cases: analysis, 6 figures, HTML, summary.json)
report_cli_seconds    the same from the command line (`prvbench report DIR -o OUT`,
                      default workers), start-up and imports included; goal < 2 s
report_120_seconds_1  report of 120 recordings (the plan run ten times) on 1 worker,
                      best of --repeat (5) (as every *_seconds_<w> figure here)
report_120_seconds_2  ... on 2 workers
workers2_speedup_120  report_120_seconds_1 / report_120_seconds_2; goal >= 1.6 (measured
                      in the process that ran the bench, as `prvbench run` reports)
workers2_speedup_120_fresh
                      the same in a fresh process that has run nothing before (as
                      `prvbench report DIR` reports a campaign's folder)
report_12_speedup_2   1- vs 2-worker time on the 12 recordings (never below ~1: a small
                      batch is not slower than serial)
cpu_scaling_2         this machine's own ceiling in the same run: pure-Python work in 2
                      forked processes vs the same work serially, best of 3 (2.0 on two
                      idle cores; a shared VM gives less)
workers2_of_ceiling_120
                      workers2_speedup_120 / cpu_scaling_2: how much of what this
                      machine's two cores give at that moment the report reaches (1.0:
                      all of it; the 1.6 goal assumes cores that scale ~2.0)
calibration_seconds   6 parameters fitted to 3 recordings (one knock per Fig.4 volume)
The recordings are made first on the simulated rig at full speed (not timed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

from analysis.calibrate import DEFAULT_PARAMS, calibrate  # noqa: E402
from analysis.report import write_report  # noqa: E402
from bench.plan import load_plan  # noqa: E402
from bench.run import run  # noqa: E402
from drivers.config import load_rig_config  # noqa: E402


def _spin(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def cpu_scaling_2(n: int = 3_000_000) -> float:
    """Serial time of two equal pure-Python tasks over their time in two forked
    processes, best of 3 each (the machine's limit for any 2-worker speedup)."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    one = two = float("inf")
    with ctx.Pool(2) as pool:
        pool.map(_spin, [1, 1])
        for _ in range(3):
            t = time.perf_counter()
            _spin(n)
            _spin(n)
            one = min(one, time.perf_counter() - t)
            t = time.perf_counter()
            pool.map(_spin, [n, n], chunksize=1)
            two = min(two, time.perf_counter() - t)
    return one / two


def best_times(sources: list, out: Path, plan, repeat: int) -> dict[int, float]:
    """Best of ``repeat`` report times on 1 and 2 workers, interleaved (noise ~20 %)."""
    times: dict[int, float] = {}
    for k in range(repeat):
        for w in (1, 2):
            t = time.perf_counter()
            write_report(sources, out / f"w{w}_{k}", plan=plan, workers=w)
            dt = time.perf_counter() - t
            times[w] = min(times.get(w, dt), dt)
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5,
                    help="best of N for the 1- and 2-worker reports (interleaved)")
    ap.add_argument("--fresh-child", metavar="DIR", help=argparse.SUPPRESS)
    args = ap.parse_args()
    plan = load_plan()
    if args.fresh_child:      # the fresh process: report DIR's recordings, print times
        with tempfile.TemporaryDirectory() as out:
            print(json.dumps(best_times([Path(args.fresh_child)], Path(out), plan,
                                        args.repeat)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        rig = load_rig_config("sim").with_sim(speed="max")
        r = run(plan, rig, Path(tmp) / "rec", report=False, rrd=False, catalogue=False)
        t = time.perf_counter()
        write_report(r.recordings, Path(tmp) / "report", plan=plan, workers=args.workers)
        report_s = time.perf_counter() - t
        exe = Path(sys.executable).with_name("prvbench")
        cli = [str(exe) if exe.exists() else "prvbench", "report", str(Path(tmp) / "rec"),
               "-o"]
        cli_s = []
        for i in range(3):                # best of 3: the figure a user waits for
            t = time.perf_counter()
            subprocess.run([*cli, str(Path(tmp) / f"cli{i}")], check=True,
                           capture_output=True)
            cli_s.append(time.perf_counter() - t)
        # 120 distinct knocks: the plan run ten times (copies of one run's files would
        # be one knock each to the report, counted and drawn once)
        many = Path(tmp) / "many"
        many.mkdir()
        for rec in r.recordings:
            shutil.copy(rec, many / f"run0_{Path(rec).name}")
        for i in range(1, 10):
            ri = run(plan, rig, Path(tmp) / f"rec{i}", report=False, rrd=False,
                     catalogue=False)
            for rec in ri.recordings:
                shutil.move(rec, many / f"run{i}_{Path(rec).name}")
        times: dict = {}
        for n_rec, src in ((12, r.recordings), (120, [many])):
            for w, dt in best_times(src, Path(tmp) / f"r{n_rec}", plan, args.repeat).items():
                times[n_rec, w] = dt
        fresh = json.loads(subprocess.run(
            [sys.executable, __file__, "--fresh-child", str(many), "--repeat",
             str(args.repeat)], check=True, capture_output=True, text=True).stdout)
        three = [str(k.recording) for k in r.knocks if k.repetition == 1][:3]
        t = time.perf_counter()
        cal = calibrate(three, DEFAULT_PARAMS)
        cal_s = time.perf_counter() - t
    res = {"report_seconds": report_s, "report_cli_seconds": min(cli_s),
           "report_120_seconds_1": times[120, 1], "report_120_seconds_2": times[120, 2],
           "workers2_speedup_120": times[120, 1] / times[120, 2],
           "workers2_speedup_120_fresh": fresh["1"] / fresh["2"],
           "report_12_speedup_2": times[12, 1] / times[12, 2],
           "cpu_scaling_2": (ceiling := cpu_scaling_2()),
           "workers2_of_ceiling_120": times[120, 1] / times[120, 2] / ceiling,
           "calibration_seconds": cal_s,
           "calibration_nfev": cal.nfev, "recordings": len(r.recordings),
           "workers": args.workers}
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

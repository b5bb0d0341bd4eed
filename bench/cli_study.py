"""``prvbench study``: design studies on the twin (analysis.study)."""

from __future__ import annotations

import argparse
import sys

from bench.cli_common import add_output, dask_address, int_in


def add_commands(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("study", help="run the twin over a grid or sample of cases and valves",
                       description="Run a design study (a shipped one: fig4-remedies, "
                                   "tolerance; or a spec TOML) and write DIR/study.parquet "
                                   "and DIR/index.html. An interrupted study resumes. "
                                   "Exit 1 when a case failed or diverged.")
    s.add_argument("spec", help="shipped study name or a study TOML")
    add_output(s, "DIR", "output folder", required=True)
    s.add_argument("--workers", type=int_in(1, 256), default=1, metavar="N",
                   help="local processes (warm workers; used for batches large enough)")
    s.add_argument("--dask", type=dask_address, default=None, metavar="tcp://HOST:PORT",
                   help="run on an existing Dask cluster")
    s.set_defaults(func=run_study_cli)


def run_study_cli(args: argparse.Namespace) -> int:
    import time

    from analysis.study import load_study, run_study
    from prvbench.files import ensure_writable_dir

    study = load_study(args.spec)
    ensure_writable_dir(args.out)
    t = time.perf_counter()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if sys.stdout.isatty() and (now - last[0] > 0.5 or done == total):
            last[0] = now
            print(f"\r{study.name}: {done}/{total} cases", end="", flush=True)

    rows = run_study(study, args.out, args.workers, args.dask, progress)
    ok = sum(r["status"] == "ok" for r in rows)
    print(f"\r{study.name}: {len(rows)} cases ({ok} ok, {len(rows) - ok} failed or diverged) "
          f"in {time.perf_counter() - t:.1f} s -> {args.out / 'study.parquet'}, "
          f"{args.out / 'index.html'}")
    # automation reads the exit: a study whose cases did not all run is not a clean one
    return 0 if ok == len(rows) else 1

"""Benchmark of a long campaign's cost (a script, not a timed test).

    python tests/benchmarks/campaign.py [--json] [--knocks 12,200] [--sample-codec C]

Runs `prvbench run` on the simulated rig at --speed max for plans of one case knocked N
times (N = 12 and 200 by default), each in its own process, and reports

rss_mb_<N>               peak resident memory of that run (report, .rrd, catalogue
                         included), MB
rss_ratio                rss_mb of the largest N / the smallest; goal <= 1.3
bytes_per_knock_mcap     MCAP recordings of the largest run / knocks
bytes_per_knock_total    the whole output folder / knocks
total_vs_mcap            the whole output folder / its MCAP recordings; goal <= 2.5
seconds_<N>              wall time of that run
--sample-codec: the recordings' codec (default: the rig's, float32); f32delta shrinks
the MCAP, so the same folder is a larger multiple of it
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "_plans", Path(__file__).resolve().parent.parent / "plan_helpers.py")
_plans = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_plans)


def prvbench() -> str:
    exe = Path(sys.executable).with_name("prvbench")
    return str(exe) if exe.exists() else "prvbench"


def run(n: int, tmp: Path, codec: str | None = None) -> dict:
    plan = tmp / f"endurance_{n}.toml"
    plan.write_text(_plans.one_case_plan(n, "endurance",
                                         f"one case knocked {n} times (benchmark)"))
    out = tmp / f"out_{n}"
    env = {**os.environ, "XDG_DATA_HOME": str(tmp / "data")}   # a throwaway catalogue
    t = time.perf_counter()
    proc = subprocess.Popen([prvbench(), "run", str(plan), "--yes", "--speed", "max",
                             "--valve", "BENCH-1", "-o", str(out),
                             *(["--sample-codec", codec] if codec else [])], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"prvbench run ({n} knocks) exited {code}: {err[-2000:]}")
    files = [p for p in out.rglob("*") if p.is_file()]
    mcap = sum(p.stat().st_size for p in files if p.suffix == ".mcap")
    total = sum(p.stat().st_size for p in files)
    return {"rss_mb": usage.ru_maxrss / 1024, "seconds": wall, "mcap": mcap, "total": total}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--knocks", default="12,200", help="comma-separated knock counts")
    ap.add_argument("--sample-codec", default=None, help="float32 or f32delta")
    args = ap.parse_args()
    counts = sorted(int(k) for k in args.knocks.split(","))
    res: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = {n: run(n, Path(tmp), args.sample_codec) for n in counts}
    for n, r in runs.items():
        res[f"rss_mb_{n}"] = r["rss_mb"]
        res[f"seconds_{n}"] = r["seconds"]
    big = runs[counts[-1]]
    res["rss_ratio"] = big["rss_mb"] / runs[counts[0]]["rss_mb"]
    res["bytes_per_knock_mcap"] = big["mcap"] / counts[-1]
    res["bytes_per_knock_total"] = big["total"] / counts[-1]
    res["total_vs_mcap"] = big["total"] / big["mcap"]
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v:14.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

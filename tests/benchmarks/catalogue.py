"""Benchmark of the run catalogue (a script, not a timed test).

    python tests/benchmarks/catalogue.py [--json] [--url URL]

ingest_knocks_per_s     knocks (with their 15 features) written per second from ready
                        analyses, in transactions of one run (12 knocks)
query_valve_history_s   one valve's knock history (headline features) among 100,000
                        knocks of 1,000 valves (goal < 0.2 s on SQLite)
drift_all_valves_s      control charts of every valve of that catalogue (goal < 10 s)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

# this folder holds analysis.py (a benchmark): keep it off sys.path, or it shadows the
# package
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

from analysis.catalogue import Catalogue, RunInfo  # noqa: E402
from analysis.catalogue.drift import drift  # noqa: E402
from analysis.feature_specs import FEATURES  # noqa: E402
from analysis.verdict import Judgement, Verdict  # noqa: E402

VALVES, RUNS, KNOCKS_PER_RUN = 1000, 10, 10     # 100,000 knocks


def fake_knock(rng, case: str, rep: int, path: str) -> SimpleNamespace:
    feats = {f.name: float(rng.normal(30, 1)) for f in FEATURES}
    return SimpleNamespace(path=path, case_id=case, repetition=rep, metrics={},
                           features=feats, twin_features=feats, feature_errors={},
                           events=[], judgement=Judgement(Verdict.PASS, "", 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--url", default=None, help="catalogue URL (default: a temporary SQLite)")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp()
    cat = Catalogue(args.url or f"sqlite:///{tmp}/bench.sqlite")
    rng = np.random.default_rng(1)
    n = 0
    t_ingest = 0.0
    for v in range(VALVES):
        serial = f"B-{v:04d}"
        for r in range(RUNS):
            t = time.perf_counter()
            rid = cat.start_run(RunInfo(f"{serial}-{r}", "bench", "sim", "bench", serial,
                                        "NG6", "b", float(r)))
            for k in range(KNOCKS_PER_RUN):
                a = fake_knock(rng, "V105_q10", k, f"{serial}_{r}_{k}.mcap")
                cat.add_knock(rid, a, float(r), serial, digest=f"{serial}-{r}-{k}")
                n += 1
            cat.finish_run(rid, RunInfo(f"{serial}-{r}", ended=float(r) + 1,
                                        verdict="PASS", knocks_done=KNOCKS_PER_RUN))
            t_ingest += time.perf_counter() - t
    t = time.perf_counter()
    rows = cat.knocks("B-0500")
    q = time.perf_counter() - t
    assert len(rows) == RUNS * KNOCKS_PER_RUN
    t = time.perf_counter()
    signals, charts = drift(cat)
    d = time.perf_counter() - t
    res = {"ingest_knocks_per_s": n / t_ingest, "query_valve_history_s": q,
           "drift_all_valves_s": d, "knocks": n, "valves": VALVES, "charts": len(charts),
           "drift_signals": len(signals), "url": cat.display_url}
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

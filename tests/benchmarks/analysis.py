"""Benchmark of the analysis room (a script, not a timed test).

    python tests/benchmarks/analysis.py [--json] [--workers N]

report_seconds        prvbench report of the default plan's recordings (12 knocks,
                      4 cases: analysis, 6 figures, HTML, summary.json)
calibration_seconds   6 parameters fitted to 3 recordings (one knock per Fig.4 volume)
The recordings are made first on the simulated rig at full speed (not timed).
"""

from __future__ import annotations

import argparse
import json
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    plan = load_plan()
    with tempfile.TemporaryDirectory() as tmp:
        r = run(plan, load_rig_config("sim").with_sim(speed="max"), Path(tmp) / "rec",
                report=False, rrd=False)
        t = time.perf_counter()
        write_report(r.recordings, Path(tmp) / "report", plan=plan, workers=args.workers)
        report_s = time.perf_counter() - t
        three = [str(k.recording) for k in r.knocks if k.repetition == 1][:3]
        t = time.perf_counter()
        cal = calibrate(three, DEFAULT_PARAMS)
        cal_s = time.perf_counter() - t
    res = {"report_seconds": report_s, "calibration_seconds": cal_s,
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

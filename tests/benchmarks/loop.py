"""Benchmark of the bench loop, real-time paced (a script, not a timed test).

    python tests/benchmarks/loop.py [--json] [--reps N]

8 channels x 100 kS/s from the simulated rig, paced to the wall clock, with the twin
alongside, the recorder and the CAN gateway (and its simulated counterpart) running:
dropped_samples         samples lost to DAQ overflow (must be 0)
loop_utilisation_p99    p99 of the loop's processing time per chunk / chunk period, over
                        every chunk of the paced run
twin_lag_max_s          largest lag of the twin behind the acquisition
interlock_latency_chunks  chunks from the chunk showing an injected open wire to the
                        outputs being safe (a second, short run)
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

import recordings  # noqa: E402
from bench.plan import load_plan  # noqa: E402
from bench.run import run  # noqa: E402
from drivers.config import FaultConfig, load_rig_config  # noqa: E402

_spec = importlib.util.spec_from_file_location("_rigs", _here / "_rigs.py")
_rigs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_rigs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--reps", type=int, default=8,
                    help="knocks in the paced run (more chunks give a steadier p99)")
    args = ap.parse_args()
    rig = _rigs.eight_channels(load_rig_config("sim"), 100_000.0)
    rig = replace(rig, chunk_s=0.01).with_sim(speed="realtime")
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=args.reps),))
    with tempfile.TemporaryDirectory() as tmp:
        r = run(plan, rig, Path(tmp) / "paced", report=False, rrd=False)
        if r.outcome != "done":
            raise SystemExit(f"paced run ended {r.outcome}: {r.message}")
        stats = [s for p in r.recordings for s in recordings.open(p).loop_stats]
        # The last record's percentiles cover every chunk of the case (up to 2000).
        final = recordings.open(r.recordings[-1]).loop_stats[-1]
        faulted = replace(rig, sim=replace(rig.sim, faults=(
            FaultConfig("open_wire", start_s=0.6, channel="p2v_bar"),)))
        t = run(plan, faulted, Path(tmp) / "trip", report=False, rrd=False)
    res = {
        "dropped_samples": max(s["dropped_samples"] for s in stats),
        "loop_utilisation_p99": final["utilisation_p99"],
        "proc_p99_s": final["proc_p99_s"],
        "proc_p50_s": final["proc_p50_s"],
        "proc_max_s": max(s["proc_max_s"] for s in stats),
        "twin_lag_max_s": max(s["twin_lag_s"] for s in stats),
        "interlock_latency_chunks": t.trip["latency_chunks"] if t.trip else None,
        "interlock_onset_latency_chunks": t.trip["onset_latency_chunks"] if t.trip else None,
        "interlock_cause": t.trip["cause"] if t.trip else t.outcome,
        "channels": len(rig.channels), "rate_hz": rig.rate_hz, "knocks": len(r.knocks),
    }
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of the bench loop, real-time paced (a script, not a timed test).

    python tests/benchmarks/loop.py [--json] [--reps N] [--live]

8 channels x 100 kS/s from the simulated rig, paced to the wall clock, with the twin
alongside, the recorder and the CAN gateway (and its simulated counterpart) running:
dropped_samples         samples lost to DAQ overflow (must be 0)
loop_utilisation_p99    p99 of the loop's processing time per chunk / chunk period, over
                        every chunk of the paced run
twin_lag_max_s          largest lag of the twin behind the acquisition
interlock_latency_chunks  chunks from the chunk showing an injected open wire to the
                        outputs being safe (a second, short run)

--live: the paced run again with `--live serve` (prvbench's own viewer server, as a user
runs it) and a viewer client attached (`rerun --connect ... --save`, which reads the
stream as a browser's viewer does; at normal priority, or with --viewer-priority idle
as `--live spawn` starts its viewer):
live_dropped_samples, live_loop_utilisation_p99 and its difference from the run without
--live (medians of --repeat interleaved pairs), the sender's drops and queue latency, and
viewer_lag_s: from the loop's last chunk to the client holding the whole stream (polled
every 50 ms).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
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
_spec = importlib.util.spec_from_file_location("_net", _here.parent / "net_helpers.py")
_net = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_net)


def live_run(plan, rig, tmp: Path, viewer_idle: bool = False) -> dict:
    """The paced run with --live to a real server, a viewer client reading the stream
    (``viewer_idle``: the client at idle priority, as `--live spawn` starts its viewer)."""
    from bench.live_sender import below_the_loop
    from bench.live_view import LiveView
    from recordings.rerun_export import rerun_cli, stop_serving

    web, port, cport = _net.free_port(), _net.free_port(), _net.free_port()
    tmp.mkdir(parents=True, exist_ok=True)
    saved = tmp / "client.rrd"
    cli = srv = None
    try:
        live = LiveView("serve", web_port=web, grpc_port=port)   # as `run --live serve`
        srv = live.proc
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        cli = subprocess.Popen([rerun_cli(), "--connect", url, "--bind", "127.0.0.1",
                                "--port", str(cport), "--save", str(saved)],
                               start_new_session=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL,
                               preexec_fn=below_the_loop if viewer_idle else None)
        time.sleep(1.0)
        try:
            r = run(plan, rig, tmp / "live", report=False, rrd=False, live=live,
                    catalogue=False)
            t_end = time.monotonic()
            size, since = -1, time.monotonic()
            while time.monotonic() - since < 1.0:   # stable for 1 s: all received
                now = saved.stat().st_size if saved.exists() else 0
                if now != size:
                    size, since = now, time.monotonic()
                time.sleep(0.05)
            lag = since - t_end
        finally:
            live.close()        # also stops the server (serve mode)
    finally:
        for p in (cli, srv):
            if p is not None:
                stop_serving(p)
    if r.outcome != "done":
        raise SystemExit(f"live run ended {r.outcome}: {r.message}")
    stats = [s for p in r.recordings for s in recordings.open(p).loop_stats]
    final = recordings.open(r.recordings[-1]).loop_stats[-1]
    st = live.stats
    return {"live_dropped_samples": max(s["dropped_samples"] for s in stats),
            "live_loop_utilisation_p99": final["utilisation_p99"],
            "live_sender_samples_sent": st["samples_sent"],
            "live_sender_sends": st["sends"],
            "live_sender_samples_dropped": st["samples_dropped"],
            "live_sender_ring_dropped": st["queue_dropped"],
            "live_sender_queue_latency_max_s": round(st["max_queue_latency_s"], 4),
            "live_sender_send_max_s": round(st["max_send_s"], 4),
            "viewer_lag_s": round(lag, 3), "viewer_client_bytes": size}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--reps", type=int, default=8,
                    help="knocks in the paced run (more chunks give a steadier p99)")
    ap.add_argument("--live", action="store_true",
                    help="also the paced run with the live view and a viewer client")
    ap.add_argument("--repeat", type=int, default=1,
                    help="--live: pairs of runs without / with the live view, interleaved; "
                         "medians reported (one run's p99 varies by ~0.05 here)")
    ap.add_argument("--viewer-priority", choices=("normal", "idle"), default="normal",
                    help="--live: the viewer client's priority (normal: a browser or viewer "
                         "the user started; idle: as `--live spawn` starts its viewer)")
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
        live = {}
        if args.live:
            base_p99 = [final["utilisation_p99"]]
            lives = []
            for k in range(args.repeat):
                if k:
                    b = run(plan, rig, Path(tmp) / f"paced{k}", report=False, rrd=False)
                    base_p99.append(recordings.open(b.recordings[-1]).loop_stats[-1][
                        "utilisation_p99"])
                lives.append(live_run(plan, rig, Path(tmp) / f"l{k}",
                                      viewer_idle=args.viewer_priority == "idle"))
            live = {k: (statistics.median(x[k] for x in lives)
                        if isinstance(lives[0][k], float) else max(x[k] for x in lives))
                    for k in lives[0]}
            live["loop_utilisation_p99_median"] = statistics.median(base_p99)
            live["runs_per_variant"] = args.repeat
            live["viewer_priority"] = args.viewer_priority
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
    if live:
        live["live_utilisation_p99_increase"] = round(
            live["live_loop_utilisation_p99"] - live["loop_utilisation_p99_median"], 4)
        res.update(live)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

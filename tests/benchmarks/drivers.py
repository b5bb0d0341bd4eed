"""Benchmark of the drivers room (a script, not a timed test).

    python tests/benchmarks/drivers.py [--json]

sim_rig_realtime_factor_4x10k   simulated s per wall s, simulated rig as fast as possible,
                                4 transducer channels + knock line at 10 kS/s, with a knock
sim_rig_realtime_factor_8x100k  the same at 8 channels x 100 kS/s
sim_rig_realtime_factor_4x10k_can  4x10k with the gateway counterpart on the virtual bus
can_decode_frames_per_s         the gateway's reader thread: receive from the bus queue,
                                guard, decode with cantools (the real DBC), count, keep the
                                raw frame; the frames are queued on the virtual bus first so
                                the sender does not share the GIL during the measurement
can_end_to_end_frames_per_s     the same with a sender thread pushing frames concurrently
                                (python-can's virtual bus copies each frame: its own cost)
can_frames_lost                 frames sent minus frames the reader counted (both runs)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

# This script shares its name with the package it measures: keep its own folder off
# the import path so `import drivers` finds the package.
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

import importlib.util  # noqa: E402

import can  # noqa: E402

from drivers.can_gateway import CanGateway  # noqa: E402
from drivers.config import load_rig_config  # noqa: E402
from drivers.rig_model import RISE_SETTLE_S  # noqa: E402
from drivers.sim_rig import SimRigBackend  # noqa: E402

_spec = importlib.util.spec_from_file_location("_rigs", _here / "_rigs.py")
_rigs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_rigs)


def rig_factor(cfg, seconds: float, gateway: bool) -> float:
    daq = SimRigBackend(cfg.with_sim(speed="max"), gateway=gateway)
    gw = CanGateway(cfg.can, cfg.origin) if gateway else None
    n_chunks = int(seconds * cfg.rate_hz / cfg.chunk_samples)
    with daq:
        if gw:
            gw.start()
        daq.write_line("dump", False)
        daq.write_line("pump", True)
        t = time.perf_counter()
        for i in range(n_chunks):
            if i * cfg.chunk_s >= RISE_SETTLE_S + 0.1 and not daq.line_state["knock"]:
                daq.write_line("knock", True)
            daq.read()
        wall = time.perf_counter() - t
        if gw:
            gw.stop()
    return seconds / wall


def can_decode(n: int = 100_000, prefill: bool = True) -> tuple[float, int]:
    cfg = load_rig_config("sim")
    chan = f"bench_decode_{int(prefill)}"
    cfg = replace(cfg, can=replace(cfg.can, channel=chan))
    gw = CanGateway(cfg.can, cfg.origin)
    db = gw.db
    frames = []
    for i in range(n):
        if i % 2:
            m = db.get_message_by_name("GW_Pressures")
            data = m.encode({"p1": 80.0, "p2V": 20.0 + i % 50, "p3": 0.5,
                             "AliveCounter": (i // 2) % 16})
        else:
            m = db.get_message_by_name("GW_Displacements")
            data = m.encode({"x_prv": -0.75, "x_rv": 0.45, "AliveCounter": (i // 2) % 16})
        frames.append(can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False,
                                  timestamp=i * 5e-4))
    tx = can.Bus(interface="virtual", channel=chan, preserve_timestamps=True)
    gw.bus = can.Bus(interface="virtual", channel=chan)   # subscribed before sending
    gw._own_bus = True
    if prefill:
        for f in frames:
            tx.send(f)
        t = time.perf_counter()
        gw.start()
    else:
        gw.start()
        t = time.perf_counter()
        for f in frames:
            tx.send(f)
    deadline = time.monotonic() + 120
    while gw.counters.frames < n and time.monotonic() < deadline:
        time.sleep(0.001)
    wall = time.perf_counter() - t
    gw.stop()
    tx.shutdown()
    return n / wall, n - gw.counters.frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    base = load_rig_config("sim")
    rig_factor(base, 0.5, False)  # warm the numba cache
    res = {
        "sim_rig_realtime_factor_4x10k": rig_factor(base, 3.0, False),
        "sim_rig_realtime_factor_8x100k": rig_factor(
            _rigs.eight_channels(base, 100_000.0), 2.0, False),
        "sim_rig_realtime_factor_4x10k_can": rig_factor(base, 3.0, True),
    }
    rate, lost = can_decode(prefill=True)
    rate2, lost2 = can_decode(prefill=False)
    res["can_decode_frames_per_s"] = rate
    res["can_end_to_end_frames_per_s"] = rate2
    res["can_frames_lost"] = lost + lost2
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:36s} {v:12.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

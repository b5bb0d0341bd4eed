"""A recording of a simulated run (``prvbench simulate --mcap``): the twin's signals as
channels, the knock as an event, the parameters as metadata."""

from __future__ import annotations

import getpass
import platform
from pathlib import Path

import numpy as np

from recordings import Recorder
from recordings.schemas import END_METADATA, RUN_METADATA, TWIN_PARAMETERS_METADATA
from sim.simulation import SimResult

TWIN_CHANNELS = ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm", "p2_bar", "p3_bar", "q2_lpm",
                 "q_rv_lpm", "q_d_lpm")
BLOCK = 1000


def write_sim_recording(r: SimResult, path: str | Path, operator: str | None = None) -> Path:
    """Write ``r`` as a prvbench recording; index 0 is the first simulated sample."""
    path = Path(path)
    i_knock = int(np.argmin(np.abs(r.t_s)))
    t0 = float(r.t_s[0])
    with Recorder(path) as rec:
        rec.metadata(RUN_METADATA, {
            "kind": "simulation", "case": r.case.to_dict(), "case_label": r.case.label(),
            "solver": r.solver, "rate_hz": r.rate_hz, "t_first_sample_s": t0,
            "operator": operator or getpass.getuser(), "host": platform.node(),
        })
        rec.metadata(TWIN_PARAMETERS_METADATA, {
            "origin": r.params.origin, "parameters": r.params.to_table(),
            "derived": r.derived.as_dict(), "s0_m": r.steady.s0,
            "x_pre_rv_m": r.steady.x_pre_rv})
        rec.event("phase", 0.0, "simulation start", sample_index=0, phase="run")
        rec.event("knock_fired", (i_knock) / r.rate_hz, "knock (directional valve closing)",
                  sample_index=i_knock, t1_s=r.derived.t1)
        handles = {n: rec.add_channel(n, r.units[n], r.rate_hz, "twin") for n in TWIN_CHANNELS}
        n = len(r.t_s)
        for s in range(0, n, BLOCK):
            for name, h in handles.items():
                rec.write_block(h, s, r[name][s:s + BLOCK])
        rec.event("phase", (n - 1) / r.rate_hz, "simulation end", sample_index=n - 1,
                  phase="done")
        rec.metadata(END_METADATA, {"status": "complete", "cause": "",
                                      "ended_s": (n - 1) / r.rate_hz})
    return path
